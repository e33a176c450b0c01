"""Which shipped checkpoint a command uses when it is given none.

`models/lite_demo.pt` is trained on the synthetic worlds (`bevpf world generate`); it runs on them.
`models/lite_real.pt` is trained on real aerial photographs (`bevpf world drape`); it runs on every
other map. A recording or dataset is synthetic when its bag sidecar or the dataset's provenance
(`world.yaml`) says the world generator wrote it.
"""

from __future__ import annotations

from pathlib import Path

from app.paths import REPO_ROOT

__all__ = ["DEMO_MODEL", "REAL_MODEL", "default_model"]

DEMO_MODEL = REPO_ROOT / "models" / "lite_demo.pt"
REAL_MODEL = REPO_ROOT / "models" / "lite_real.pt"
_GENERATOR = "bevpf world generate"  # `bevpf_core.data.world.generate.GENERATOR`, without importing it


def _synthetic_log(log: Path) -> bool:
    from bevpf_core.data.bag_files import BagError, read_sidecar

    try:
        sidecar = read_sidecar(log) if log.exists() else None
    except BagError:
        return False
    return bool(sidecar) and sidecar.get("generator") == _GENERATOR


def _synthetic_dataset(dataset_path: Path) -> bool:
    import yaml

    from bevpf_core.data.dataset import DatasetError, load_dataset

    try:
        dataset = load_dataset(dataset_path)
    except DatasetError:
        return False
    if dataset.spec.provenance is None:
        return False
    try:
        record = yaml.safe_load((dataset.root / dataset.spec.provenance).read_text()) or {}
    except (OSError, yaml.YAMLError):
        return False
    return isinstance(record, dict) and record.get("generator") == _GENERATOR


def default_model(*, log: Path | None = None, dataset: Path | None = None) -> Path:
    """`lite_demo.pt` for a synthetic world's recording or dataset, `lite_real.pt` for anything else."""
    synthetic = (log is not None and _synthetic_log(Path(log))) or (
        dataset is not None and _synthetic_dataset(Path(dataset))
    )
    return DEMO_MODEL if synthetic else REAL_MODEL
