"""Season palettes and the light model shared by the aerial and the ground renderers.

Colours are given in sRGB (0–1) and converted to linear light, where shading multiplies; images
are converted back to sRGB at the end (`to_srgb_u8`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bevpf_core.data.world.presets import AppearanceConfig

__all__ = ["PALETTES", "Palette", "Sun", "to_linear", "to_srgb_u8"]


def to_linear(srgb: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """sRGB (0–1) → linear light (gamma 2.2 approximation), float32."""
    return np.power(np.asarray(srgb, dtype=np.float32), 2.2)


def to_srgb_u8(linear: np.ndarray) -> np.ndarray:
    """Linear light → sRGB uint8, with a soft shoulder so highlights do not clip hard."""
    x = np.maximum(linear, 0.0)
    x = x / (1.0 + 0.15 * x)  # gentle highlight roll-off
    return np.clip(np.power(x, 1.0 / 2.2) * 255.0 + 0.5, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Palette:
    """Linear-light base colours of the materials in one season, each (3,) float32 (or (K, 3))."""

    grass_lush: np.ndarray
    grass_dry: np.ndarray
    soil: np.ndarray
    trail: np.ndarray
    rut: np.ndarray
    litter: np.ndarray
    crowns: np.ndarray
    bush: np.ndarray
    rock: np.ndarray
    trunk: np.ndarray

    def crown_colour(self, tint: np.ndarray) -> np.ndarray:
        """(..., 3) crown colours for per-tree tints in [0, 1): a blend along the `crowns` list."""
        k = len(self.crowns) - 1
        pos = np.asarray(tint, np.float32) * k
        i = np.minimum(pos.astype(np.int32), k - 1)
        f = (pos - i)[..., None]
        return self.crowns[i] * (1.0 - f) + self.crowns[i + 1] * f


def _palette(**srgb: object) -> Palette:
    return Palette(**{name: to_linear(value) for name, value in srgb.items()})


PALETTES: dict[str, Palette] = {
    "summer": _palette(
        grass_lush=(0.30, 0.45, 0.17),
        grass_dry=(0.47, 0.52, 0.25),
        soil=(0.47, 0.38, 0.28),
        trail=(0.55, 0.46, 0.35),
        rut=(0.38, 0.31, 0.24),
        litter=(0.33, 0.29, 0.20),
        crowns=[(0.17, 0.30, 0.11), (0.22, 0.36, 0.13), (0.27, 0.40, 0.16), (0.20, 0.33, 0.17)],
        bush=(0.21, 0.34, 0.13),
        rock=(0.50, 0.49, 0.46),
        trunk=(0.30, 0.25, 0.20),
    ),
    "late_summer": _palette(
        grass_lush=(0.48, 0.50, 0.26),
        grass_dry=(0.66, 0.60, 0.38),
        soil=(0.58, 0.48, 0.36),
        trail=(0.66, 0.57, 0.45),
        rut=(0.48, 0.40, 0.31),
        litter=(0.42, 0.36, 0.25),
        crowns=[(0.22, 0.30, 0.13), (0.29, 0.36, 0.16), (0.36, 0.40, 0.19), (0.26, 0.33, 0.17)],
        bush=(0.28, 0.34, 0.15),
        rock=(0.58, 0.56, 0.52),
        trunk=(0.35, 0.30, 0.25),
    ),
    "autumn": _palette(
        grass_lush=(0.42, 0.44, 0.22),
        grass_dry=(0.58, 0.50, 0.30),
        soil=(0.44, 0.35, 0.26),
        trail=(0.50, 0.41, 0.31),
        rut=(0.34, 0.27, 0.21),
        litter=(0.50, 0.33, 0.17),
        crowns=[(0.60, 0.30, 0.10), (0.72, 0.52, 0.14), (0.40, 0.40, 0.15), (0.55, 0.20, 0.10), (0.26, 0.33, 0.15)],
        bush=(0.50, 0.34, 0.14),
        rock=(0.46, 0.45, 0.43),
        trunk=(0.28, 0.23, 0.19),
    ),
}
"""Palettes by `AppearanceConfig.season`."""


@dataclass(frozen=True)
class Sun:
    """Direct sunlight plus diffuse sky light.

    Attributes:
        direction: (3,) float32 unit vector towards the sun (east, north, up).
        ambient: share of diffuse light; a fully shadowed surface facing up receives this much.
        exposure: overall gain.
    """

    direction: np.ndarray
    ambient: float
    exposure: float

    @staticmethod
    def of(appearance: AppearanceConfig) -> Sun:
        az = np.radians(appearance.sun_azimuth_deg)
        el = np.radians(appearance.sun_elevation_deg)
        d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)
        return Sun(direction=d, ambient=float(appearance.ambient), exposure=float(appearance.exposure))

    def light(
        self, normal_dot_sun: np.ndarray, lit: np.ndarray | float = 1.0, sky: np.ndarray | float = 1.0
    ) -> np.ndarray:
        """Irradiance factor, 1 for flat ground in full sun.

        Args:
            normal_dot_sun: cosine between the surface normal and `direction` (any shape).
            lit: 1 in sunlight, 0 in shadow (fractions for soft edges).
            sky: share of the sky the surface sees (ambient occlusion).
        """
        direct = np.maximum(normal_dot_sun, 0.0) / self.direction[2]
        return self.exposure * (self.ambient * sky + (1.0 - self.ambient) * direct * lit)
