"""The part of `ConsoleSession` that runs a what-if: a second parameter set over the same frames, from the same start.

`WhatIf(values)` takes the current chain — its start (`ChainStart`: the frame and pose, or the modes of
the global search it began with) and the frames processed since, up to the current one — and runs a
second `RunStepper` over exactly those frames with the parameters changed by `values` (validated as
every parameter change is: `params.validate_params`). Same log, same network, same seed, the same
engine as every other run (`RunStepper.start` / `start_from_particles`, then `step`); only the
parameters differ (a changed initial spread applies to a start from a pose; a start from a global
search re-seeds its modes with the search's own spread, `global_init.sigma_*`). The result (`WhatIfRun`) is in the snapshot: its track (drawn on the map beside the
current one), its error and ESS per frame (``GET /api/whatif``), and the ATE of both runs over the
frames with ground truth; the winner's parameters export as a filter YAML (``GET
/api/params/export?which=whatif``). The what-if runs on the worker like a global search (other
commands wait; snapshots show its progress); `ClearWhatIf` drops it, and so does opening another log.
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from app.console.commands import ClearWhatIf, NotReady, WhatIf
from app.console.params import validate_params
from bevpf_core.config.schema import FilterConfig
from bevpf_core.localization.global_init import particles_from_modes
from bevpf_core.localization.localizer import ParticleFilterLocalizer
from bevpf_core.localization.runner import RunSpec, RunStepper, build_localizer

__all__ = ["WHATIF_PUBLISH_S", "WhatIfRun", "WhatIfRuns"]

WHATIF_PUBLISH_S = 0.25
"""Snapshots of a running what-if at most this often."""


@dataclass(frozen=True, eq=False)
class WhatIfRun:
    """A second parameter set run over the current chain's frames (read-only arrays).

    Attributes:
        params: its filter parameters; changed: the keys that differ from the run it is compared with.
        frame: (M,) the frames, from the chain's start to the frame current when it ran.
        est_utm: (M, 3) its estimate; error_m: (M,) its planar error (NaN without ground truth);
        ess: (M,) its ESS after each update.
        current_error_m: (M,) the current run's error at the same frames (NaN where it has none).
        ate_m, current_ate_m: position RMSE over the frames where both have an error (None: no ground truth).
        winner: "whatif", "current" (the lower ATE; ties go to "current"), or None without ground truth.
    """

    params: FilterConfig
    changed: tuple[str, ...]
    frame: np.ndarray
    est_utm: np.ndarray
    error_m: np.ndarray
    ess: np.ndarray
    current_error_m: np.ndarray
    ate_m: float | None
    current_ate_m: float | None
    winner: Literal["whatif", "current"] | None

    def summary(self) -> dict[str, Any]:
        """The small JSON of the state: what changed, over which frames, who won."""
        return {"changed": {k: getattr(self.params, k) for k in self.changed},
                "first_frame": int(self.frame[0]), "last_frame": int(self.frame[-1]),
                "ate_m": self.ate_m, "current_ate_m": self.current_ate_m, "winner": self.winner}


def _rmse(errors: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(errors**2))) if errors.size else None


class WhatIfRuns:
    """`WhatIf` / `ClearWhatIf` (worker thread only); a part of `ConsoleSession`."""

    def _on_what_if(self, command: WhatIf, future: Future) -> str:
        self._require_started()
        init, k = self._init, self._stepper.index
        assert init is not None and k is not None
        params = validate_params(self._params, command.values)
        changed = tuple(key for key in FilterConfig.model_fields if getattr(params, key) != getattr(self._params, key))
        spec = RunSpec(log_path=Path("what-if"), method=self.method, device=self.device, seed=self.seed,
                       aerial_cache=self.aerial_cache)
        localizer, _ = build_localizer(spec, self.config.model_copy(update={"filter": params}), self.geomap, self.net,
                                       map_tiles=self._map_tiles)
        assert isinstance(localizer, ParticleFilterLocalizer)
        stepper = RunStepper(self._view, self.geomap, localizer)
        if init.kind == "pose":
            # The start's own spread, unless the what-if changes the initial spread.
            sx = params.init_sigma_xy_m if "init_sigma_xy_m" in changed else init.sigma_xy_m
            sy = params.init_sigma_yaw_rad if "init_sigma_yaw_rad" in changed else init.sigma_yaw_rad
            first = stepper.start(init.frame, init.anchor_utm, sigma_xy_m=sx, sigma_yaw_rad=sy)
        else:
            search = self._last_search
            if search is None:
                raise NotReady("what-if: the global search this run started from is not kept: initialise again")
            cfg = self.config.global_init
            pf = localizer.pf
            particles = particles_from_modes(
                search.modes, params.num_particles, cfg.sigma_xy_m, cfg.sigma_yaw_rad, localizer.generator,
                temperature=cfg.mode_temperature, timestamp_s=float(self._frame(init.frame).timestamp_s),
                device=pf.device, dtype=pf.dtype,
            )
            first = stepper.start_from_particles(init.frame, particles)
        results = [first]
        published = time.monotonic()
        total = k - init.frame
        try:
            while stepper.index < k:
                if self._rows.skipped[stepper.index + 1 - self._rows.offset]:
                    stepper.skip_next()  # the current run skipped it: the same frames for both
                    continue
                results.append(stepper.step())
                now = time.monotonic()
                if now - published >= WHATIF_PUBLISH_S:
                    published = now
                    self._work_progress = (stepper.index - init.frame, total)
                    self._publish(message=f"what-if: frame {stepper.index} of {init.frame}–{k}")
        finally:
            self._work_progress = None
        kept = [r for r in results if r is not None]
        frames = np.array([r.index for r in kept], dtype=np.int64)
        est = np.array([r.pose_utm for r in kept], dtype=np.float64).reshape(-1, 3)
        gt = np.array([np.full(3, np.nan) if r.gt_pose_utm is None else r.gt_pose_utm for r in kept]).reshape(-1, 3)
        error = np.hypot(est[:, 0] - gt[:, 0], est[:, 1] - gt[:, 1])
        history = self._history()
        current = np.full(len(frames), np.nan)
        index = {int(f): i for i, f in enumerate(history.frame)}
        for j, f in enumerate(frames):
            if int(f) in index:
                current[j] = history.error_m[index[int(f)]]
        both = np.isfinite(error) & np.isfinite(current)
        ate, current_ate = _rmse(error[both]), _rmse(current[both])
        winner = None if ate is None or current_ate is None else ("whatif" if ate < current_ate else "current")
        arrays = [frames, est, error, np.array([r.ess for r in kept], dtype=np.float64), current]
        for a in arrays:
            a.setflags(write=False)
        self._whatif = WhatIfRun(params, changed, *arrays[:4], arrays[4], ate, current_ate, winner)
        what = ", ".join(f"{key} {getattr(self._params, key)} → {getattr(params, key)}" for key in changed) or "no change"
        text = f"what-if ({what}) over frames {init.frame}–{k}"
        if ate is not None and current_ate is not None:
            better = "the what-if" if winner == "whatif" else "the current parameters"
            text += f": ATE {ate:.2f} m against {current_ate:.2f} m now ({better} win)"
        self._add_event(text)
        return text

    def _on_clear_what_if(self, command: ClearWhatIf, future: Future) -> str:
        self._whatif = None
        return "what-if cleared"

    def whatif_params_yaml(self) -> str:
        """The what-if's parameters as a filter config YAML (as `params_yaml`)."""
        run = self.snapshot().whatif
        if run is None:
            raise NotReady("no what-if has run: POST /api/whatif with the parameters to try")
        snap = dataclasses.replace(self.snapshot(), params=run.params)
        return self.params_yaml(snap)

