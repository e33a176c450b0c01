"""A timm feature backbone (`features_only`) with local pretrained weights and optional freezing.

Pretrained weights are never downloaded: the model is built with `pretrained=False` and a local timm
safetensors checkpoint (e.g. `convnext_tiny.dinov3_lvd1689m`'s `model.safetensors`) is loaded into it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import timm
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor, nn

__all__ = ["Backbone", "PretrainedWeightsError"]


class PretrainedWeightsError(ValueError):
    """A weights file is missing, unreadable, or does not fit the architecture; the message names the file."""


def _examples(keys: Sequence[str], limit: int = 8) -> str:
    more = f", … ({len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


class Backbone(nn.Module):
    """Multi-scale features of a timm backbone.

    Args:
        architecture: timm model name (`convnext_tiny`, `convnext_atto`, `resnet18`, … ; a pretrained tag
            such as `convnext_tiny.dinov3_lvd1689m` only selects the input normalisation here).
        reductions: strides of the levels to return, e.g. `(4, 8, 16, 32)`; each must be one of the
            architecture's feature levels (`timm` `feature_info`).
        weights_path: a local safetensors checkpoint of the architecture, with the timm model's
            parameter names (as published on the timm hub) or the names of this features wrapper.
            None: random initialisation.
        frozen: no gradients into the backbone, which also stays in eval mode under `.train()`.

    Forward:
        image: (B, 3, H, W) float RGB in [0, 1]; H and W multiples of the largest reduction.
        returns: one (B, channels[i], H / reductions[i], W / reductions[i]) map per level, finest first.
        The ImageNet-style mean/std of the architecture's pretrained config is applied inside.
    """

    def __init__(
        self,
        architecture: str,
        *,
        reductions: Sequence[int],
        weights_path: Path | None = None,
        frozen: bool = True,
    ) -> None:
        super().__init__()
        with torch.device("meta"):  # parameter names and feature levels, without allocating weights
            reference = timm.create_model(architecture, pretrained=False)
        self.architecture = architecture
        self._reference_keys = frozenset(reference.state_dict())
        levels = {info["reduction"]: i for i, info in enumerate(reference.feature_info)}
        unknown = [r for r in reductions if r not in levels]
        if unknown:
            raise ValueError(f"backbone '{architecture}' has feature levels at strides {sorted(levels)}, not {unknown}")
        self.model = timm.create_model(
            architecture, pretrained=False, features_only=True, out_indices=tuple(levels[r] for r in reductions)
        )
        self.channels: tuple[int, ...] = tuple(self.model.feature_info.channels())
        self.reductions: tuple[int, ...] = tuple(self.model.feature_info.reduction())
        cfg = reference.pretrained_cfg
        # Constants of the architecture, not weights: no state dict restores them, so they are made on
        # the CPU even when the network is built on the meta device (`model.empty_model`).
        mean, std = cfg.get("mean", (0.485, 0.456, 0.406)), cfg.get("std", (0.229, 0.224, 0.225))
        self.register_buffer("mean", torch.tensor(mean, device="cpu").view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, device="cpu").view(1, 3, 1, 1), persistent=False)
        if weights_path is not None:
            self.load_weights(weights_path)
        self.frozen = frozen
        if frozen:
            self.model.requires_grad_(False)
            self.model.eval()

    def load_weights(self, path: Path) -> None:
        """Load a local safetensors checkpoint of this architecture.

        Keys of parts the features wrapper drops (classifier head, unused last stages) are ignored;
        every parameter and buffer the wrapper keeps must be present with the right shape.

        Raises:
            PretrainedWeightsError: the file is missing or unreadable, or keys are missing, unexpected
                (not parameters of the architecture) or mis-shaped; the message names the file and keys.
        """
        path = Path(path)
        if not path.is_file():
            raise PretrainedWeightsError(f"{path}: backbone weights file not found")
        try:
            checkpoint = load_file(path)
        except (SafetensorError, OSError, ValueError) as exc:
            raise PretrainedWeightsError(f"{path}: not a readable safetensors file: {exc}") from None
        target = self.model.state_dict()
        loaded: dict[str, Tensor] = {}
        unexpected = []
        for key, value in checkpoint.items():
            # The features wrapper flattens one level of nn.Sequential: `stem.0.weight` → `stem_0.weight`.
            name = key if key in target else key.replace(".", "_", 1)
            if name in target:
                loaded[name] = value
            elif key not in self._reference_keys:
                unexpected.append(key)
        missing = [k for k in target if k not in loaded]
        if missing or unexpected:
            raise PretrainedWeightsError(
                f"{path}: not a checkpoint of timm '{self.architecture}': {len(missing)} missing keys "
                f"[{_examples(missing)}], {len(unexpected)} unexpected keys [{_examples(sorted(unexpected))}]"
            )
        mis_shaped = [
            f"{k} {tuple(loaded[k].shape)} ≠ {tuple(v.shape)}" for k, v in target.items() if loaded[k].shape != v.shape
        ]  # in the model's order
        if mis_shaped:
            raise PretrainedWeightsError(
                f"{path}: {len(mis_shaped)} tensors do not fit timm '{self.architecture}': {_examples(mis_shaped)}"
            )
        self.model.load_state_dict(loaded, strict=True)

    def train(self, mode: bool = True) -> Backbone:
        super().train(mode)
        if self.frozen:
            self.model.eval()  # frozen statistics (BatchNorm in ResNets) stay as loaded
        return self

    def forward(self, image: Tensor) -> list[Tensor]:
        x = (image - self.mean.to(image.dtype)) / self.std.to(image.dtype)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return list(self.model(x))
