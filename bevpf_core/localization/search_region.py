"""Where a global search looks: a disc, a box, the k-sigma disc of a GPS fix, or the whole map.

A `SearchRegion` is a shape in a planar metric frame; `global_init.global_localize` searches the
positions of the map that lie in it (and only those: the cost grows with the region's area, not the
map's). The whole map is a region too, but only small maps may be searched whole
(`check_whole_map`): on a large one the operator gives a region.

Usage::

    region = SearchRegion.disc(geomap.utm_to_local(xy_utm), 500.0)           # a radius around a position
    region = SearchRegion.from_gps(geomap.utm_to_local(fix.xy_utm), fix.cov_xy_m2)  # a GPS prior
    result = global_localize(net, tiles, bevs, T_ref_robot, config, region=region)

Convention:
    Coordinates are in the caller's frame, x east, y north, metres: map-local (UTM − `origin_utm`)
    for the search, UTM in the console's commands; `translated` moves a region between the two.
    Regions are closed sets (a position on the boundary is inside).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "GPS_K_SIGMA",
    "GPS_MIN_RADIUS_M",
    "WHOLE_MAP_MAX_KM2",
    "RegionKind",
    "SearchRegion",
    "check_whole_map",
]

WHOLE_MAP_MAX_KM2 = 4.0
"""Largest map searched whole (km²): a whole-map search costs about as much as the map's area in
regions (`docs/results/robustness/global_init.md`); beyond it the caller gives a region."""
GPS_K_SIGMA = 3.0
"""Default k of a GPS prior's k-sigma disc (3σ: the fix's error lies inside 98.9 % of the time)."""
GPS_MIN_RADIUS_M = 30.0
"""Default smallest radius of a GPS prior's disc: a fix that claims centimetres still gets a search
that can correct a biased receiver (and the search's own 10 m mode separation has room)."""

RegionKind = Literal["disc", "box", "map"]


def _point(xy: Any, field: str) -> tuple[float, float]:
    try:
        arr = np.asarray(xy, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (2,) or not np.isfinite(arr).all():
        raise ValueError(f"search region: {field} must be two finite numbers (x, y), got {xy!r}")
    return float(arr[0]), float(arr[1])


def _positive(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not (
        math.isfinite(float(value)) and float(value) > 0
    ):
        raise ValueError(f"search region: {field} must be a finite number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class SearchRegion:
    """A region of the plane to search; build it with `disc`, `box`, `from_gps` or `whole_map`.

    Attributes:
        kind: "disc" (`center_xy`, `radius_m`), "box" (`lo_xy`, `hi_xy`) or "map" (the whole map:
            no coordinates).
        center_xy: (x, y) centre of a disc.
        radius_m: its radius, metres.
        lo_xy, hi_xy: (x, y) of a box's south-west and north-east corners (lo < hi on both axes).
        source: how it was made, for messages and reports (e.g. "GPS fix, 3σ = 12.0 m").
    """

    kind: RegionKind
    center_xy: tuple[float, float] | None = None
    radius_m: float | None = None
    lo_xy: tuple[float, float] | None = None
    hi_xy: tuple[float, float] | None = None
    source: str = ""

    # -------------------------------------------------------------------------------- construction

    @classmethod
    def disc(cls, center_xy: Sequence[float] | np.ndarray, radius_m: float, *, source: str = "") -> SearchRegion:
        """The positions within `radius_m` of `center_xy` (2,).

        Raises:
            ValueError: a centre that is not two finite numbers, a radius ≤ 0 or not finite (the
                message names the field).
        """
        return cls("disc", center_xy=_point(center_xy, "center"), radius_m=_positive(radius_m, "radius_m"),
                   source=source)

    @classmethod
    def box(cls, corner_a: Sequence[float] | np.ndarray, corner_b: Sequence[float] | np.ndarray) -> SearchRegion:
        """The axis-aligned box with two opposite corners (any two, in any order).

        Raises:
            ValueError: a corner that is not two finite numbers, or a box of zero width or height.
        """
        a, b = _point(corner_a, "corner_a"), _point(corner_b, "corner_b")
        lo, hi = (min(a[0], b[0]), min(a[1], b[1])), (max(a[0], b[0]), max(a[1], b[1]))
        if not (hi[0] > lo[0] and hi[1] > lo[1]):
            raise ValueError(
                f"search region: the box x {lo[0]:.2f} … {hi[0]:.2f}, y {lo[1]:.2f} … {hi[1]:.2f} has zero area "
                "(its corners must differ in both x and y)"
            )
        return cls("box", lo_xy=lo, hi_xy=hi)

    @classmethod
    def from_gps(
        cls,
        xy: Sequence[float] | np.ndarray,
        cov_xy_m2: Sequence[Sequence[float]] | np.ndarray | None,
        *,
        k_sigma: float = GPS_K_SIGMA,
        min_radius_m: float = GPS_MIN_RADIUS_M,
    ) -> SearchRegion:
        """The disc bounding a GPS fix's k-sigma error ellipse: radius `k_sigma · √λ_max(cov)`, at least
        `min_radius_m`.

        Args:
            xy: (2,) the fix.
            cov_xy_m2: (2, 2) its position covariance, m² (symmetric, positive semi-definite).
            k_sigma: the ellipse's k (> 0).
            min_radius_m: the smallest radius (≥ 0).

        Raises:
            ValueError: no covariance, or one that is not a finite symmetric PSD (2, 2) matrix; a bad
                k_sigma or min_radius_m.
        """
        center = _point(xy, "gps position")
        if cov_xy_m2 is None:
            raise ValueError("search region: the GPS fix has no covariance (cov_xy_m2): give a radius instead")
        try:
            cov = np.asarray(cov_xy_m2, dtype=np.float64)
        except (TypeError, ValueError):
            cov = None
        if cov is None or cov.shape != (2, 2) or not np.isfinite(cov).all():
            raise ValueError(
                f"search region: the GPS fix's covariance cov_xy_m2 must be a finite (2, 2) matrix, got "
                f"{cov_xy_m2 if cov is None else cov.tolist()!r} (unknown entries: give a radius instead)"
            )
        scale = max(float(np.abs(cov).max()), 1e-12)
        eigenvalues = np.linalg.eigvalsh((cov + cov.T) / 2)
        if abs(cov[0, 1] - cov[1, 0]) > 1e-6 * scale or eigenvalues[0] < -1e-9 * scale:
            raise ValueError(f"search region: the GPS fix's covariance cov_xy_m2 must be symmetric positive "
                             f"semi-definite, got {cov.tolist()}")
        k = _positive(k_sigma, "k_sigma")
        if isinstance(min_radius_m, bool) or not (math.isfinite(float(min_radius_m)) and float(min_radius_m) >= 0):
            raise ValueError(f"search region: min_radius_m must be a finite number ≥ 0, got {min_radius_m!r}")
        k_radius = k * math.sqrt(max(float(eigenvalues[1]), 0.0))
        radius = max(k_radius, float(min_radius_m))
        if radius <= 0:
            raise ValueError("search region: the GPS fix's covariance is zero and min_radius_m is 0: give a radius")
        return cls.disc(center, radius, source=f"GPS fix, {k:g}σ = {k_radius:.1f} m")

    @classmethod
    def whole_map(cls) -> SearchRegion:
        """The whole map (searched only when it is small: `check_whole_map`)."""
        return cls("map")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SearchRegion:
        """The region of `to_dict`."""
        kind = data.get("kind")
        if kind == "disc":
            return cls.disc(data["center_xy"], data["radius_m"], source=str(data.get("source", "")))
        if kind == "box":
            return cls.box(data["lo_xy"], data["hi_xy"])
        if kind == "map":
            return cls.whole_map()
        raise ValueError(f"search region: kind must be disc, box or map, got {kind!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (`from_dict` reads them back)."""
        if self.kind == "disc":
            return {"kind": "disc", "center_xy": list(self.center_xy), "radius_m": self.radius_m, "source": self.source}
        if self.kind == "box":
            return {"kind": "box", "lo_xy": list(self.lo_xy), "hi_xy": list(self.hi_xy)}
        return {"kind": "map"}

    def translated(self, offset_xy: Sequence[float] | np.ndarray) -> SearchRegion:
        """The region moved by `offset_xy` (2,) (UTM → map-local: `translated(-geomap.origin_utm)`)."""
        dx, dy = _point(offset_xy, "offset")
        if self.kind == "disc":
            return SearchRegion("disc", center_xy=(self.center_xy[0] + dx, self.center_xy[1] + dy),
                                radius_m=self.radius_m, source=self.source)
        if self.kind == "box":
            return SearchRegion("box", lo_xy=(self.lo_xy[0] + dx, self.lo_xy[1] + dy),
                                hi_xy=(self.hi_xy[0] + dx, self.hi_xy[1] + dy), source=self.source)
        return self

    # -------------------------------------------------------------------------------- geometry

    @property
    def bounds(self) -> tuple[float, float, float, float] | None:
        """(x0, y0, x1, y1) of the region's bounding box; None for the whole map."""
        if self.kind == "disc":
            (cx, cy), r = self.center_xy, self.radius_m
            return (cx - r, cy - r, cx + r, cy + r)
        if self.kind == "box":
            return (*self.lo_xy, *self.hi_xy)
        return None

    @property
    def area_m2(self) -> float | None:
        """The region's own area (m²; not clipped to a map); None for the whole map."""
        if self.kind == "disc":
            return math.pi * self.radius_m**2
        if self.kind == "box":
            return (self.hi_xy[0] - self.lo_xy[0]) * (self.hi_xy[1] - self.lo_xy[1])
        return None

    def contains(self, xy: Tensor) -> Tensor:
        """Which points (..., 2) (float64 tensor) lie in the region: (...) bool, on `xy`'s device."""
        if self.kind == "disc":
            center = torch.tensor(self.center_xy, dtype=xy.dtype, device=xy.device)
            return (xy - center).norm(dim=-1) <= self.radius_m
        if self.kind == "box":
            lo = torch.tensor(self.lo_xy, dtype=xy.dtype, device=xy.device)
            hi = torch.tensor(self.hi_xy, dtype=xy.dtype, device=xy.device)
            return ((xy >= lo) & (xy <= hi)).all(dim=-1)
        return torch.ones(xy.shape[:-1], dtype=torch.bool, device=xy.device)

    def intersects_box(self, lo_xy: Sequence[float], hi_xy: Sequence[float], margin_m: float = 0.0) -> bool:
        """Whether the region grown by `margin_m` meets the closed box [lo_xy, hi_xy] (the whole map meets any)."""
        (x0, y0), (x1, y1) = lo_xy, hi_xy
        if self.kind == "disc":
            cx, cy = self.center_xy
            dx = max(x0 - cx, 0.0, cx - x1)
            dy = max(y0 - cy, 0.0, cy - y1)
            return math.hypot(dx, dy) <= self.radius_m + margin_m
        if self.kind == "box":
            return not (self.hi_xy[0] + margin_m < x0 or x1 < self.lo_xy[0] - margin_m
                        or self.hi_xy[1] + margin_m < y0 or y1 < self.lo_xy[1] - margin_m)
        return True

    def describe(self, digits: int = 1) -> str:
        """A short text for messages: "disc of 500 m around (603500.0, 4478500.0)", "box …", "whole map"."""
        if self.kind == "disc":
            (cx, cy), r = self.center_xy, self.radius_m
            text = f"disc of {r:g} m around ({cx:.{digits}f}, {cy:.{digits}f})"
            return f"{text} ({self.source})" if self.source else text
        if self.kind == "box":
            (x0, y0), (x1, y1) = self.lo_xy, self.hi_xy
            return (f"box x {x0:.{digits}f} … {x1:.{digits}f}, y {y0:.{digits}f} … {y1:.{digits}f} "
                    f"({x1 - x0:.0f} × {y1 - y0:.0f} m)")
        return "whole map"


def check_whole_map(area_km2: float, max_km2: float = WHOLE_MAP_MAX_KM2) -> None:
    """Refuse a whole-map search of a map larger than `max_km2`.

    Raises:
        ValueError: naming the map's area, the limit and the regions to give instead.
    """
    if area_km2 > max_km2:
        raise ValueError(
            f"the map is {area_km2:.3g} km²: give a region (a GPS fix, a radius around a position, or a box) — "
            f"whole-map search is limited to {max_km2:g} km²"
        )
