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

**Compaction.** ``journal.jsonl`` grows with every processed frame. When it passes ``max_bytes`` (and
twice its size after the last compaction, so a journal that cannot shrink is not rewritten on every
line), it is rewritten to the records a resume needs (`resume_records`: the last session record, the
last marks, and the operations `ConsoleSession`'s resume reads), plus one ``{"type": "compacted"}``
record saying where the rest went. The full file is kept as ``journal.<n>.jsonl`` (the newest
``keep_rotated`` of them). The compaction runs on a thread of its own (reading 64 MiB of records takes
seconds), and holds the writer only to copy the lines written meanwhile and swap the files. The new
file is moved over the old one (`os.replace`): a crash at any moment leaves either the old journal or
the compacted one, never neither. A live journal
compacts to a few records; a log's to the operations since its last fresh state, which a resume
replays one by one.
"""

from __future__ import annotations

import datetime
import json
import logging
import math
import os
import shutil
import threading
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from bevpf_core.localization.runner import CSV_COLUMNS, FrameResult

__all__ = ["JOURNAL_NAME", "JOURNAL_VERSION", "TRAJECTORY_NAME", "SessionJournal", "is_estimated_step", "read_journal",
           "read_journal_file", "resume_records"]

_log = logging.getLogger("bevpf.console")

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


def _now() -> str:
    """The time stamp of a record: UTC, ISO 8601, milliseconds."""
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")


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
    """The complete records of a journal folder's `journal.jsonl`, oldest first ([] when there is none).

    Raises:
        ValueError: a complete line is not a JSON object (the message names the file and line).
    """
    return read_journal_file(Path(folder) / JOURNAL_NAME)


def read_journal_file(path: Path | str) -> list[dict[str, Any]]:
    """The complete records of one journal file (`journal.jsonl` or a compacted-away ``journal.<n>.jsonl``),
    oldest first ([] when there is none); raises as `read_journal`."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open("rb") as f:
        return _parse_records(f, path)


def _parse_records(lines: Iterable[bytes], path: Path) -> list[dict[str, Any]]:
    """The complete lines of a journal file as records (a last line without its newline is left out).

    Line by line (not one split of the whole file): a compaction parses beside the session's worker,
    and one long call would hold the interpreter from it.
    """
    records: list[dict[str, Any]] = []
    for number, line in enumerate(lines, start=1):
        if not line.endswith(b"\n"):  # the last line, cut short by a crash
            break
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


def _lines_before(f: IO[bytes], end: int) -> Iterator[bytes]:
    """The lines of a file opened for reading, up to byte `end` (a line boundary)."""
    at = 0
    for line in f:
        if at >= end:
            return
        at += len(line)
        yield line


# The operations after which a resume starts from a fresh state (`session_journal.JournalReplay`).
LOG_CUTS = ("load", "fresh")
LIVE_CUTS = ("load", "live_reset")


def _last(records: Sequence[dict[str, Any]], wanted: Any, end: int | None = None) -> int | None:
    """Index of the last record in `records[:end]` for which `wanted(record)` holds, or None."""
    for i in range(len(records) if end is None else end, 0, -1):
        if wanted(records[i - 1]):
            return i - 1
    return None


def is_estimated_step(record: dict[str, Any]) -> bool:
    """A ``start`` / ``step`` operation with a whole estimate (a live resume re-initialises around the last one)."""
    estimate = record.get("estimate")
    return (record.get("type") == "op" and record.get("op") in ("start", "step") and estimate is not None
            and all(v is not None for v in estimate))


def resume_records(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The records of a journal that a resume reads, in their order: a journal of these alone resumes
    to the same state as the whole one.

    That is the last ``session`` and ``marks`` records, and of the operations: in a log session (the
    resume replays from the last ``load`` / ``fresh``) the last ``load`` up to that cut, the last
    ``params`` and ``speed`` before it, the cut and every operation after it; in a live session (the
    resume restores the parameters and the last estimate) the last ``load`` / ``live_reset``, the last
    ``params`` and ``speed``, and the last ``start`` / ``step`` after the cut. A journal with no cut
    keeps all its operations.
    """
    records = list(records)

    def kind(*types: str) -> Any:
        return lambda r: r.get("type") == "op" and r.get("op") in types

    last_session = _last(records, lambda r: r.get("type") == "session")
    keep = {last_session, _last(records, lambda r: r.get("type") == "marks")}
    session = {} if last_session is None else records[last_session]
    ops = [i for i, r in enumerate(records) if r.get("type") == "op"]
    live = session.get("mode") == "live"
    cut = _last(records, kind(*(LIVE_CUTS if live else LOG_CUTS)))
    if cut is None:
        keep.update(ops)
    elif live:
        step = _last(records, is_estimated_step)
        keep.update({cut, _last(records, kind("params")), _last(records, kind("speed")),
                     step if step is not None and step > cut else None})
    else:
        keep.update({_last(records, kind("load"), cut + 1), _last(records, kind("params"), cut),
                     _last(records, kind("speed"), cut)})
        keep.update(i for i in ops if i >= cut)
    return [records[i] for i in sorted(i for i in keep if i is not None)]


class SessionJournal:
    """Appends to a journal folder (created): `journal.jsonl` and `trajectory.csv`, flushed per line.

    Args:
        folder: the journal folder.
        max_bytes: compact `journal.jsonl` when it grows past this (see the module docstring), on a
            thread of its own so the writer does not wait for it; None: never.
        keep_rotated: how many compacted-away journals (``journal.<n>.jsonl``) to keep, the oldest
            deleted first; None: all.

    Attributes:
        folder, journal_path, trajectory_path: where it writes.
        records_written, rows_written: lines written by this object.
        compactions: compactions done by this object.

    One writer (the session's worker thread); a compaction runs beside it, and takes the writer's lock
    only to copy the lines written meanwhile and swap the files.
    """

    def __init__(self, folder: Path | str, *, max_bytes: int | None = None, keep_rotated: int | None = None) -> None:
        if max_bytes is not None and max_bytes <= 0 or keep_rotated is not None and keep_rotated < 0:
            raise ValueError(f"need max_bytes > 0 and keep_rotated ≥ 0, got {max_bytes}, {keep_rotated}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.journal_path = self.folder / JOURNAL_NAME
        self.trajectory_path = self.folder / TRAJECTORY_NAME
        self._compacting_path = self.folder / (JOURNAL_NAME + ".compacting")
        self._compacting_path.unlink(missing_ok=True)  # a compaction a crash interrupted: the journal is whole
        _cut_torn_line(self.journal_path)
        _cut_torn_line(self.trajectory_path)
        self._lock = threading.Lock()  # the writer's: held to append a line, and for a compaction's swap
        self._one_compaction = threading.Lock()
        self._journal = self.journal_path.open("a", encoding="utf-8")
        self._journal_bytes = self.journal_path.stat().st_size
        self._max_bytes = max_bytes
        self._keep_rotated = keep_rotated
        self._compact_at = max_bytes
        self._compactor: threading.Thread | None = None
        self._last_t = self._open_trajectory()
        self.records_written = 0
        self.rows_written = 0
        self.compactions = 0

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
        """Append one record `{"type": type, "time": <UTC ISO 8601>, **fields}` and flush it; past the
        bound, start a compaction (unless one runs)."""
        record = {"type": type, "time": _now(), **fields}
        line = json.dumps(_jsonable(record), allow_nan=False) + "\n"
        with self._lock:
            self._journal.write(line)
            self._journal.flush()
            self.records_written += 1
            self._journal_bytes += len(line.encode("utf-8"))
            due = self._compact_at is not None and self._journal_bytes > self._compact_at
            if due and self._compactor is None:
                self._compactor = threading.Thread(target=self._compact_in_background, name="journal-compaction",
                                                   daemon=True)
                self._compactor.start()

    def rotated(self) -> list[Path]:
        """The compacted-away journals kept (``journal.<n>.jsonl``), oldest first."""
        return [path for _, path in self._numbered(JOURNAL_NAME)]

    def _numbered(self, name: str) -> list[tuple[int, Path]]:
        """The kept files ``<stem>.<n><suffix>`` of a file `name` in the folder, with their n, by n."""
        stem, suffix = os.path.splitext(name)
        numbered = []
        for path in self.folder.glob(f"{stem}.*{suffix}"):
            middle = path.name[len(stem) + 1 : -len(suffix)]
            if middle.isdigit():
                numbered.append((int(middle), path))
        return sorted(numbered)

    def wait_compaction(self, timeout_s: float | None = None) -> None:
        """Wait for a compaction that runs (nothing when none does)."""
        compactor = self._compactor
        if compactor is not None:
            compactor.join(timeout_s)

    def compact(self) -> Path:
        """Compact now, in this thread (after any running compaction): rewrite `journal.jsonl` to
        `resume_records` of it and keep the full file as ``journal.<n>.jsonl`` (then delete the oldest
        beyond `keep_rotated`). Returns the kept file's path.

        Raises:
            OSError, ValueError: the folder cannot be written, or the journal holds a line that is not a
                record (the journal is then as before the call).
        """
        self.wait_compaction()
        return self._compact()

    def _compact_in_background(self) -> None:
        try:
            self._compact()
        except (OSError, ValueError) as exc:  # the journal is whole; try again when it has doubled
            _log.warning("journal %s: compaction failed (%s); journaling goes on uncompacted", self.folder, exc)
            with self._lock:
                self._compact_at = 2 * self._journal_bytes
        finally:
            with self._lock:
                self._compactor = None

    def _compact(self) -> Path:
        with self._one_compaction:  # one at a time: each reads the file the previous one left
            return self._compact_prefix()

    def _compact_prefix(self) -> Path:
        with self._lock:
            end = self._journal_bytes  # every line up to here is complete and flushed
        try:
            with self.journal_path.open("rb") as f:  # the writer only appends: this prefix stays as read
                records = _parse_records(_lines_before(f, end), self.journal_path)
            kept = resume_records(records)
            taken = self._numbered(JOURNAL_NAME)
            rotated = self.folder / f"journal.{taken[-1][0] + 1 if taken else 1}.jsonl"
            kept.append({"type": "compacted", "time": _now(), "rotated": rotated.name, "records": len(records),
                         "kept": len(kept)})
            with self._compacting_path.open("wb") as out:
                for record in kept:
                    out.write((json.dumps(_jsonable(record), allow_nan=False) + "\n").encode("utf-8"))
                with self._lock:  # the writer waits from here: copy what it wrote meanwhile, then swap
                    self._journal.flush()
                    with self.journal_path.open("rb") as f:
                        f.seek(end)
                        shutil.copyfileobj(f, out)
                    out.flush()
                    os.fsync(out.fileno())
                    try:
                        os.link(self.journal_path, rotated)  # the full journal, under its new name
                    except OSError:  # a file system without hard links
                        shutil.copy2(self.journal_path, rotated)
                    os.replace(self._compacting_path, self.journal_path)
                    self._journal.close()
                    self._journal = self.journal_path.open("a", encoding="utf-8")
                    self._journal_bytes = self.journal_path.stat().st_size
                    self._compact_at = max(self._max_bytes or 0, 2 * self._journal_bytes)
                    self.compactions += 1
        finally:
            self._compacting_path.unlink(missing_ok=True)
        if self._keep_rotated is not None:
            for old in self.rotated()[: -self._keep_rotated or None]:
                old.unlink(missing_ok=True)
        return rotated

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
        taken = self._numbered(TRAJECTORY_NAME)
        kept = self.folder / f"trajectory.{taken[-1][0] + 1 if taken else 1}.csv"
        self.trajectory_path.rename(kept)
        self._last_t = self._open_trajectory()
        return kept

    def close(self) -> None:
        """Close the files, after any running compaction."""
        self.wait_compaction()
        for f in (self._journal, self._csv):
            if not f.closed:
                f.close()

    def __repr__(self) -> str:
        return f"SessionJournal({self.folder}, {self.records_written} records, {self.rows_written} rows written)"
