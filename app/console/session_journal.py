"""The part of `ConsoleSession` that writes the journal and resumes from it.

**Journal** (`journal_dir`): `app.console.journal.SessionJournal` writes the trajectory CSV and a
JSON-lines journal (commands, events, and every change of the filter state as an operation:
``load``, ``fresh``, ``cursor``, ``params``, ``speed``, ``start``, ``step``, ``skip``, ``restore``,
``live_reset``), each line flushed. A session started on a folder that holds a journal **resumes**:
it replays the operations since the last fresh state (the last ``load`` / ``fresh`` / ``live_reset``)
with the parameters in effect there, on the worker thread before any command. With the same seed,
network and log the replay is deterministic, so the session continues from the journal's last frame
with identical estimates (every replayed estimate is compared with the journal's; a difference is
reported as an event). Replaying costs one filter step per journaled frame. A live session cannot
replay frames: it restores the parameters and re-initialises around the journal's last estimate
(with its covariance's spread, at least the parameters' initial spread) at the first live frame.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.console.history import ChainStart
from app.console.journal import JOURNAL_NAME, JOURNAL_VERSION, LIVE_CUTS, LOG_CUTS, is_estimated_step
from app.console.user_text import bounded_args, printable
from bevpf_core.config.schema import FilterConfig
from bevpf_core.localization.runner import (
    FrameResult,
)
from bevpf_core.localization.search_region import (
    SearchRegion,
)

logger = logging.getLogger("bevpf.console")

# Settings of the console a journal must have been written with to be replayed exactly.
JOURNAL_MUST_MATCH = ("mode", "map", "method", "seed", "aerial_cache", "history_limit", "model")


class JournalReplay:
    """Journal writing and resume (worker thread only); a part of `ConsoleSession`."""

    def _journal_log_name(self) -> str:
        """The current log as the journal names it: "live", or the log's absolute path."""
        return "live" if self.live else str(self._log_path.resolve())


    def _session_record(self, resumed: bool) -> dict[str, Any]:
        return {
            "v": JOURNAL_VERSION,
            "mode": "live" if self.live else "log",
            "log": self._journal_log_name(),
            "map": str(Path(self.config.map.path).resolve()),
            "method": self.method,
            "seed": self.seed,
            "aerial_cache": self.aerial_cache,
            "history_limit": self.history_limit,
            "model": None if self.model_path is None else str(self.model_path.resolve()),
            "device": self.device,
            "config_params": self._config_params.model_dump(mode="json"),
            "resumed": resumed,
        }


    def _check_journal(self, records: list[dict[str, Any]]) -> None:
        """Refuse a journal written by a console that would not replay it the same way."""
        sessions = [r for r in records if r.get("type") == "session"]
        if not sessions:
            if records:
                raise ValueError(f"--journal {self.journal_dir}: {JOURNAL_NAME} has no session record")
            return
        written, mine = sessions[-1], self._session_record(False)
        if written.get("v") != JOURNAL_VERSION:
            raise ValueError(f"--journal {self.journal_dir}: journal version {written.get('v')!r}, "
                             f"this console writes version {JOURNAL_VERSION}")
        for key in JOURNAL_MUST_MATCH:
            if written.get(key) != mine[key]:
                raise ValueError(
                    f"--journal {self.journal_dir}: written by a console with {key} = {written.get(key)!r}, this "
                    f"one has {mine[key]!r}: a resume would not reproduce its state (use another journal folder, "
                    "or remove this one)"
                )


    def _journal_write(self, type: str, **fields: Any) -> None:
        if self._journal is None or self._replaying:
            return
        try:
            self._journal.write(type, **fields)
        except (OSError, ValueError) as exc:
            self._journal_failed(exc)


    def _journal_op(self, op: str, **fields: Any) -> None:
        self._journal_write("op", op=op, **fields)
        if op in (*LOG_CUTS, *LIVE_CUTS) and self._journal is not None and not self._replaying:  # a fresh state
            try:
                self._journal.new_trajectory()
            except OSError as exc:
                self._journal_failed(exc)


    def _journal_row(self, result: FrameResult) -> None:
        if self._journal is None or self._replaying:
            return
        try:
            self._journal.write_row(result)
        except OSError as exc:
            self._journal_failed(exc)


    def _journal_failed(self, exc: Exception) -> None:
        logger.error("console: the journal %s cannot be written (%s): journaling stopped", self.journal_dir, exc)
        journal, self._journal = self._journal, None
        if journal is not None:
            journal.close()
        self._add_event(f"journal {self.journal_dir}: cannot be written ({exc}): journaling stopped")


    def _journal_command(self, command: Any, error: BaseException | None) -> None:
        if self._journal is None:
            return
        args = {f.name: getattr(command, f.name) for f in dataclasses.fields(command)}
        if error is not None:  # a refused command is kept as what was refused and why, bounded
            args = bounded_args(args)
        self._journal_write("command", command=type(command).__name__, args=args, ok=error is None,
                            error=None if error is None else printable(f"{type(error).__name__}: {error}"))


    def _journal_marks(self) -> None:
        """The whole list of marks after a change (resume takes the last such record: `marks.marks_from_journal`)."""
        self._journal_write("marks", marks=[m.to_dict() for m in self._marks])

    def _estimate_fields(self) -> dict[str, Any]:
        """The journal's record of the current estimate: its stamp, pose (UTM) and std per axis."""
        last = self._stepper.last
        if last is None:
            return {"t": None, "estimate": None, "sigma": None}
        sigma = np.sqrt(np.clip(np.diag(last.covariance), 0.0, None))
        return {"t": float(last.timestamp_s), "estimate": last.pose_utm.tolist(), "sigma": sigma.tolist()}


    def _resume(self) -> None:
        """Reach the journal's state (worker thread, before any command); see the module docstring."""
        ops, self._pending_resume = self._pending_resume, []
        self._replaying = True
        try:
            text = self._resume_live(ops) if self.live else self._replay(ops)
        except Exception as exc:  # noqa: BLE001 - start fresh, and say so
            logger.exception("console: resuming from the journal %s failed", self.journal_dir)
            self._replaying = False
            self._work_progress = None
            if not self.live:
                self._fresh_log_state()
            self._journal_op("load", log=self._journal_log_name())
            self._journal_op("params", values=self._params.model_dump(mode="json"))
            text = (f"resuming from the journal {self.journal_dir} failed ({type(exc).__name__}: {exc}): "
                    f"started fresh on {self._log_path.name}")
            self._resumed = text
            self._add_event(text)
            self._publish(message=text, error=True)
            return
        finally:
            self._replaying = False
            self._work_progress = None
        self._resumed = text
        self._add_event(text)
        self._publish(message=text)


    def _replay(self, ops: list[dict[str, Any]]) -> str:
        kinds = [op.get("op") for op in ops]
        cuts = [i for i, kind in enumerate(kinds) if kind in LOG_CUTS]
        if not cuts:
            raise ValueError("the journal has no 'load' operation to start from")
        cut = cuts[-1]
        log = next(op["log"] for op in reversed(ops[: cut + 1]) if op.get("op") == "load")
        params = next((op for op in reversed(ops[:cut]) if op.get("op") == "params"), None)
        speed = next((op for op in reversed(ops[:cut]) if op.get("op") == "speed"), None)
        if log != self._journal_log_name():
            self._switch_log(Path(log))
        if params is not None:
            self._apply_params(FilterConfig.model_validate(params["values"]), "resume")
        if speed is not None:
            self._speed = float(speed["factor"])
        self._fresh_log_state(int(ops[cut].get("cursor", 0)) if kinds[cut] == "fresh" else 0)
        todo = ops[cut + 1 :]
        frames = 0
        differ: list[tuple[int, float]] = []
        shown = time.monotonic()
        for i, op in enumerate(todo):
            if self._closed:
                return f"resume stopped after {i} of {len(todo)} operations: the session closed"
            diff = self._replay_op(op)
            if op.get("op") in ("start", "step"):
                frames += 1
                if diff is not None:
                    differ.append((self._stepper.index, diff))
            if time.monotonic() - shown > 0.5:
                shown = time.monotonic()
                self._work_progress = (i + 1, len(todo))
                self._publish(message=f"resuming from the journal: operation {i + 1} of {len(todo)}")
        where = "not initialised" if self._stepper.index is None else f"at frame {self._stepper.index}"
        text = (f"resumed from the journal {self.journal_dir}: {len(todo)} operations replayed on "
                f"{self._log_path.name} ({frames} frames processed), {where}")
        if differ:
            k, d = differ[0]
            text += f"; {len(differ)} estimates differ from the journal's, first at frame {k} by {d:.3g} m"
        else:
            text += "; every estimate identical to the journal's"
        return text


    def _replay_op(self, op: dict[str, Any]) -> float | None:
        """Apply one journaled operation; for start / step, the distance of the estimate from the journal's
        (None when identical)."""
        kind = op.get("op")
        if kind == "params":
            self._apply_params(FilterConfig.model_validate(op["values"]), "resume")
        elif kind == "speed":
            self._speed = float(op["factor"])
        elif kind == "cursor":
            self._cursor = int(op["frame"])
        elif kind == "restore":
            self._restore(int(op["frame"]), "resume")
        elif kind == "skip":
            self._skip(self._stepper.checkpoint(), int(op["frame"]), str(op.get("error", "skipped")))
        elif kind in ("start", "step"):
            if kind == "start":
                pose = np.full(3, np.nan) if op["kind"] == "global" else np.asarray(op["pose"], dtype=np.float64)
                region = None if op.get("region") is None else SearchRegion.from_dict(op["region"])
                init = ChainStart(int(op["frame"]), op["kind"], pose, op.get("sigma_xy_m"), op.get("sigma_yaw_rad"),
                             region=region)
                self._transaction(lambda: self._start(init))
                if op.get("recovery"):
                    self._faults["estimate_recoveries"] += 1
            else:
                if self._stepper.index is None or self._stepper.index + 1 != int(op["frame"]):
                    raise ValueError(f"the journal steps to frame {op['frame']} from frame {self._stepper.index}")
                self._advance()
            want, last = op.get("estimate"), self._stepper.last
            got = None if last is None else last.pose_utm.tolist()
            if want == got:
                return None
            if want is None or got is None:
                return math.inf
            return float(math.hypot(want[0] - got[0], want[1] - got[1])) or 0.0
        else:
            raise ValueError(f"unknown journal operation {kind!r}")
        return None


    def _resume_live(self, ops: list[dict[str, Any]]) -> str:
        cuts = [i for i, op in enumerate(ops) if op.get("op") in LIVE_CUTS]
        cut = cuts[-1] if cuts else 0
        params = next((op for op in reversed(ops) if op.get("op") == "params"), None)
        speed = next((op for op in reversed(ops) if op.get("op") == "speed"), None)
        if params is not None:
            self._apply_params(FilterConfig.model_validate(params["values"]), "resume")
        if speed is not None:
            self._speed = float(speed["factor"])
        last = next((op for op in reversed(ops[cut:]) if is_estimated_step(op)), None)
        if last is None:
            return f"resumed the live session from the journal {self.journal_dir}: parameters restored"
        pose = np.asarray(last["estimate"], dtype=np.float64)
        sigma = [s if s is not None and math.isfinite(s) else 0.0 for s in (last.get("sigma") or (0.0, 0.0, 0.0))]
        sx = max(self._params.init_sigma_xy_m, sigma[0], sigma[1])
        sy = max(self._params.init_sigma_yaw_rad, sigma[2])
        self._auto_init = ChainStart(0, "pose", pose, sx, sy)
        return (f"resumed the live session from the journal {self.journal_dir}: parameters restored; the filter "
                f"re-initialises around the last estimate ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.3f} rad, "
                f"spread {sx:.2g} m / {math.degrees(sy):.1f} deg) at the first live frame")
