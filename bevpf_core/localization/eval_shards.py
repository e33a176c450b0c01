"""What lets an evaluation resume, split and merge: run fingerprints, shards and their markers.

* A run's **fingerprint** (`fingerprint_of`) is what determines its output: its `RunSpec`, the config
  sections it reads (its own config, per-method settings included) and the checkpoint's SHA-256. A
  finished run leaves it in ``eval_run.json``; `finished_record` finds a run finished when the stored
  fingerprint describes the same run (`same_run`, which tolerates fields added since at their
  defaults).
* A **shard** (`Shard`, `shard_numbers`) is one part of an evaluation's plan, dealt out method by
  method; a finished shard leaves a marker ``shards/shard-<i>-of-<n>.json`` recording its evaluation
  (`IDENTITY_KEYS`), which `read_marker` reads and `check_markers` checks before
  `evaluate.merge_evaluation` gathers the runs.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

from bevpf_core.config.schema import BevpfConfig
from bevpf_core.localization.runner import INFERENCE_MODEL_KEYS, RunSpec

__all__ = [
    "EVAL_RUN_NAME",
    "FINGERPRINT_SECTIONS",
    "IDENTITY_KEYS",
    "SHARDS_DIR_NAME",
    "MergeError",
    "Shard",
    "check_markers",
    "file_sha256",
    "fingerprint_of",
    "finished_record",
    "read_marker",
    "same_run",
    "shard_numbers",
]

EVAL_RUN_NAME = "eval_run.json"
"""The record a finished run leaves in its folder: its fingerprint and wall seconds."""
SHARDS_DIR_NAME = "shards"
"""The folder of an evaluation where finished shards leave their markers."""
FINGERPRINT_SECTIONS = ("filter", "map", "source", "model", "global_init", "recovery")
"""The config sections a run's output depends on (of `model` only the inference settings)."""
IDENTITY_KEYS = ("spec", "config", "targets", "model_sha256")
"""What a shard marker records of its evaluation; the markers of one evaluation agree on all of it."""


class MergeError(ValueError):
    """A sharded evaluation that cannot be merged: no shard markers, markers of different evaluations,
    shards that did not finish, planned runs that no shard or more than one made (each named with the
    shard that should have made it)."""


# ---------------------------------------------------------------------------------------- fingerprints


def file_sha256(path: Path | str) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def fingerprint_of(run_spec: RunSpec, config: BevpfConfig, model_sha256: str | None) -> dict[str, Any]:
    """What determines a run's output: its spec, the config sections it reads (of the model section
    only the inference settings: the architecture is the checkpoint's) and the checkpoint's content
    (None for a method without a network)."""
    data = config.model_dump(mode="json")
    data["model"] = {k: data["model"][k] for k in INFERENCE_MODEL_KEYS}
    return json.loads(json.dumps({  # through JSON: tuples become lists, as in the stored record
        "run": run_spec.to_dict(),
        "config": {k: data[k] for k in FINGERPRINT_SECTIONS},
        "model_sha256": model_sha256,
    }))


def same_run(stored: Any, current: Any, default: Any) -> bool:
    """`stored` (an earlier run's fingerprint) describes the same run as `current`.

    A key that `current` has and `stored` lacks (a field added to `RunSpec` or the config since) is
    the same when its current value is that field's default, which is what the earlier code did;
    keys the current one lacks (a field removed since) make it another run.
    """
    if not (isinstance(stored, dict) and isinstance(current, dict)):
        return stored == current
    if not set(stored) <= set(current):
        return False
    default = default if isinstance(default, dict) else {}
    for key, value in current.items():
        if key in stored:
            if not same_run(stored[key], value, default.get(key)):
                return False
        elif key not in default or value != default[key]:
            return False
    return True


def finished_record(run_dir: Path, log_path: Path, fingerprint: Mapping[str, Any]) -> dict[str, Any] | None:
    """The ``eval_run.json`` of the run in `run_dir` when it finished with `fingerprint` (`same_run`), else None.

    Of the stored record's config only the fingerprint's sections are compared (records may hold more).

    Args:
        run_dir: the run folder.
        log_path: the run's recording (the defaults of `RunSpec` need one).
        fingerprint: the run's current fingerprint (`fingerprint_of`).
    """
    record_path = run_dir / EVAL_RUN_NAME
    if not (run_dir / "summary.json").is_file() or not record_path.is_file():
        return None
    try:
        record = json.loads(record_path.read_text())
        stored = record["fingerprint"]
        stored = {"run": stored["run"],
                  "config": {k: v for k, v in stored["config"].items() if k in FINGERPRINT_SECTIONS},
                  "model_sha256": stored["model_sha256"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None
    defaults = fingerprint_of(RunSpec(log_path=log_path), BevpfConfig(), None)
    return record if same_run(stored, fingerprint, defaults) else None


# ---------------------------------------------------------------------------------------------- shards


class _MethodRun(Protocol):
    """A planned run, as far as sharding looks at it (`evaluate.PlannedRun`)."""

    @property
    def method(self) -> str: ...


RunT = TypeVar("RunT", bound=_MethodRun)


def shard_numbers(plan: Sequence[_MethodRun], count: int) -> list[int]:
    """The shard (1 … `count`) of each run of `plan`, dealt out in turn method by method.

    The runs are taken method by method (in the order the methods first appear in the plan, i.e.
    `EvalSpec.methods`), each method's in plan order, and dealt to shards 1, 2, …, count, 1, 2, …; so
    every shard gets its share of each method (the particle filters cost far more than dead
    reckoning or GPS), and the assignment depends only on the plan.
    """
    methods = list(dict.fromkeys(run.method for run in plan))
    order = sorted(range(len(plan)), key=lambda i: methods.index(plan[i].method))  # stable: plan order within
    numbers = [0] * len(plan)
    for position, i in enumerate(order):
        numbers[i] = position % count + 1
    return numbers


@dataclass(frozen=True)
class Shard:
    """Shard `index` of `count`: one part of an evaluation's plan (`shard_numbers`), for one process
    or machine of a cluster job; `evaluate.merge_evaluation` puts the parts together.

    Attributes:
        index: which part, 1 … count (1-based, as Slurm's ``--array=1-N``; a Kubernetes Indexed
            Job's ``JOB_COMPLETION_INDEX`` counts from 0: give it + 1).
        count: number of parts, ≥ 1.
    """

    index: int
    count: int

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError(f"--shard {self}: N must be ≥ 1")
        if not 1 <= self.index <= self.count:
            raise ValueError(f"--shard {self}: I must be in 1..N (shards are numbered from 1)")

    @classmethod
    def parse(cls, text: str) -> Shard:
        """``"I/N"`` (e.g. ``"3/8"``) as a `Shard`.

        Raises:
            ValueError: not two whole numbers with a slash, N < 1, or I outside 1 … N.
        """
        match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
        if match is None:
            raise ValueError(f"--shard {text!r}: expected I/N, e.g. 3/8 (shard I of N, I from 1)")
        return cls(int(match[1]), int(match[2]))

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"

    @property
    def marker_name(self) -> str:
        """The file a finished shard leaves in ``<out>/shards/``, e.g. ``shard-3-of-8.json``."""
        return f"shard-{self.index}-of-{self.count}.json"

    def select(self, plan: Sequence[RunT]) -> list[RunT]:
        """This shard's runs of `plan`, in plan order."""
        return [run for run, number in zip(plan, shard_numbers(plan, self.count)) if number == self.index]


# --------------------------------------------------------------------------------------------- markers


def read_marker(path: Path) -> tuple[Shard, dict[str, Any]]:
    """A shard marker: its `Shard` and its content (`IDENTITY_KEYS` and the shard's run counts).

    Raises:
        MergeError: not JSON, or not a marker (the file and what is wrong named).
    """
    what = "not a shard marker of `bevpf eval --shard`"
    try:
        marker = json.loads(path.read_text())
        shard = Shard(int(marker["shard"]["index"]), int(marker["shard"]["count"]))
        absent = [key for key in (*IDENTITY_KEYS, "runs") if key not in marker]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MergeError(f"{path}: {what} ({type(exc).__name__}: {exc})") from None
    if absent:
        raise MergeError(f"{path}: {what} (no {', '.join(absent)})")
    return shard, marker


def check_markers(markers: Mapping[Path, tuple[Shard, dict[str, Any]]], where: str) -> tuple[int, dict[str, Any]]:
    """Check that `markers` (path → `read_marker`) are the shards of one evaluation, each shard once.

    Args:
        markers: the markers found, at least one.
        where: the folders searched, for the messages.

    Returns:
        The shard count N and the first marker (the evaluation they all record).

    Raises:
        MergeError: markers of different shard counts or evaluations (the keys that differ named), or
            one shard's marker in two folders.
    """
    (first_path, (first_shard, first)), *others = markers.items()
    count = first_shard.count
    seen = {first_shard.index: first_path}
    for path, (shard, marker) in others:
        if shard.count != count:
            raise MergeError(f"{path} is shard {shard}, {first_path} shard {first_shard}: the shards of one "
                             "evaluation have one N")
        if shard.index in seen:
            raise MergeError(f"shard {shard} left a marker in both {seen[shard.index]} and {path}: name each "
                             "shard's folder once")
        seen[shard.index] = path
        differing = [key for key in IDENTITY_KEYS if marker[key] != first[key]]
        if differing:
            raise MergeError(f"{path} and {first_path} are shards of different evaluations "
                             f"(they differ in {', '.join(differing)})")
    return count, first
