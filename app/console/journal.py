"""The console's session journal: what the operator and the filter did, written as it happens.

A journal folder holds two append-only files, each line flushed to the operating system as soon as it
is written (a crash of the process loses at most the frame being processed):

- ``journal.jsonl``: one JSON object per line. ``{"type": "session", ...}`` when a console starts on
  the folder (mode, log, map, method, seed, model, the config's filter parameters);
  ``{"type": "command", ...}`` for every operator command, with its arguments and whether it
  succeeded; ``{"type": "event", ...}`` for recovery and operator events; and ``{"type": "op", ...}``
  for every change of the filter state, in order — the operations a restarted console replays to
  reach the same state (`ConsoleSession` documents them and the resume).
- ``trajectory.csv``: the estimates in `runner.CSV_COLUMNS` (the file `bevpf run` writes, floats in
  `repr`, which reads back exactly; `bevpf ate` and `evaluation.read_csv` read it), in strictly
  increasing time: a processed frame is appended when its stamp is after the last row's. A forward
  run (live, or a log played through) writes every frame; a frame processed again after a step
  back, a re-run or a re-initialisation is not written again (the journal's ``op`` records hold
  every estimate). A fresh start (another log, a reset, a live-source reset) begins a new file: the
  previous one is kept as ``trajectory.<n>.csv``.

A line cut short by a crash (no final newline) is ignored when reading and cut off before appending,
so the files stay valid.
"""

from __future__ import annotations

import datetime
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from bevpf_core.localization.runner import CSV_COLUMNS, FrameResult

__all__ = ["JOURNAL_NAME", "JOURNAL_VERSION", "TRAJECTORY_NAME", "SessionJournal", "read_journal"]

JOURNAL_NAME = "journal.jsonl"
TRAJECTORY_NAME = "trajectory.csv"
JOURNAL_VERSION = 1


def _jsonable(value: Any) -> Any:
    """JSON-ready data: numpy → Python, paths → strings, non-finite floats → None, mappings → dicts."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return repr(value)


def _cut_torn_line(path: Path) -> None:
    """Cut a last line without its newline (a write interrupted by a crash)."""
    if not path.is_file():
        return
    with path.open("rb+") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return
        # Walk back to the last newline (the torn line is short: one record).
        pos, step = size, 4096
        while pos > 0:
            start = max(0, pos - step)
            f.seek(start)
            chunk = f.read(pos - start)
            i = chunk.rfind(b"\n")
            if i >= 0:
                f.truncate(start + i + 1)
                return
            pos = start
        f.truncate(0)


def read_journal(folder: Path | str) -> list[dict[str, Any]]:
    """The complete records of a journal folder, oldest first ([] when there is none).

    Raises:
        ValueError: a complete line is not a JSON object (the message names the file and line).
    """
    path = Path(folder) / JOURNAL_NAME
    if not path.is_file():
        return []
    data = path.read_bytes()
    records: list[dict[str, Any]] = []
    lines = data.split(b"\n")
    for number, line in enumerate(lines[:-1], start=1):  # the last piece is "" or a torn line
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError as exc:
            raise ValueError(f"{path}, line {number}: not JSON ({exc})") from None
        if not isinstance(record, dict) or "type" not in record:
            raise ValueError(f"{path}, line {number}: not a journal record (a JSON object with a 'type')")
        records.append(record)
    return records


class SessionJournal:
    """Appends to a journal folder (created): `journal.jsonl` and `trajectory.csv`, flushed per line.

    Args:
        folder: the journal folder.

    Attributes:
        folder, journal_path, trajectory_path: where it writes.
        records_written, rows_written: lines written by this object.

    Not thread-safe: the session's worker thread is its only writer.
    """

    def __init__(self, folder: Path | str) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.journal_path = self.folder / JOURNAL_NAME
        self.trajectory_path = self.folder / TRAJECTORY_NAME
        _cut_torn_line(self.journal_path)
        _cut_torn_line(self.trajectory_path)
        self._journal = self.journal_path.open("a", encoding="utf-8")
        self._last_t = self._open_trajectory()
        self.records_written = 0
        self.rows_written = 0

    def _open_trajectory(self) -> float | None:
        """Open the trajectory file for appending (a header if new); the stamp of its last row, or None."""
        path = self.trajectory_path
        last_t = None
        if path.is_file() and path.stat().st_size > 0:
            with path.open("rb") as f:
                f.seek(max(0, path.stat().st_size - 8192))
                lines = f.read().splitlines()
            if lines and not lines[-1].startswith(CSV_COLUMNS[0].encode() + b","):
                last_t = float(lines[-1].split(b",", 1)[0])
        self._csv = path.open("a", encoding="utf-8")
        if last_t is None and self._csv.tell() == 0:
            self._csv.write(",".join(CSV_COLUMNS) + "\n")
            self._csv.flush()
        return last_t

    def write(self, type: str, **fields: Any) -> None:
        """Append one record `{"type": type, "time": <UTC ISO 8601>, **fields}` and flush it."""
        record = {"type": type, "time": datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds"),
                  **fields}
        self._journal.write(json.dumps(_jsonable(record), allow_nan=False) + "\n")
        self._journal.flush()
        self.records_written += 1

    def write_row(self, result: FrameResult) -> bool:
        """Append the result's trajectory row (`CSV_COLUMNS`) and flush it, if its stamp is after the last
        row's; returns whether it was written."""
        t = float(result.timestamp_s)
        if self._last_t is not None and not t > self._last_t:
            return False
        self._csv.write(",".join(repr(v) for v in result.csv_row()) + "\n")
        self._csv.flush()
        self._last_t = t
        self.rows_written += 1
        return True

    def new_trajectory(self) -> Path | None:
        """Begin a new trajectory file (after a fresh start); the current one, if it has rows, is kept as
        ``trajectory.<n>.csv`` (n: one more than the highest kept). Returns that path, or None."""
        if self._last_t is None:
            return None
        self._csv.close()
        taken = [int(p.suffixes[0][1:]) for p in self.folder.glob("trajectory.*.csv")
                 if len(p.suffixes) == 2 and p.suffixes[0][1:].isdigit()]
        kept = self.folder / f"trajectory.{max(taken, default=0) + 1}.csv"
        self.trajectory_path.rename(kept)
        self._last_t = self._open_trajectory()
        return kept

    def close(self) -> None:
        for f in (self._journal, self._csv):
            if not f.closed:
                f.close()

    def __repr__(self) -> str:
        return f"SessionJournal({self.folder}, {self.records_written} records, {self.rows_written} rows written)"
