"""Checkpoints of BEV-Patch-Net: full training state for `--resume`, and weights-only exports for shipping.

Both kinds are `torch.save` dictionaries of tensors and plain Python values (loadable with
`weights_only=True`), holding the model config, the resolved training config, the git revision of the
code that wrote them and the metrics history:

- `kind: "training"` — also the criterion (temperature), optimizer, scheduler and gradient-scaler
  states, the epoch / step counters and the torch random state: everything `resume` needs.
- `kind: "weights"` — the network's weights only, optionally as float16 (half the size; the loader
  casts them back to float32).

Both also carry `inference`: the filter settings the network is meant to run with — today the
likelihood temperature `filter.tau_s`, set to the InfoNCE temperature it learned (the paper's
τ_s = 1 suits the published network's score scale, not ours). Runs, evaluations and the console
start from these unless the user gives a filter config, so a shipped model needs no `--filter`.

`load_checkpoint(path, device)` reads either kind and returns the network in eval mode and a
`CheckpointInfo`.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from bevpf_core.config.model import ModelConfig
from bevpf_core.config.training import TrainingConfig
from bevpf_core.networks.model import BevPatchNet, empty_model

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "CheckpointInfo",
    "export_weights",
    "git_revision",
    "inference_settings",
    "load_checkpoint",
    "read_checkpoint",
    "read_checkpoint_info",
    "save_training_checkpoint",
]

CHECKPOINT_FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or not one of ours; the message names the file."""


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint says about itself.

    Attributes:
        path: the file.
        kind: "training" or "weights".
        model_config: the architecture.
        training_config: the resolved training config it was trained with (None if unknown).
        git_revision: `git rev-parse HEAD` of the code that wrote it, or "unknown".
        epoch: completed epochs.
        step: optimiser steps taken.
        history: per-epoch metrics (dicts of floats).
        weights_dtype: dtype the weights are stored in ("float32", "float16").
        inference: config sections to run the network with, e.g. ``{"filter": {"tau_s": 0.048}}``
            (empty for checkpoints written before this entry existed).
    """

    path: Path
    kind: str
    model_config: ModelConfig
    training_config: TrainingConfig | None
    git_revision: str
    epoch: int
    step: int
    history: list[dict[str, Any]] = field(default_factory=list)
    weights_dtype: str = "float32"
    inference: dict[str, dict[str, Any]] = field(default_factory=dict)


def inference_settings(temperature: float) -> dict[str, dict[str, Any]]:
    """The `inference` entry of a checkpoint whose criterion learned InfoNCE temperature `temperature`."""
    return {"filter": {"tau_s": round(float(temperature), 4)}}


def _criterion_inference(criterion: nn.Module) -> dict[str, dict[str, Any]]:
    """`inference_settings` of a criterion with a learnable temperature (`BevPatchCriterion`); {} otherwise."""
    temperature = getattr(criterion, "temperature", None)
    return inference_settings(temperature.temperature) if hasattr(temperature, "temperature") else {}


def git_revision(where: Path | None = None) -> str:
    """`git rev-parse HEAD` of the repository holding `where` (default: this package), or "unknown"."""
    cwd = Path(where) if where is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and rev else "unknown"


def _atomic_save(obj: dict[str, Any], path: Path) -> Path:
    """`torch.save` to a temporary file, then rename: a crash never leaves a half-written checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)
    return path


def save_training_checkpoint(
    path: Path,
    *,
    model: BevPatchNet,
    criterion: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    scaler: torch.amp.GradScaler | None,
    training_config: TrainingConfig,
    epoch: int,
    step: int,
    history: list[dict[str, Any]],
    revision: str | None = None,
) -> Path:
    """Write the full training state (see the module docstring).

    Args:
        path: the `.pt` file to write (atomically).
        model, criterion, optimizer, scheduler, scaler: the training objects.
        training_config: the resolved config of the run.
        epoch: epochs completed; step: optimiser steps taken.
        history: the metrics history.
        revision: the git revision (default: `git_revision()`).

    Returns:
        `path`.
    """
    return _atomic_save(
        {
            "format": CHECKPOINT_FORMAT,
            "kind": "training",
            "model_config": model.config.model_dump(mode="json"),
            "training_config": training_config.model_dump(mode="json"),
            "git_revision": revision or git_revision(),
            "epoch": int(epoch),
            "step": int(step),
            "history": list(history),
            "inference": _criterion_inference(criterion),
            "model": model.state_dict(),
            "criterion": criterion.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict() if scaler is not None else None,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        },
        path,
    )


def read_checkpoint(path: Path | str) -> dict[str, Any]:
    """The raw checkpoint dictionary (tensors on the CPU).

    Raises:
        CheckpointError: missing file, not a torch file, or not a bevpf checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors alike for damaged files
        raise CheckpointError(f"{path}: not a readable torch checkpoint: {exc}") from None
    if not isinstance(data, dict) or data.get("kind") not in ("training", "weights") or "model" not in data:
        raise CheckpointError(f"{path}: not a bevpf checkpoint (no 'kind' / 'model' entries)")
    if data.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {data.get('format')!r}, this code reads {CHECKPOINT_FORMAT}")
    return data


def _info(path: Path, data: dict[str, Any]) -> CheckpointInfo:
    try:
        model_config = ModelConfig.model_validate(data["model_config"])
        training = data.get("training_config")
        training_config = TrainingConfig.model_validate(training) if training is not None else None
    except ValueError as exc:
        raise CheckpointError(f"{path}: its configs do not validate against this code's schemas: {exc}") from None
    dtypes = {v.dtype for v in data["model"].values() if v.is_floating_point()}
    return CheckpointInfo(
        path=path,
        kind=data["kind"],
        model_config=model_config,
        training_config=training_config,
        git_revision=str(data.get("git_revision", "unknown")),
        epoch=int(data.get("epoch", 0)),
        step=int(data.get("step", 0)),
        history=list(data.get("history", [])),
        weights_dtype="float16" if torch.float16 in dtypes else "float32",
        inference={k: dict(v) for k, v in (data.get("inference") or {}).items()},
    )


def read_checkpoint_info(path: Path | str) -> CheckpointInfo:
    """What a checkpoint says about itself, without building the network (see `CheckpointInfo`)."""
    path = Path(path)
    return _info(path, read_checkpoint(path))


def load_checkpoint(path: Path | str, device: torch.device | str = "cpu") -> tuple[BevPatchNet, CheckpointInfo]:
    """The network of a training checkpoint or a weights export, in eval mode, float32, on `device`.

    The network is built without weights (`networks.model.empty_model`) and takes the checkpoint's
    tensors as its own, so no weights are initialised only to be overwritten, and the caller's global
    random stream is not drawn from. Backbone weight paths in the stored config are not read again:
    the checkpoint holds every weight.

    Raises:
        CheckpointError: see `read_checkpoint`; also when the weights do not fit the stored architecture.
    """
    path = Path(path)
    data = read_checkpoint(path)
    info = _info(path, data)
    model = empty_model(info.model_config)
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in data["model"].items()}
    try:
        model.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as exc:
        raise CheckpointError(
            f"{path}: weights do not fit the stored '{info.model_config.name}' architecture: {exc}"
        ) from None
    return model.to(device).eval(), info


def export_weights(source: Path | str, out: Path | str, *, half: bool = True) -> Path:
    """Write the weights-only export of a checkpoint (for shipping with the console / runner).

    Args:
        source: a training checkpoint (or an export).
        out: the `.pt` file to write.
        half: store floating-point weights as float16.

    Returns:
        `out`.
    """
    data = read_checkpoint(source)
    weights = {
        k: (v.half() if half and v.is_floating_point() else v).contiguous() for k, v in data["model"].items()
    }
    return _atomic_save(
        {
            "format": CHECKPOINT_FORMAT,
            "kind": "weights",
            "model_config": data["model_config"],
            "training_config": data.get("training_config"),
            "git_revision": data.get("git_revision", "unknown"),
            "epoch": data.get("epoch", 0),
            "step": data.get("step", 0),
            "history": data.get("history", []),
            "inference": data.get("inference") or {},
            "model": weights,
        },
        Path(out),
    )
