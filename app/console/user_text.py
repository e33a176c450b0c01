"""Text that came from a user, checked once where it enters and made safe wherever it is shown back.

JSON may carry a lone UTF-16 surrogate (``"\\ud800"``): Python decodes it into a `str` that cannot be
encoded as UTF-8, and every later `json.dumps(..., ensure_ascii=False)`, log line or HTTP response
that contains it fails. Two rules keep such text out of the console's shared state:

* every JSON request body is checked before a route sees it (`lone_surrogate_at`, used by
  `app.console.api`): a body with one is refused with 422 naming the field;
* every text the session keeps or shows (events, messages, errors echoed to a client, the journal's
  record of a refused command) goes through `printable` (surrogates as ``\\udXXX`` escapes, bounded).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

MAX_TEXT_CHARS = 2000
"""The longest text `printable` returns (the rest is cut and counted)."""
MAX_ARG_CHARS = 200
"""The longest argument `bounded_args` keeps of a refused command."""


def lone_surrogate_at(value: Any, where: tuple[str | int, ...] = ()) -> tuple[str | int, ...] | None:
    """The location (keys / indices) of the first string or key in JSON data holding a lone surrogate.

    Returns:
        The path to it (``()`` for a top-level string), or None when all text is valid Unicode.
    """
    stack: list[tuple[Any, tuple[str | int, ...]]] = [(value, where)]
    while stack:
        item, path = stack.pop()
        if isinstance(item, str):
            if not _encodable(item):
                return path
        elif isinstance(item, Mapping):
            for key, sub in item.items():
                if isinstance(key, str) and not _encodable(key):
                    return (*path, printable(key, 40))
                stack.append((sub, (*path, key)))
        elif isinstance(item, list | tuple):
            stack.extend((sub, (*path, i)) for i, sub in enumerate(item))
    return None


def printable(text: str, limit: int = MAX_TEXT_CHARS) -> str:
    """`text` as valid Unicode (lone surrogates as backslash escapes), at most `limit` characters."""
    if not _encodable(text):
        text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    if len(text) > limit:
        text = f"{text[:limit]}… ({len(text) - limit} more characters)"
    return text


def bounded_args(args: Mapping[str, Any], limit: int = MAX_ARG_CHARS) -> dict[str, Any]:
    """A refused command's arguments for the journal: numbers, booleans and None as they are, everything
    else as its `printable` repr of at most `limit` characters (one refused 1 MiB body is not a 1 MiB line)."""
    out: dict[str, Any] = {}
    for key, value in args.items():
        if value is None or isinstance(value, bool | int | float):
            out[key] = value
        else:
            out[key] = printable(repr(value), limit)
    return out


def _encodable(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True
