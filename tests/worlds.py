"""Small generated worlds and checkpoints the tests build on (import as `from tests.worlds import …`)."""

from __future__ import annotations

from pathlib import Path

import torch


def small_world(out: Path, name: str, *, num_unseen_test: int = 0, length_m: tuple[float, float] = (40.0, 50.0)) -> Path:
    """Generate a 200 m `small`-preset world with one train route (and `num_unseen_test` unseen ones)
    of `length_m` into `out`; returns `out`."""
    from bevpf_core.data.world.generate import generate_world
    from bevpf_core.data.world.presets import WorldConfig, preset

    values = preset("small").model_dump()
    values.update(name=name, size_m=(200.0, 200.0))
    values["trails"].update(node_spacing_m=40.0, max_edge_m=100.0)
    values["drive"].update(num_train=1, num_seen_test=0, num_unseen_test=num_unseen_test, length_m=length_m)
    generate_world(WorldConfig.model_validate(values), 0, out, workers=1, progress=False)
    return out


def save_weights_checkpoint(net, path: Path) -> Path:
    """Write `net` as a weights export that `bevpf_core.training.checkpoint.load_checkpoint` reads."""
    from bevpf_core.training.checkpoint import CHECKPOINT_FORMAT

    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"format": CHECKPOINT_FORMAT, "kind": "weights", "model_config": net.config.model_dump(mode="json"),
         "model": net.state_dict()},
        path,
    )
    return path
