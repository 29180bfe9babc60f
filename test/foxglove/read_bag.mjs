// Decode one topic of an mcap bag with Foxglove's readers (@mcap/core, @foxglove/rosmsg,
// @foxglove/rosmsg2-serialization), from the schema the bag carries, as Foxglove does:
//   node read_bag.mjs BAG TOPIC   -> one JSON object: the schema's name and encoding, the messages
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { parse } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import { decompress } from "fzstd";

const [, , path, topic] = process.argv;
const file = await open(path, "r");
const size = (await file.stat()).size;
const readable = {
  size: async () => BigInt(size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await file.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, decompressedSize) => decompress(data, new Uint8Array(Number(decompressedSize))) },
});
const channel = [...reader.channelsById.values()].find((c) => c.topic === topic);
if (channel === undefined) {
  console.error(`read_bag.mjs: no channel ${topic}`);
  process.exit(2);
}
const schema = reader.schemasById.get(channel.schemaId);
const text = new TextDecoder().decode(schema.data);
const messageReader = new MessageReader(parse(text, { ros2: true }));
const messages = [];
for await (const m of reader.readMessages({ topics: [topic] })) {
  messages.push(messageReader.readMessage(m.data));
}
await file.close();
const plain = (key, value) =>
  typeof value === "bigint" ? value.toString() : ArrayBuffer.isView(value) ? Array.from(value) : value;
console.log(JSON.stringify({ schema: schema.name, encoding: schema.encoding,
  message_encoding: channel.messageEncoding, messages }, plain));
