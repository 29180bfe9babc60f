"""Bounded descriptions of user input for error messages and statuses (no dependencies)."""
from __future__ import annotations


def summary(values, first: int = 4, width: int = 40) -> str:
    """A bounded description of a user-given sequence for an error message: the count and the
    first entries, each cut to `width` characters ("['wrist', 'elbow', 'x']";
    "1000000 entries, first 4: ['a', 'a', 'a', 'a']"). Never echoes a large input whole."""
    try:
        items = list(values[:first + 1]) if hasattr(values, "__getitem__") else list(values)[:first + 1]
        count = len(values)
    except TypeError:
        return bounded(repr(values), 2 * width)
    shown = [bounded(repr(v), width) for v in items[:first]]
    if count <= first:
        return f"[{', '.join(shown)}]"
    return f"{count} entr{'y' if count == 1 else 'ies'}, first {first}: [{', '.join(shown)}]"


def bounded(text: str, limit: int) -> str:
    """text cut to at most limit characters, saying how long it was."""
    text = str(text)
    if len(text) <= limit:
        return text
    note = f"... ({len(text)} characters)"
    return text[:max(0, limit - len(note))] + note
