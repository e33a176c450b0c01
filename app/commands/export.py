"""`bevpf export onnx`: write BEV-Patch-Net as ONNX sub-graphs (`bevpf_core.networks.export`)."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "export"
HELP = "Export BEV-Patch-Net for deployment runtimes (ONNX sub-graphs)."

ONNX_EPILOG = """\
MODEL is a checkpoint written by `bevpf train` (last.pt, best.pt or weights.pt), a registered
architecture (lite, paper) or a model config YAML; the last two get seeded random weights (--seed),
for trying a runtime before a model is trained.

Writes to OUT: ground_encoder.onnx, bev_mapper.onnx, bev_encoder.onnx, aerial_encoder.onnx,
patch_scoring.onnx (its particle count N is a dynamic axis) and bevpf_onnx.json (every input and
output with shape, dtype and units; the model config; where the weights came from). Batch size 1,
sizes from the model config. --check runs each graph on onnxruntime (CPU) against PyTorch on
synthetic inputs and prints the largest differences.

Examples:
  bevpf export onnx --model runs/lite/weights.pt --out exported/lite --check
  bevpf export onnx --model paper --out exported/paper-random --opset 18
"""


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="format", metavar="FORMAT", required=True)
    onnx = sub.add_parser(
        "onnx",
        help="ONNX sub-graphs and a JSON description",
        description="Write BEV-Patch-Net as five ONNX sub-graphs and a JSON description.",
    )
    onnx.formatter_class = argparse.RawDescriptionHelpFormatter
    onnx.epilog = ONNX_EPILOG
    onnx.add_argument("--model", required=True, metavar="CKPT|NAME|PATH.yaml",
                      help="training checkpoint / weights export, registered architecture or model config YAML")
    onnx.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder to write the graphs into")
    onnx.add_argument("--opset", type=int, default=None,
                      help="ONNX opset, at least 18 (default: 21, whose GroupNormalization runs closer to PyTorch)")
    onnx.add_argument("--seed", type=int, default=0,
                      help="seed of the random weights of an architecture without checkpoint (default: %(default)s)")
    onnx.add_argument("--depth-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                      help="size of the depth input of bev_mapper.onnx (default: the ground image size)")
    onnx.add_argument("--check", action="store_true",
                      help="compare every graph on onnxruntime with PyTorch and print the differences")
    onnx.set_defaults(func=run_onnx)


def load_model(spec: str, seed: int):
    """`(model, source)` of --model: a checkpoint, a registered architecture or a YAML config (seeded weights)."""
    from bevpf_core.config import ConfigError, ModelConfig, load_section
    from bevpf_core.networks.model import MODEL_CONFIGS, seeded_model
    from bevpf_core.training.checkpoint import load_checkpoint

    path = Path(spec)
    if spec in MODEL_CONFIGS:
        return seeded_model(spec, seed), {"kind": "seeded random weights", "seed": seed, "config": spec}
    if path.suffix in (".yaml", ".yml"):
        config = load_section(path, ModelConfig)
        return seeded_model(config, seed), {"kind": "seeded random weights", "seed": seed, "config": str(path)}
    if path.is_file():
        model, info = load_checkpoint(path, "cpu")
        return model, {
            "kind": f"checkpoint ({info.kind})",
            "checkpoint": str(path.resolve()),
            "git_revision": info.git_revision,
            "epoch": info.epoch,
            "step": info.step,
            "stored_dtype": info.weights_dtype,
        }
    raise ConfigError(
        f"--model {spec!r}: no such checkpoint file, and not a registered model ({', '.join(sorted(MODEL_CONFIGS))}) "
        "or a model config YAML"
    )


def run_onnx(args: argparse.Namespace) -> int:
    import importlib.util

    if importlib.util.find_spec("onnxscript") is None:
        raise ValueError("ONNX export needs the 'onnxscript' package (pip install onnxscript)")
    from bevpf_core.networks.export import DEFAULT_OPSET, MIN_OPSET, export_onnx, onnxruntime_parity

    opset = DEFAULT_OPSET if args.opset is None else args.opset
    if opset < MIN_OPSET:
        raise ValueError(f"--opset {opset}: opset must be ≥ {MIN_OPSET} (ScatterElements with reduction='max')")
    model, source = load_model(args.model, args.seed)
    print(f"model '{model.config.name}' ({source['kind']}), opset {opset} → {args.out}")
    result = export_onnx(
        model, args.out, opset=opset, depth_hw=tuple(args.depth_size) if args.depth_size else None, source=source
    )
    for graph in result.graphs.values():
        print(f"  {graph.path.name:<22} {graph.size_bytes / 2**20:8.2f} MiB  exported in {graph.export_s:5.1f} s")
    print(f"  {result.manifest_path.name}")
    if args.check:
        print("onnxruntime (CPU) vs PyTorch, max |difference|:")
        for key, diff in onnxruntime_parity(model, result.out_dir).items():
            print(f"  {key:<36} {diff:.2e}")
    return 0
