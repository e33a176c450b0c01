"""Timeline marks: the operator marks a frame ("lost here", free text) while watching a log.

Marks are kept by frame in the session (`ConsoleSession`, commands `AddMark` / `RemoveMarks`), shown on
the page's transport bar, listed in the report and exported with the trajectory (``GET /api/marks``,
JSON or CSV, and in ``GET /api/trajectory``). The journal holds the whole list after each change (a
``marks`` record), so a resumed session has the marks it had; opening another log or resetting the
live source clears them (their frames belong to the old log).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from app.console.commands import InvalidCommand
from app.console.user_text import printable

MAX_MARKS = 1000
"""Marks a session keeps (the oldest frames' go first beyond it)."""
MAX_MARK_CHARS = 200
"""The longest mark text."""


@dataclass(frozen=True)
class Mark:
    """One mark.

    Attributes:
        frame: the frame marked.
        text: the operator's words (valid Unicode, at most `MAX_MARK_CHARS`).
        t_s: seconds since the log's first frame at that frame, or None when unknown.
    """

    frame: int
    text: str
    t_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"frame": self.frame, "text": self.text,
                "t_s": None if self.t_s is None or not math.isfinite(self.t_s) else float(self.t_s)}


def checked_text(text: Any) -> str:
    """A mark's text as given, stripped.

    Raises:
        InvalidCommand: not a string, empty, or longer than `MAX_MARK_CHARS`.
    """
    if not isinstance(text, str):
        raise InvalidCommand(f"a mark's text must be a string, got {type(text).__name__}")
    text = printable(text.strip(), 10 * MAX_MARK_CHARS)
    if not text:
        raise InvalidCommand("a mark needs a text (e.g. 'lost here')")
    if len(text) > MAX_MARK_CHARS:
        raise InvalidCommand(f"a mark's text has at most {MAX_MARK_CHARS} characters, got {len(text)}")
    return text


def marks_from_journal(records: Iterable[dict[str, Any]]) -> list[Mark]:
    """The marks of a journal: its last ``marks`` record after the last log it opened (none before)."""
    marks: list[Mark] = []
    for record in records:
        if record.get("type") == "op" and record.get("op") in ("load", "live_reset"):
            marks = []
        elif record.get("type") == "marks" and isinstance(record.get("marks"), list):
            marks = [Mark(int(m["frame"]), str(m["text"]), m.get("t_s")) for m in record["marks"]
                     if isinstance(m, dict) and "frame" in m and "text" in m]
    return marks


def marks_csv(marks: Iterable[Mark]) -> str:
    """The marks as CSV: frame, t_s, text."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["frame", "t_s", "text"])
    for mark in marks:
        writer.writerow([mark.frame, "" if mark.t_s is None else repr(float(mark.t_s)), mark.text])
    return out.getvalue()
