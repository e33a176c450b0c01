"""`bevpf train`: train BEV-Patch-Net on a world's routes (`bevpf_core.training.train`)."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "train"
HELP = "Train BEV-Patch-Net on a world manifest's training routes, validating on its held-out routes."

EPILOG = """\
The model is a registered architecture (lite, paper) or a ModelConfig YAML file. The training config
is --config (default: configs/training/<model name>.yaml when it exists, else configs/training/default.yaml),
then --set overrides of the form training.KEY=VALUE or model.KEY=VALUE (YAML values, dotted keys).

Writes to OUT: config.yaml (the resolved config), last.pt / best.pt (training checkpoints, for
--resume), weights.pt (weights-only export for shipping), history.jsonl (per epoch) and steps.csv
(per step). --resume continues a run from its last.pt at the step it stopped.

Examples:
  bevpf train --model lite --data /tmp/demo_world --out runs/lite
  bevpf train --model lite --data /tmp/demo_world/manifest.yaml --out runs/lite \\
      --set training.epochs=3 --set training.max_steps_per_epoch=50
  bevpf train --model lite --data /tmp/demo_world --out runs/lite --resume runs/lite/last.pt
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--model", required=True, metavar="NAME|PATH.yaml",
                        help="registered architecture (lite, paper) or a model config YAML")
    parser.add_argument("--data", required=True, type=Path, metavar="MANIFEST",
                        help="world manifest.yaml (or its folder) with train / seen_test / unseen_test routes")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="run folder")
    parser.add_argument("--config", metavar="NAME|PATH.yaml", default=None,
                        help="training config: a name in configs/training/ or a YAML file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. training.epochs=3 (repeatable)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default: %(default)s)")
    parser.add_argument("--resume", type=Path, default=None, metavar="CKPT", help="training checkpoint to continue")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def resolve_configs(model: str, config: str | None, overrides: list[str]):
    """The `(ModelConfig, TrainingConfig)` of the command line (see the epilog)."""
    from app.paths import config_dir, config_file
    from bevpf_core.config import BevpfConfig, ConfigError, ModelConfig, TrainingConfig, apply_overrides, load_section
    from bevpf_core.networks.model import MODEL_CONFIGS, model_config

    if model in MODEL_CONFIGS:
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
    training_cfg = load_section(path, TrainingConfig)
    for item in overrides:
        if item.split(".", 1)[0] not in ("model", "training"):
            raise ConfigError(f"--set {item!r}: bevpf train reads only the model and training sections")
    full = apply_overrides(BevpfConfig(model=model_cfg, training=training_cfg), overrides)
    return full.model, full.training, path


def run(args: argparse.Namespace) -> int:
    from bevpf_core.training.trainer import train

    model_cfg, training_cfg, path = resolve_configs(args.model, args.config, args.overrides)
    print(f"model '{model_cfg.name}', training config {path}, data {args.data}, device {args.device}")
    result = train(
        model_cfg, training_cfg, args.data, args.out, device=args.device, resume=args.resume, progress=not args.quiet
    )
    last = result.history[-1] if result.history else {}
    print(f"trained {result.steps} steps; run folder {result.out_dir}")
    for key in sorted(k for k in last if k.endswith(("/recall@1", "/recall@5", "/recall@10", "/z_sep"))):
        print(f"  {key}: {last[key]:.3f}")
    print(f"  checkpoint: {result.last_checkpoint}" + (f", best: {result.best_checkpoint}" if result.best_checkpoint else ""))
    print(f"  weights for shipping: {result.weights}")
    return 0
