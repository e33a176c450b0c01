"""The part of `ConsoleSession` that runs a global search (`GlobalLocalise`).

**Global localisation** (`GlobalLocalise`, the BEV-Patch-PF method): a search for the pose without one,
in a region (`bevpf_core.localization.search_region.SearchRegion`: a disc around a position, a box, the
k-sigma disc of the GPS fix) or on the whole map when it is small (`whole_map_max_km2`), from the last
`global_init.frames` frames up to the current one joined by their odometry; the particles are seeded at
the modes. Only the map tiles the region needs are encoded (`MapFeatureTiles`, kept under a byte budget
for the next search in the same area). The search runs on the worker like any command (seconds: other
commands wait); meanwhile snapshots show `progress` (tiles encoded / needed) and say what it does. The
filter scores the spread cloud on wide windows of the same tiles until one crop holds it
(`AerialFeatureCache(wide=...)`).
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future
from typing import Any

import numpy as np

from app.console.commands import (
    GlobalLocalise,
    InvalidCommand,
    NotAvailable,
    NotReady,
)
from app.console.history import ChainStart
from bevpf_core.data.frame import Frame
from bevpf_core.filter.particles import ParticleSet
from bevpf_core.localization.global_init import (
    global_localize,
    particles_from_modes,
    relative_poses,
)
from bevpf_core.localization.search_region import (
    SearchRegion,
    check_whole_map,
)

GLOBAL_INIT_UNAVAILABLE = (
    "global localisation needs the BEV-Patch-PF method (this console runs {method}): initialise with a pose "
    "(click and drag on the map, or POST /api/init with x, y, theta)"
)
GIVE_A_REGION = "give a region: a radius around a position, a box, or a GPS fix with its covariance"
SEARCH_PUBLISH_S = 0.25  # snapshots of a running global search at most this often


class GlobalSearchCommands:
    """Global localisation in a region (worker thread only); a part of `ConsoleSession`."""

    def _on_global_localise(self, command: GlobalLocalise, future: Future) -> str:
        if self._map_tiles is None:
            raise NotAvailable(GLOBAL_INIT_UNAVAILABLE.format(method=self.method))
        index = self._init_index()
        init = ChainStart(index, "global", np.full(3, np.nan), region=self._search_region(command, index))
        self._transaction(lambda: self._start(init))
        result = self._last_search
        assert result is not None
        best = result.modes[0]
        xy = self.geomap.local_to_utm(best.pose_local[:2])
        text = (f"global localisation at frame {index} in the {init.region.describe()}: {len(result.modes)} "
                f"modes, the best ({xy[0]:.1f}, {xy[1]:.1f}, {best.pose_local[2]:.3f} rad) scores {best.score:.3f} "
                f"(z {best.z:.1f}); {result.searched_km2:.3f} km² searched in {result.timings_s['total']:.1f} s "
                f"({result.tiles_encoded} map tiles encoded); {self._params.num_particles} particles")
        if self.live:
            self._start_following()
        self._add_event(text)
        return text


    def _search_region(self, command: GlobalLocalise, index: int) -> SearchRegion:
        """The UTM region a `GlobalLocalise` searches (its "auto" / "gps" resolved at frame `index`).

        Raises:
            InvalidCommand: not a region; a GPS fix without a usable covariance ("gps"); a whole-map
                search of a large map; a region off the map. NotReady: "gps" and no fix.
        """
        def number(value: Any) -> bool:
            return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)

        if not (number(command.k_sigma) and command.k_sigma > 0):
            raise InvalidCommand(f"k_sigma must be a finite number > 0, got {command.k_sigma!r}")
        if not (number(command.min_radius_m) and command.min_radius_m >= 0):
            raise InvalidCommand(f"min_radius_m must be a finite number ≥ 0, got {command.min_radius_m!r}")
        why = ""  # why "auto" fell back to the whole map
        wanted = command.region
        if isinstance(wanted, SearchRegion):
            region = wanted
        elif wanted in ("auto", "gps"):
            fix = self._newest_gps(index)
            if fix is None:
                if wanted == "gps":
                    raise NotReady(f"no GPS fix at frame {index} or the frames before it the search uses: "
                                   f"{GIVE_A_REGION}")
                region, why = SearchRegion.whole_map(), f"no GPS fix at frame {index}, and "
            else:
                try:
                    region = SearchRegion.from_gps(fix[1].xy_utm, fix[1].cov_xy_m2, k_sigma=command.k_sigma,
                                                   min_radius_m=command.min_radius_m)
                except ValueError as exc:
                    if wanted == "gps":
                        raise InvalidCommand(f"the GPS fix of frame {fix[0]}: {exc}") from None
                    region, why = SearchRegion.whole_map(), f"the GPS fix of frame {fix[0]} is unusable ({exc}), and "
        else:
            raise InvalidCommand(f"region must be a SearchRegion, 'auto' or 'gps', got {wanted!r}")
        if region.kind == "map":
            height, width = self.geomap.shape
            try:
                check_whole_map(height * width * self.geomap.res_m_per_px**2 / 1e6, self.whole_map_max_km2)
            except ValueError as exc:
                raise InvalidCommand(f"{why}{exc}") from None
        west, south, east, north = self.geomap.bounds_utm
        if not region.intersects_box((west, south), (east, north)):
            raise InvalidCommand(f"the search region ({region.describe()}, UTM) lies outside the map (UTM x "
                                 f"{west:.1f} … {east:.1f}, y {south:.1f} … {north:.1f})")
        return region


    def _search_frames(self, index: int) -> list[Frame]:
        """The frames a global search at frame `index` uses: up to `global_init.frames` ending there
        (the readable run of them: a live log may have released older frames)."""
        frames = [self._frame(index)]
        for k in range(index - 1, max(index - self.config.global_init.frames, -1), -1):
            try:
                frames.insert(0, self._frame(k))
            except Exception:  # noqa: BLE001 - released or unreadable: search with the newer frames
                break
        return frames


    def _newest_gps(self, index: int) -> tuple[int, Any] | None:
        """(frame index, fix) of the newest GPS fix among the search's frames at `index`, or None."""
        frames = self._search_frames(index)
        for offset, frame in enumerate(reversed(frames)):
            if frame.gps is not None:
                return index - offset, frame.gps
        return None


    def _global_particles(self, init: ChainStart) -> ParticleSet:
        """Search `init.region` from the frames up to `init.frame`; particles at the modes (map-local)."""
        assert self._map_tiles is not None and init.region is not None
        frames = self._search_frames(init.frame)
        bevs = [self.model.observe(frame).bev for frame in frames]
        odom = np.stack([np.asarray(frame.odom_pose, dtype=np.float64) for frame in frames])
        search = self.config.global_init
        self._search_published = 0.0
        try:
            result = global_localize(self.net, self._map_tiles, bevs, relative_poses(odom), search,
                                     region=init.region.translated(-self.geomap.origin_utm),
                                     max_whole_map_km2=self.whole_map_max_km2, progress=self._search_progress)
        finally:
            self._work_progress = None
        self._last_search = result
        pf = self._localizer.pf
        return particles_from_modes(
            result.modes, self._params.num_particles, search.sigma_xy_m, search.sigma_yaw_rad,
            self._localizer.generator, temperature=search.mode_temperature,
            timestamp_s=float(frames[-1].timestamp_s), device=pf.device, dtype=pf.dtype,
        )


    def _search_progress(self, done: int, total: int) -> None:
        """A running global search: show its tiles in a snapshot (at most every `SEARCH_PUBLISH_S`)."""
        self._work_progress = (done, total)
        now = time.monotonic()
        if done == total or now - self._search_published >= SEARCH_PUBLISH_S:
            self._search_published = now
            self._publish(message=f"global localisation: encoding the region's map features, tile {done} of {total}")
