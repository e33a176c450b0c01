"""Training loop of BEV-Patch-Net: `train(...)` is the library entry point of `bevpf train`.

One optimiser step: encode B frames and their aerial crops, score 1 + N candidates per frame, add
the other frames' positives as cross-batch negatives, and minimise `BevPatchCriterion` with AdamW
(gradient clipping; autocast + gradient scaling on CUDA). Validation scores the same number of
candidates on held-out routes with fixed negatives and reports Recall@1/5/10, z-separation and the
AUROC of σ for top-1 failures (`metrics.RetrievalMetrics`).

Files written to the run folder:
    config.yaml       the resolved config (model, training, data, device)
    last.pt           training checkpoint after the latest epoch (and every `checkpoint_every_steps`)
    best.pt           the training checkpoint with the best `validation.best_metric` (when one is set)
    weights.pt        weights-only export of best.pt (else last.pt), float16 when `export_half`
    history.jsonl     one JSON object per epoch: train and validation metrics, timings
    steps.csv         per step: loss terms, temperature, learning rate, seconds in data / compute

Randomness: the initial weights, dropout and shuffling come from `training.seed` (the global torch
generator is seeded inside `torch.random.fork_rng`, so the caller's state is restored afterwards);
samples draw from per-sample generators (see `samples`). Resuming restores the random state too.

Several processes (`torchrun`, `distributed`): the global batch is still `training.batch_size`; each
rank encodes its share through `DistributedDataParallel` (gradients averaged over the ranks), the
encodings of all ranks are gathered with their gradients, and every rank computes the loss of the
whole global batch, cross-batch negatives included — the same loss a single process computes, so the
logged loss and metrics are the global batch's. The initial weights are rank 0's (DDP broadcasts
them). Augmentations are per sample and do not depend on the world size; dropout draws from the
global generator, which ranks other than 0 seed with their own stream, so runs with dropout > 0 match
a single process in distribution only. Rank 0 alone writes the files and shows progress; it validates
while the others wait.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
import warnings
from collections import deque
from collections.abc import Iterator, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, fields
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
import yaml
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from bevpf_core.config.model import ModelConfig
from bevpf_core.config.training import TrainingConfig
from bevpf_core.data.dataset import load_dataset
from bevpf_core.networks.model import BevOutput, BevPatchNet, build_model
from bevpf_core.networks.patch_sampler import feature_transform
from bevpf_core.training.checkpoint import (
    CheckpointError,
    export_weights,
    git_revision,
    read_checkpoint,
    save_training_checkpoint,
)
from bevpf_core.training.distributed import (
    DistributedContext,
    GlobalBatchSampler,
    barrier,
    broadcast_from_main,
    gather_rows,
    process_group,
)
from bevpf_core.training.losses import BevPatchCriterion, LossTerms
from bevpf_core.training.metrics import RetrievalMetrics
from bevpf_core.training.negatives import cross_batch_negative_mask
from bevpf_core.training.samples import PoseSampleDataset, SampleBatch, TrainingData, collate_samples

__all__ = [
    "AmpSettings",
    "Throughput",
    "TrainResult",
    "amp_settings",
    "build_optimizer",
    "build_scheduler",
    "evaluate",
    "forward_loss",
    "measure_throughput",
    "resolve_device",
    "train",
    "train_step",
]


# ------------------------------------------------------------------------------------------ pieces


def resolve_device(device: str | torch.device) -> torch.device:
    """`"cpu"`, `"cuda"`, `"cuda:N"` or `"auto"` (CUDA when available) as a device; a clear error
    when CUDA is asked for but absent."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: CUDA is not available on this machine (use --device cpu)")
    return dev


@dataclass(frozen=True)
class AmpSettings:
    """Mixed precision of a run: autocast on/off, its dtype, and whether gradients are scaled."""

    enabled: bool
    dtype: torch.dtype
    scaler: bool

    def autocast(self, device: torch.device):
        return torch.autocast(device.type, dtype=self.dtype) if self.enabled else nullcontext()


def amp_settings(mode: str, device: torch.device) -> AmpSettings:
    """Resolve `TrainingConfig.amp` for a device (see its description)."""
    if mode == "off" or (mode == "auto" and device.type != "cuda"):
        return AmpSettings(False, torch.float32, False)
    if mode == "auto":
        mode = "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    if mode == "bf16":
        return AmpSettings(True, torch.bfloat16, False)
    if device.type != "cuda":
        raise ValueError("amp 'fp16' needs a CUDA device (float16 autocast with gradient scaling)")
    return AmpSettings(True, torch.float16, True)


def build_optimizer(model: BevPatchNet, criterion: BevPatchCriterion, config: TrainingConfig) -> torch.optim.AdamW:
    """AdamW with three parameter groups: trainable backbone weights (lr × `backbone_lr_scale`), the rest
    of the network (lr), and the temperature (lr × `temperature_lr_scale`, no weight decay)."""
    backbone, other = [], []
    for name, param in model.named_parameters():
        if param.requires_grad:
            (backbone if ".backbone." in f".{name}" else other).append(param)
    groups = [{"params": other, "lr": config.lr, "name": "network"}]
    if backbone:
        groups.append({"params": backbone, "lr": config.lr * config.backbone_lr_scale, "name": "backbone"})
    groups.append(
        {"params": list(criterion.parameters()), "lr": config.lr * config.temperature_lr_scale, "weight_decay": 0.0,
         "name": "temperature"}
    )
    # The fused kernel is several times faster than the per-tensor loop on the CPU as well.
    return torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay, fused=True)


def build_scheduler(
    optimizer: torch.optim.Optimizer, config: TrainingConfig, total_steps: int
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up over `warmup_steps`, then cosine decay to 0 at `total_steps` (or constant).

    The factor is a plain function of the step, so a resumed run follows the schedule of its current
    config (e.g. more epochs) from the step it stopped at.
    """
    warmup = config.warmup_steps
    cosine = config.schedule == "cosine"
    total = max(int(total_steps), 1)

    def factor(step: int) -> float:
        if warmup and step < warmup:
            return (step + 1) / warmup
        if not cosine:
            return 1.0
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _encode(model: BevPatchNet, batch: SampleBatch) -> tuple[BevOutput, Tensor]:
    """The BEV and the aerial features (B, D, H_a, W_a) of a batch."""
    bev = model.encode_ground(batch.ground_image(), batch.depth_m, batch.K, batch.T_robot_camera, batch.res_m_per_px)
    return bev, model.encode_aerial(batch.aerial_image())


class _Replica(nn.Module):
    """The network and the criterion as the one module `DistributedDataParallel` wraps.

    DDP averages the gradient of every parameter it holds over the ranks (the learned temperature
    too) and prepares that in its `forward`, so the encoders run through this module's `forward`.
    """

    def __init__(self, model: BevPatchNet, criterion: BevPatchCriterion) -> None:
        super().__init__()
        self.model, self.criterion = model, criterion

    def forward(self, batch: SampleBatch) -> tuple[BevOutput, Tensor]:
        return _encode(self.model, batch)


def forward_loss(
    model: BevPatchNet,
    criterion: BevPatchCriterion,
    batch: SampleBatch,
    *,
    config: TrainingConfig,
    amp: AmpSettings,
    cross_batch: bool | None = None,
    replica: DistributedDataParallel | None = None,
) -> tuple[LossTerms, torch.Tensor]:
    """Forward pass and loss of a batch already on its device.

    Args:
        model, criterion: the network and the objective.
        batch: the samples.
        config: negatives settings (cross-batch).
        amp: mixed precision.
        cross_batch: override `config.negatives.cross_batch`.
        replica: under torchrun, the DDP wrapper of `model` and `criterion`; `batch` is then this
            rank's share of the global batch. The encodings of every rank are gathered (with their
            gradients), and the loss is that of the global batch, on every rank.

    Returns:
        The loss terms and the frames' log σ² (B,), detached; B is the global batch.
    """
    device = batch.rgb.device
    use_cross = config.negatives.cross_batch if cross_batch is None else cross_batch
    with amp.autocast(device):
        bev, F_aerial = _encode(model, batch) if replica is None else replica(batch)
    poses_local, T_local_crop, map_index = batch.poses_local, batch.T_local_crop, batch.map_index
    if replica is not None:  # the global batch, row for row as a single process holds it
        bev = BevOutput(**{f.name: gather_rows(getattr(bev, f.name)) for f in fields(bev)})
        F_aerial, poses_local, T_local_crop, map_index = (
            gather_rows(t) for t in (F_aerial, poses_local, T_local_crop, map_index)
        )
    T_local_feat = feature_transform(T_local_crop, 4)
    cross_mask = None
    if use_cross and len(poses_local) > 1:
        cross_mask = cross_batch_negative_mask(poses_local[:, 0], map_index, config.negatives.cross_batch_min_dist_m)
    terms = criterion(model, bev, F_aerial, poses_local, T_local_feat, cross_mask)
    return terms, bev.log_sigma2.detach().float()


def train_step(
    model: BevPatchNet,
    criterion: BevPatchCriterion,
    optimizer: torch.optim.Optimizer,
    batch: SampleBatch,
    *,
    config: TrainingConfig,
    amp: AmpSettings,
    scaler: torch.amp.GradScaler | None = None,
    replica: DistributedDataParallel | None = None,
) -> tuple[LossTerms, torch.Tensor]:
    """One optimiser step on a batch already on its device (model in train mode).

    Under torchrun, `replica` is the DDP wrapper of `model` and `criterion` and `batch` this rank's
    share of the global batch (see `forward_loss`). Each rank's backward pass gives its own rows W
    times their gradient (all W ranks' copies of the global loss reach them through the gather), and
    DDP's average over the ranks turns that into the global batch's gradient, which is then clipped
    as in a single process.

    Returns:
        The loss terms before the step and the frames' log σ².
    """
    optimizer.zero_grad(set_to_none=True)
    terms, log_sigma2 = forward_loss(model, criterion, batch, config=config, amp=amp, replica=replica)
    if not torch.isfinite(terms.loss):
        raise FloatingPointError(f"non-finite training loss {float(terms.loss)}; lower training.lr or check the data")
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if scaler is not None:
        scaler.scale(terms.loss).backward()
        scaler.unscale_(optimizer)
    else:
        terms.loss.backward()
    if config.grad_clip_norm is not None:
        torch.nn.utils.clip_grad_norm_(params, config.grad_clip_norm)
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    return terms, log_sigma2


@torch.no_grad()
def evaluate(
    model: BevPatchNet,
    criterion: BevPatchCriterion,
    loader: DataLoader,
    *,
    config: TrainingConfig,
    device: torch.device,
    amp: AmpSettings,
    desc: str = "validation",
    progress: bool = True,
) -> dict[str, float]:
    """Retrieval metrics of the model on a loader of (unaugmented) samples, and the mean InfoNCE over the
    in-crop candidates (no cross-batch negatives, so the value does not depend on the batch size).

    Returns:
        `RetrievalMetrics.compute()` plus `nce` and `distinct_kl` (how far sigmoid(C) is from its
        self-supervised target, in nats per cell; 0 = learned).
    """
    was_training = model.training
    model.eval()
    metrics = RetrievalMetrics()
    nce_sum, kl_sum, count = 0.0, 0.0, 0
    try:
        for batch in tqdm(loader, desc=desc, leave=False, disable=not progress, dynamic_ncols=True):
            batch = batch.to(device)
            terms, log_sigma2 = forward_loss(model, criterion, batch, config=config, amp=amp, cross_batch=False)
            metrics.update(terms.scores.cpu().numpy(), log_sigma2.cpu().numpy())
            nce_sum += float(terms.nce.sum())
            kl_sum += float(terms.distinct - terms.distinct_floor) * len(batch)
            count += len(batch)
    finally:
        model.train(was_training)
    out = metrics.compute()
    out["nce"] = nce_sum / max(count, 1)
    out["distinct_kl"] = kl_sum / max(count, 1)
    return out


def _loader(
    dataset: PoseSampleDataset, batch_size: int, *, sampler=None, drop_last: bool, num_workers: int, pin: bool, seed: int
) -> DataLoader:
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        shuffle=False,
        drop_last=drop_last,
        num_workers=num_workers,
        collate_fn=collate_samples,
        pin_memory=pin,
        generator=torch.Generator().manual_seed(seed),  # worker seeds: do not draw from the global generator
        prefetch_factor=2 if num_workers else None,
    )


# -------------------------------------------------------------------------------------------- train


@dataclass(frozen=True)
class TrainResult:
    """What `train` produced.

    Attributes:
        out_dir: the run folder.
        last_checkpoint: `last.pt`.
        best_checkpoint: `best.pt`, or None when no validation metric selected one.
        weights: the weights-only export.
        history: per-epoch metrics.
        steps: optimiser steps taken in total.
    """

    out_dir: Path
    last_checkpoint: Path
    best_checkpoint: Path | None
    weights: Path
    history: list[dict[str, Any]]
    steps: int


_STEP_FIELDS = [
    "step", "epoch", "loss", "match", "nce", "distinct", "distinct_kl", "temperature", "lr", "recall@1", "data_s",
    "compute_s",
]


def _architecture(config: ModelConfig) -> dict[str, Any]:
    """The parts of a model config that shape the weights (not where initial weights were read from)."""
    skip = {"ground_weights_path", "aerial_weights_path", "score_normalization", "score_memory_budget_mib"}
    return {k: v for k, v in config.model_dump(mode="json").items() if k not in skip}


def _write_resolved_config(
    out_dir: Path,
    model_config: ModelConfig,
    config: TrainingConfig,
    data: Sequence[Path | str],
    device: torch.device,
    resume: Path | None,
    init_from: Path | str | None,
    world_size: int,
) -> Path:
    """Write `config.yaml`: everything that defines the run (`device` is rank 0's of `world_size` processes)."""
    path = out_dir / "config.yaml"
    resolved = {
        "model": model_config.model_dump(mode="json"),
        "training": config.model_dump(mode="json"),
        "data": [str(d) for d in data],
        "device": str(device),
        "world_size": world_size,
        "resume": str(resume) if resume else None,
        "init_from": str(init_from) if init_from else None,
        "git_revision": git_revision(),
    }
    path.write_text(yaml.safe_dump(resolved, sort_keys=False, allow_unicode=True))
    return path


class _Run:
    """The mutable state of one training run (network, optimiser, counters, files); `train` drives it.

    Under torchrun every rank holds one, with the same weights and optimiser state; only rank 0's writes
    files (`save`, `finish_epoch`) and validates.
    """

    def __init__(
        self,
        model_config: ModelConfig,
        config: TrainingConfig,
        out_dir: Path,
        dev: torch.device,
        amp: AmpSettings,
        total_steps: int,
        state: dict[str, Any] | None,
        progress: bool,
        init_state: dict[str, Any] | None = None,
        distributed: DistributedContext | None = None,
    ) -> None:
        self.config = config
        self.dev = dev
        self.amp = amp
        self.progress = progress
        self.distributed = distributed or DistributedContext()
        self.main = self.distributed.is_main
        self.model = build_model(model_config).to(dev)
        self.criterion = BevPatchCriterion(config.loss).to(dev)
        self.optimizer = build_optimizer(self.model, self.criterion, config)
        self.scheduler = build_scheduler(self.optimizer, config, total_steps)
        self.scaler = torch.amp.GradScaler(dev.type) if amp.scaler else None
        self.step, self.history = 0, []
        if init_state is not None:  # fine-tuning: weights and learned temperature only
            self.model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in init_state["model"].items()})
            tau = (init_state.get("inference") or {}).get("filter", {}).get("tau_s")
            if init_state.get("criterion") is not None:
                self.criterion.load_state_dict(init_state["criterion"])
            elif tau is not None:
                with torch.no_grad():
                    self.criterion.temperature.log_scale.fill_(math.log(1.0 / max(float(tau), config.loss.temperature_min)))
        if state is not None:
            self.model.load_state_dict(state["model"])
            self.criterion.load_state_dict(state["criterion"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            if self.scaler is not None and state.get("scaler"):
                self.scaler.load_state_dict(state["scaler"])
            torch.set_rng_state(state["torch_rng"])
            if dev.type == "cuda" and state.get("cuda_rng"):
                torch.cuda.set_rng_state_all(state["cuda_rng"])
            self.step, self.history = int(state["step"]), list(state["history"])
        self.replica = None
        if self.distributed.enabled:
            # Rank 0's stream (resumed from the checkpoint) stays as in a single process; the others draw
            # their dropout masks from streams of their own.
            if not self.main:
                seed = np.random.SeedSequence([config.seed, self.distributed.rank, self.step]).generate_state(1)[0]
                torch.manual_seed(int(seed))
            self.replica = DistributedDataParallel(
                _Replica(self.model, self.criterion), device_ids=[dev.index] if dev.type == "cuda" else None
            )
        self.revision = git_revision()
        self.last_path, self.best_path = out_dir / "last.pt", out_dir / "best.pt"
        self.history_file = out_dir / "history.jsonl"
        if state is None and self.main:
            self.history_file.unlink(missing_ok=True)  # a fresh run in an old folder starts a fresh history
        key = config.validation.best_metric
        self.best_value = max((h[key] for h in self.history if key and _finite(h.get(key))), default=-math.inf)

    def save(self, epochs_done: int) -> None:
        """Write `last.pt` (rank 0; the other ranks hold the same state)."""
        if not self.main:
            return
        save_training_checkpoint(
            self.last_path, model=self.model, criterion=self.criterion, optimizer=self.optimizer,
            scheduler=self.scheduler, scaler=self.scaler, training_config=self.config, epoch=epochs_done,
            step=self.step, history=self.history, revision=self.revision,
        )

    def train_epoch(
        self, epoch: int, loader: DataLoader, steps: range, steps_log: IO[str] | None, stop_at: int | None
    ) -> dict[str, Any]:
        """Run the steps `steps` of epoch `epoch`, logging each as a row of `steps_log` (steps.csv, None:
        not logged); returns the epoch's train summary and `stopped` (True when `stop_at` steps were reached)."""
        config, model = self.config, self.model
        writer = csv.DictWriter(steps_log, fieldnames=_STEP_FIELDS) if steps_log is not None else None
        model.train()
        metrics = RetrievalMetrics()
        recent: deque[float] = deque(maxlen=25 * config.batch_size)
        sums = dict.fromkeys(("loss", "match", "distinct", "distinct_kl", "nce", "data_s", "compute_s"), 0.0)
        n_steps, stopped = 0, False
        start = time.perf_counter()
        bar = tqdm(total=steps.stop, initial=steps.start, desc=f"epoch {epoch + 1}/{config.epochs}",
                   disable=not self.progress, dynamic_ncols=True, unit="step")
        batches = iter(loader)
        tick = time.perf_counter()
        try:
            for _ in steps:
                batch = next(batches).to(self.dev)
                fetched = time.perf_counter()
                lr = self.optimizer.param_groups[0]["lr"]
                terms, log_sigma2 = train_step(model, self.criterion, self.optimizer, batch, config=config,
                                               amp=self.amp, scaler=self.scaler, replica=self.replica)
                self.scheduler.step()
                self.step += 1
                done = time.perf_counter()
                first = (terms.scores[:, 1:] < terms.scores[:, :1]).all(dim=1).float().cpu().tolist()
                recent.extend(first)
                metrics.update(terms.scores.cpu().numpy(), log_sigma2.cpu().numpy())
                row = {
                    "step": self.step, "epoch": epoch, "loss": float(terms.loss.detach()), "match": float(terms.match),
                    "nce": float(terms.nce.mean()), "distinct": float(terms.distinct),
                    "distinct_kl": float(terms.distinct - terms.distinct_floor), "temperature": terms.temperature,
                    "lr": lr, "recall@1": sum(first) / len(first), "data_s": fetched - tick, "compute_s": done - fetched,
                }
                if writer is not None:
                    writer.writerow(row)
                for k in sums:
                    sums[k] += row[k]
                n_steps += 1
                if n_steps % config.log_every_steps == 0 or n_steps == 1:
                    if steps_log is not None:
                        steps_log.flush()
                    bar.set_postfix(
                        loss=f"{row['loss']:.3f}", nce=f"{row['nce']:.2f}", bce=f"{row['distinct']:.3f}",
                        tau=f"{terms.temperature:.3f}", R1=f"{sum(recent) / len(recent):.2f}", lr=f"{lr:.1e}",
                        data=f"{row['data_s']:.2f}s", step=f"{row['compute_s']:.2f}s",
                    )
                bar.update()
                if config.checkpoint_every_steps and self.step % config.checkpoint_every_steps == 0:
                    self.save(epoch)
                if stop_at is not None and self.step >= stop_at:
                    stopped = True
                    break
                tick = time.perf_counter()
        except KeyboardInterrupt:
            bar.close()
            self.save(epoch)  # resume continues at the next step
            if self.main:
                tqdm.write(f"interrupted at step {self.step}; saved {self.last_path} (continue with --resume)")
            raise
        finally:
            bar.close()
            del batches
        elapsed = time.perf_counter() - start
        summary = metrics.compute()
        out = {f"train/{k}": v / max(n_steps, 1) for k, v in sums.items()}
        out.update({f"train/{k}": summary[k] for k in ("recall@1", "recall@5", "z_sep") if k in summary})
        out["train/samples_per_s"] = n_steps * config.batch_size / max(elapsed, 1e-9)
        out["stopped"] = stopped
        return out

    def validate(self, val_sets: dict[str, PoseSampleDataset], pin: bool) -> dict[str, float]:
        """Validation metrics per split, computed by rank 0 while the other ranks wait (they get none)."""
        config = self.config
        out: dict[str, float] = {}
        if not self.main:
            barrier(self.distributed)
            return out
        start = time.perf_counter()
        for split, dataset in val_sets.items():
            loader = _loader(dataset, config.validation.batch_size, drop_last=False,
                             num_workers=config.num_workers, pin=pin, seed=config.validation.seed)
            result = evaluate(self.model, self.criterion, loader, config=config, device=self.dev, amp=self.amp,
                              desc=f"validate {split}", progress=self.progress)
            out.update({f"{split}/{k}": v for k, v in result.items()})
        out["val_s"] = time.perf_counter() - start
        barrier(self.distributed)
        return out

    def finish_epoch(self, entry: dict[str, Any], splits: list[str]) -> None:
        """Record an epoch: history, `last.pt`, and `best.pt` when the best metric improved (files: rank 0)."""
        self.history.append(entry)
        if not self.main:
            return
        with self.history_file.open("a") as fh:
            fh.write(json.dumps(entry) + "\n")
        if self.progress:
            tqdm.write(_summary_line(entry, splits))
        self.save(entry["epoch"])
        key = self.config.validation.best_metric
        value = entry.get(key) if key else None
        if _finite(value) and value > self.best_value:
            self.best_value = value
            shutil.copyfile(self.last_path, self.best_path)


def train(
    model_config: ModelConfig,
    config: TrainingConfig,
    data: Sequence[Path | str] | Path | str,
    out_dir: Path | str,
    *,
    sources_dir: Path | None = None,
    device: str | torch.device = "cpu",
    resume: Path | str | None = None,
    init_from: Path | str | None = None,
    progress: bool = True,
    stop_after_steps: int | None = None,
    distributed: DistributedContext | None = None,
) -> TrainResult:
    """Train BEV-Patch-Net on datasets' `train` recordings, validating on their held-out splits.

    Args:
        model_config: the architecture (must equal the checkpoint's when resuming or fine-tuning).
        config: the resolved training config.
        data: one or more dataset manifests (`dataset.yaml` or its folder; `bevpf_core.data.dataset`)
            with `train` recordings and the splits named in `config.validation.splits` (a split no
            dataset has is skipped with a warning).
        out_dir: the run folder (created; see the module docstring for its files).
        sources_dir: the folder of named source configs the manifests refer to (`configs/sources/`).
        device: "cpu", "cuda[:N]" or "auto"; under torchrun "cpu", "cuda" (each rank takes
            `cuda:LOCAL_RANK`) or "auto".
        resume: a `last.pt` / `best.pt` training checkpoint to continue from: weights, optimizer,
            scheduler, step counter, random state and history are restored, and training goes on at
            the next step under `config` (which may, e.g., add epochs).
        init_from: a checkpoint (training or weights export) to fine-tune from: its weights and its
            learned temperature only; optimiser, schedule, counters and history start fresh.
        progress: show progress bars.
        stop_after_steps: stop once this many optimiser steps are done in total (a time box: the
            schedule still follows `config.epochs`, and `last.pt` lets `resume` carry on).
        distributed: this process's place among torchrun's processes
            (`DistributedContext.from_environment()`): the process joins their group for the run and
            takes its share of every global batch (module docstring). None: a single process.

    Returns:
        A `TrainResult` (on every rank: rank 0's). On Ctrl-C, `last.pt` is written before the
        KeyboardInterrupt propagates.

    Raises:
        FileNotFoundError, ValueError: bad data, or a batch size the world size does not divide;
        `CheckpointError`: a bad resume checkpoint.
    """
    distributed = distributed or DistributedContext()
    distributed.local_batch_size(config.batch_size)  # fail before joining the group
    args = (model_config, config, data, Path(out_dir), sources_dir, resume, init_from, progress, stop_after_steps)
    if not distributed.enabled:
        return _train(*args, resolve_device(device), distributed)
    with process_group(distributed, device) as dev, warnings.catch_warnings():
        # DDP's reducer notes that depth-wise convolution weights (C, 1, k, k) get gradients whose size-1
        # dimension has another stride than its bucket's: the same memory layout, nothing to act on.
        warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
        return broadcast_from_main(_train(*args, dev, distributed), distributed)


def _train(
    model_config: ModelConfig,
    config: TrainingConfig,
    data: Sequence[Path | str] | Path | str,
    out_dir: Path,
    sources_dir: Path | None,
    resume: Path | str | None,
    init_from: Path | str | None,
    progress: bool,
    stop_after_steps: int | None,
    dev: torch.device,
    distributed: DistributedContext,
) -> TrainResult | None:
    """`train` in one process, on its device, as rank `distributed.rank`: the result on rank 0, None on
    the others (`train` hands them rank 0's)."""
    main = distributed.is_main
    progress = progress and main
    amp = amp_settings(config.amp, dev)
    resume = Path(resume) if resume is not None else None
    state = None
    if resume is not None:
        state = read_checkpoint(resume)
        if state["kind"] != "training":
            raise CheckpointError(f"{resume}: a weights-only export cannot be resumed; give last.pt or best.pt")
        stored = ModelConfig.model_validate(state["model_config"])
        if stored.model_dump() != model_config.model_dump():
            raise CheckpointError(
                f"{resume}: the checkpoint's model config ('{stored.name}') differs from the requested "
                f"('{model_config.name}'); resume with the same --model"
            )
    if resume is not None and init_from is not None:
        raise ValueError("--resume continues a run and --init-from starts a new one from weights: give one")
    init_state = None
    if init_from is not None:
        init_state = read_checkpoint(init_from)
        stored = ModelConfig.model_validate(init_state["model_config"])
        if _architecture(stored) != _architecture(model_config):
            raise CheckpointError(
                f"{init_from}: the checkpoint's architecture ('{stored.name}') differs from the requested "
                f"('{model_config.name}'); fine-tune with the checkpoint's own model config"
            )
    datasets = [data] if isinstance(data, (str, Path)) else list(data)
    data_label = ", ".join(str(d) for d in datasets)
    manifests = [load_dataset(d) for d in datasets]
    present = {r.split for m in manifests for r in m.recordings}
    val_splits = [s for s in config.validation.splits if s in present]
    for split in config.validation.splits:
        if split not in present:
            warnings.warn(f"{data_label}: no recordings in validation split '{split}'; skipping it", stacklevel=2)
    world = TrainingData.open(manifests, sources_dir, splits=["train", *val_splits])
    train_items = world.frames("train", stride=config.frame_stride)
    if len(train_items) < config.batch_size:
        raise ValueError(
            f"{data_label}: {len(train_items)} training frames (split 'train', stride {config.frame_stride}) are fewer "
            f"than one batch of {config.batch_size}"
        )
    train_set = PoseSampleDataset(world, train_items, model=model_config, config=config, augment=True, seed=config.seed)
    val_sets = {}
    for split in val_splits:
        items = world.evenly_spaced(split, config.validation.max_frames_per_split)
        val_sets[split] = PoseSampleDataset(
            world, items, model=model_config, config=config, augment=False, seed=config.validation.seed
        )
    steps_per_epoch = len(train_items) // config.batch_size
    if config.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, config.max_steps_per_epoch)
    pin = dev.type == "cuda"
    out_dir.mkdir(parents=True, exist_ok=True)
    if main:
        _write_resolved_config(out_dir, model_config, config, datasets, dev, resume, init_from, distributed.world_size)

    rng_devices = [dev.index or 0] if dev.type == "cuda" else []
    with torch.random.fork_rng(devices=rng_devices):
        torch.manual_seed(config.seed)
        run = _Run(model_config, config, out_dir, dev, amp, steps_per_epoch * config.epochs, state, progress,
                   init_state, distributed)
        steps_log = _open_steps_log(out_dir / "steps.csv", append=state is not None) if main else nullcontext()
        with steps_log as fh:
            for epoch in range(run.step // steps_per_epoch, config.epochs):
                skip = run.step - epoch * steps_per_epoch
                train_set.set_epoch(epoch)
                sampler = GlobalBatchSampler(len(train_set), config.seed, epoch, batch_size=config.batch_size,
                                             start_step=skip, context=distributed)
                loader = _loader(train_set, sampler.local, sampler=sampler, drop_last=True,
                                 num_workers=config.num_workers, pin=pin, seed=config.seed * 7919 + epoch)
                epoch_start = time.perf_counter()
                summary = run.train_epoch(epoch, loader, range(skip, steps_per_epoch), fh, stop_after_steps)
                del loader
                if summary.pop("stopped") and run.step < (epoch + 1) * steps_per_epoch:
                    run.save(epoch)  # stopped mid-epoch: no epoch entry, resume finishes the epoch
                    break
                entry: dict[str, Any] = {"epoch": epoch + 1, "step": run.step, "lr": run.optimizer.param_groups[0]["lr"],
                                         "temperature": run.criterion.temperature.temperature, **summary}
                if val_sets and ((epoch + 1) % config.validation.every_epochs == 0 or epoch + 1 == config.epochs):
                    entry.update(run.validate(val_sets, pin))
                entry["epoch_s"] = time.perf_counter() - epoch_start
                run.finish_epoch(entry, list(val_sets))
                if stop_after_steps is not None and run.step >= stop_after_steps:
                    break
        if main and not run.last_path.exists():  # resumed from a finished run into a new folder: still leave one
            run.save(config.epochs)
    world.close()
    if not main:
        return None
    best = run.best_path if run.best_path.exists() else None
    weights = export_weights(best or run.last_path, out_dir / "weights.pt", half=config.export_half)
    return TrainResult(out_dir, run.last_path, best, weights, run.history, run.step)


def _open_steps_log(path: Path, *, append: bool) -> IO[str]:
    """`steps.csv` opened for writing rows: appended to when resuming into it, else new with its header."""
    if append and path.exists():
        return path.open("a", newline="")
    fh = path.open("w", newline="")
    csv.DictWriter(fh, fieldnames=_STEP_FIELDS).writeheader()
    return fh


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _summary_line(entry: dict[str, Any], splits: list[str]) -> str:
    parts = [f"epoch {entry['epoch']} (step {entry['step']}): loss {entry['train/loss']:.3f}",
             f"train R@1 {entry.get('train/recall@1', math.nan):.2f}", f"τ {entry['temperature']:.3f}"]
    for split in splits:
        if f"{split}/recall@1" in entry:
            parts.append(
                f"{split} R@1/5/10 {entry[f'{split}/recall@1']:.2f}/{entry[f'{split}/recall@5']:.2f}/"
                f"{entry[f'{split}/recall@10']:.2f} z {entry[f'{split}/z_sep']:.2f} "
                f"AUROC(σ) {entry[f'{split}/auroc_sigma_fail']:.2f}"
            )
    parts.append(f"{entry['train/samples_per_s']:.2f} samples/s")
    return " | ".join(parts)


# ------------------------------------------------------------------------------------- throughput


@dataclass(frozen=True)
class Throughput:
    """Samples per second of the training input pipeline alone and of whole training steps.

    Attributes:
        loader_samples_per_s: the `DataLoader` (decode, crop, negatives, collate) with no model step.
        step_samples_per_s: loader + forward + backward + optimiser step, as `train` runs them.
        model_samples_per_s: the model step alone (batches fetched beforehand).
        batches: batches timed in each measurement; batch_size, num_workers: the loader's settings.
    """

    loader_samples_per_s: float
    step_samples_per_s: float
    model_samples_per_s: float
    batches: int
    batch_size: int
    num_workers: int

    @property
    def starved(self) -> bool:
        """The loader is slower than the model step: training waits for data."""
        return self.loader_samples_per_s < self.model_samples_per_s


def measure_throughput(
    model_config: ModelConfig,
    config: TrainingConfig,
    data: Sequence[Path | str] | Path | str,
    *,
    sources_dir: Path | None = None,
    batches: int = 10,
    device: str | torch.device = "cpu",
) -> Throughput:
    """Measure whether data loading keeps up with training (`bevpf train --measure-throughput`).

    Times `batches` batches of the training loader alone, then `batches` model steps on batches fetched
    beforehand, then `batches` full steps (loader and model together, the loader's workers overlapping
    the model as in `train`). One warm-up batch precedes each. No files are written; the weights are
    random (time does not depend on them).
    """
    dev = resolve_device(device)
    amp = amp_settings(config.amp, dev)
    world = TrainingData.open(data, sources_dir, splits=["train"])
    try:
        items = world.frames("train", stride=config.frame_stride)
        dataset = PoseSampleDataset(world, items, model=model_config, config=config, augment=True, seed=config.seed)
        need = (batches + 1) * config.batch_size
        if len(items) < need:
            raise ValueError(f"{data}: {len(items)} training frames, fewer than {batches + 1} batches of {config.batch_size}")
        sampler = GlobalBatchSampler(len(dataset), config.seed, 0, batch_size=config.batch_size)

        def loader() -> Iterator[SampleBatch]:
            return iter(_loader(dataset, config.batch_size, sampler=sampler, drop_last=True,
                                num_workers=config.num_workers, pin=dev.type == "cuda", seed=config.seed))

        with torch.random.fork_rng(devices=[dev.index or 0] if dev.type == "cuda" else []):
            torch.manual_seed(config.seed)
            model = build_model(model_config).to(dev).train()
            criterion = BevPatchCriterion(config.loss).to(dev)
            optimizer = build_optimizer(model, criterion, config)

            def step(batch: SampleBatch) -> None:
                train_step(model, criterion, optimizer, batch, config=config, amp=amp)

            batches_in = loader()
            next(batches_in)  # warm-up: worker start
            start = time.perf_counter()
            for _ in range(batches):
                next(batches_in)
            load_s = time.perf_counter() - start
            batches_in = loader()
            fetched = [next(batches_in).to(dev) for _ in range(batches + 1)]
            step(fetched[0])  # warm-up
            start = time.perf_counter()
            for batch in fetched[1:]:
                step(batch)
            model_s = time.perf_counter() - start
            batches_in = loader()
            step(next(batches_in).to(dev))  # warm-up
            start = time.perf_counter()
            for _ in range(batches):
                step(next(batches_in).to(dev))
            full_s = time.perf_counter() - start
            del batches_in
    finally:
        world.close()
    samples = batches * config.batch_size
    return Throughput(samples / load_s, samples / full_s, samples / model_s, batches, config.batch_size,
                      config.num_workers)
