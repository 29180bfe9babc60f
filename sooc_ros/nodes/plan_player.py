"""plan_player_node (node name sooc_plan_player): the newest predicted_mean played as joint states
on predicted/joint_states, looped (sooc_ros.playback), for robot_state_publisher: with the model's
URDF (`sooc urdf`) RViz shows the plant moving along its plan."""
from __future__ import annotations

import time

from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from .. import contract as T
from ..playback import Playback, PlayerConfig
from ..settings import from_values, settings
from . import conversions as C
from .cli import parse_cli
from .params import declare_parameters, parameter_table
from .qos import topic_qos
from .spin import spin_node

NODE_NAME = "sooc_plan_player"
SPECS = settings(PlayerConfig)


class PlanPlayerNode(Node):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        declare_parameters(self, parameter_table(SPECS), read_only=[s.name for s in SPECS if s.read_only])
        self.playing, self.began = None, 0.0
        self.pub = self.create_publisher(JointState, T.PREDICTED_JOINT_STATES, topic_qos(T.PREDICTED_JOINT_STATES))
        self.create_subscription(JointTrajectory, T.PREDICTED_MEAN, self.on_plan, topic_qos(T.PREDICTED_MEAN))
        self.create_timer(1.0 / self.get_parameter("publish_rate").value, self.tick)

    def on_plan(self, msg: JointTrajectory) -> None:
        try:
            t, q, dq = C.trajectory_arrays(msg)
            self.playing, self.began = Playback(tuple(msg.joint_names), t, q, dq), time.monotonic()
        except ValueError as exc:  # a bad plan is not played; the one before goes on
            self.get_logger().warning(f"{T.PREDICTED_MEAN} not played: {exc}")

    def tick(self) -> None:
        if self.playing is None:
            return
        cfg = from_values(PlayerConfig, {s.name: self.get_parameter(s.name).value for s in SPECS})
        q, dq = self.playing.at(time.monotonic() - self.began, cfg)
        js = JointState(name=list(self.playing.names), position=q.tolist(), velocity=[] if dq is None else dq.tolist())
        js.header.stamp = self.get_clock().now().to_msg()
        self.pub.publish(js)


def main(argv=None) -> int:
    argv = parse_cli("plan_player_node", "Plays the newest predicted_mean as joint states "
                     "(predicted/joint_states) for robot_state_publisher.", argv,
                     example="-p real_time_factor:=0.5 -r __ns:=/arm1")
    return spin_node(PlanPlayerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
