"""`bevpf train`: train BEV-Patch-Net on datasets' recordings (`bevpf_core.training.train`)."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "train"
HELP = "Train BEV-Patch-Net on datasets' training recordings, validating on their held-out recordings."

EPILOG = """\
--data is a dataset manifest (dataset.yaml or its folder, docs/datasets.md) — written by
`bevpf dataset init`, `bevpf world generate` or `bevpf world drape`; repeat it to train on several
datasets (each may hold several maps; recordings are read with their own source configs). Training
uses the 'train' split and validates on training.validation.splits.

The model is a registered architecture (lite, paper) or a ModelConfig YAML file; with --init-from it
is the checkpoint's (fine-tuning: its weights and learned temperature, a fresh optimiser and schedule;
configs/training/finetune.yaml is a short schedule for it). The training config is --config (default:
finetune with --init-from, else configs/training/<model name>.yaml when it exists, else
configs/training/default.yaml), then --set overrides of the form training.KEY=VALUE or model.KEY=VALUE.

Writes to OUT: config.yaml (the resolved config), last.pt / best.pt (training checkpoints, for
--resume), weights.pt (weights-only export for shipping), history.jsonl (per epoch) and steps.csv
(per step). --resume continues a run from its last.pt at the step it stopped.

Launched by torchrun, the processes train one model with DistributedDataParallel (NCCL on GPUs with
--device cuda, each process on the GPU of its local rank; gloo on CPUs): training.batch_size stays the
global batch, split evenly over the processes; rank 0 writes the run folder and prints (docs/training.md).

Examples:
  bevpf train --model lite --data /tmp/demo_world --out runs/lite
  bevpf train --model lite --data /tmp/demo_world/dataset.yaml --out runs/lite \\
      --set training.epochs=3 --set training.max_steps_per_epoch=50
  bevpf train --model lite --data /tmp/demo_world --out runs/lite --resume runs/lite/last.pt
  bevpf train --init-from models/lite_real.pt --data my_farm/dataset.yaml --out runs/my_farm
  bevpf train --model lite --data drape/farm_a --data drape/farm_b --out runs/two_farms
  torchrun --standalone --nproc-per-node 2 -m app.cli train --model lite --data /tmp/demo_world --out runs/lite
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--model", default=None, metavar="NAME|PATH.yaml",
                        help="registered architecture (lite, paper) or a model config YAML "
                             "(required unless --init-from gives it)")
    parser.add_argument("--data", required=True, type=Path, action="append", metavar="DATASET",
                        help="dataset.yaml (or its folder) with train recordings; repeatable")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (required unless measuring)")
    parser.add_argument("--config", metavar="NAME|PATH.yaml", default=None,
                        help="training config: a name in configs/training/ or a YAML file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. training.epochs=3 (repeatable)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default: %(default)s)")
    parser.add_argument("--resume", type=Path, default=None, metavar="CKPT", help="training checkpoint to continue")
    parser.add_argument("--init-from", type=Path, default=None, metavar="CKPT",
                        help="fine-tune from a checkpoint's weights (e.g. models/lite_real.pt); fresh optimiser")
    parser.add_argument("--measure-throughput", type=int, default=None, metavar="K",
                        help="instead of training: time K batches of the data loader alone, of the model step "
                             "alone and of whole steps, print samples/s and exit")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def resolve_configs(model: str | None, config: str | None, overrides: list[str], init_from: Path | None = None):
    """The `(ModelConfig, TrainingConfig, training config path)` of the command line (see the epilog)."""
    from app.paths import config_dir, config_file
    from bevpf_core.config import BevpfConfig, ConfigError, ModelConfig, TrainingConfig, apply_overrides, load_section
    from bevpf_core.networks.model import MODEL_CONFIGS, model_config

    if init_from is not None:
        from bevpf_core.training.checkpoint import read_checkpoint_info

        if not init_from.is_file():
            raise FileNotFoundError(f"--init-from {init_from}: no such checkpoint")
        model_cfg = read_checkpoint_info(init_from).model_config.model_copy(
            update={"ground_weights_path": None, "aerial_weights_path": None}  # every weight comes from the checkpoint
        )
        if model is not None and model not in (model_cfg.name, str(init_from)):
            raise ConfigError(
                f"--model {model!r} with --init-from {init_from}: the architecture is the checkpoint's "
                f"('{model_cfg.name}'); leave --model out"
            )
        if config is None:
            config = "finetune"
    elif model is None:
        raise ConfigError("--model is required (lite, paper or a YAML file), unless --init-from names a checkpoint")
    elif model in MODEL_CONFIGS:
        model_cfg = model_config(model)
    elif Path(model).suffix in (".yaml", ".yml"):
        model_cfg = load_section(Path(model), ModelConfig)
    else:
        raise ConfigError(f"--model {model!r}: not a registered model ({', '.join(sorted(MODEL_CONFIGS))}) or a YAML file")
    if config is None:
        named = config_dir() / "training" / f"{model_cfg.name}.yaml"
        path = named if named.is_file() else config_file("training", "default")
    else:
        path = config_file("training", config)
        if not path.is_file():
            known = sorted(p.stem for p in (config_dir() / "training").glob("*.yaml"))
            raise ConfigError(f"--config {config!r}: not found ({path}); known: {', '.join(known)}")
    training_cfg = load_section(path, TrainingConfig)
    for item in overrides:
        if item.split(".", 1)[0] not in ("model", "training"):
            raise ConfigError(f"--set {item!r}: bevpf train reads only the model and training sections")
    full = apply_overrides(BevpfConfig(model=model_cfg, training=training_cfg), overrides)
    return full.model, full.training, path


def run(args: argparse.Namespace) -> int:
    from app.paths import config_dir
    from bevpf_core.training.distributed import DistributedContext
    from bevpf_core.training.trainer import train

    model_cfg, training_cfg, path = resolve_configs(args.model, args.config, args.overrides, args.init_from)
    data = ", ".join(map(str, args.data))
    distributed = DistributedContext.from_environment()
    if args.measure_throughput is not None:
        if distributed.enabled:
            raise ValueError("--measure-throughput times one process: run it without torchrun")
        return _measure(args, model_cfg, training_cfg)
    if args.out is None:
        raise ValueError("--out DIR is required (the run folder)")
    start = f", fine-tuning from {args.init_from}" if args.init_from else ""
    processes = f" × {distributed.world_size} processes" if distributed.enabled else ""
    if distributed.is_main:
        print(f"model '{model_cfg.name}', training config {path}, data {data}, device {args.device}{processes}{start}")
    result = train(
        model_cfg, training_cfg, args.data, args.out, sources_dir=config_dir() / "sources", device=args.device,
        resume=args.resume, init_from=args.init_from, progress=not args.quiet, distributed=distributed,
    )
    if not distributed.is_main:
        return 0
    last = result.history[-1] if result.history else {}
    print(f"trained {result.steps} steps; run folder {result.out_dir}")
    for key in sorted(k for k in last if k.endswith(("/recall@1", "/recall@5", "/recall@10", "/z_sep"))):
        print(f"  {key}: {last[key]:.3f}")
    print(f"  checkpoint: {result.last_checkpoint}" + (f", best: {result.best_checkpoint}" if result.best_checkpoint else ""))
    print(f"  weights for shipping: {result.weights}")
    return 0


def _measure(args: argparse.Namespace, model_cfg, training_cfg) -> int:
    from app.paths import config_dir
    from bevpf_core.training.trainer import measure_throughput

    if args.measure_throughput < 1:
        raise ValueError(f"--measure-throughput must be ≥ 1, got {args.measure_throughput}")
    t = measure_throughput(model_cfg, training_cfg, args.data, sources_dir=config_dir() / "sources",
                           batches=args.measure_throughput, device=args.device)
    print(f"model '{model_cfg.name}', batch {t.batch_size}, {t.num_workers} loader worker(s), {t.batches} batches each:")
    print(f"  data loader alone:        {t.loader_samples_per_s:8.2f} samples/s")
    print(f"  model step alone:         {t.model_samples_per_s:8.2f} samples/s")
    print(f"  training steps (both):    {t.step_samples_per_s:8.2f} samples/s")
    verdict = "STARVED: the loader is slower than the model step" if t.starved else (
        f"not starved: the loader is {t.loader_samples_per_s / t.model_samples_per_s:.1f}× faster than the model step")
    print(f"  {verdict}")
    return 0
