"""The part of `ConsoleSession` that moves the filter along the log: start, step, skip, recover, restore.

Bad frames never stop the session. Every frame is checked before the filter sees it (`BadFrame`:
an image of the wrong shape or type, a non-finite stamp, odometry, K or extrinsic); NaN, ±inf and
negative depth become 0 (invalid, the `Frame` convention). A frame that cannot be read or processed
is skipped: the filter state is exactly what it was before it (the stepper is restored), the next
frame's odometry increment spans the skipped one, the snapshot's `faults` counts it and its `events`
and `message` say why. Degenerate observations (NaN / +inf scores, no valid likelihood: the filter
ignores them, `StepInfo.degenerate`) are events too. An estimate that is not finite re-initialises
the filter around the last finite estimate (carried to the frame by its odometry increment, with
the parameters' initial spread) and is an event.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from app.console.commands import (
    NotReady,
)
from app.console.history import ChainStart, KeptState
from bevpf_core.localization.health import Health, HealthState, update_health
from bevpf_core.localization.runner import (
    FrameResult,
    StepperCheckpoint,
)

logger = logging.getLogger("bevpf.console")


class NonFiniteEstimate(ArithmeticError):
    """A processed frame gave an estimate that is not finite (the session re-initialises)."""


class FrameChain:
    """Processing frames and keeping their states (worker thread only); a part of `ConsoleSession`."""

    def _transaction(self, run: Callable[[], Any]) -> Any:
        """Run a change of the filter state; if it raises, the stepper is exactly where it was."""
        before = self._stepper.checkpoint() if self._stepper.index is not None else None
        generator = self._localizer.generator.get_state()
        init = self._init
        try:
            return run()
        except BaseException:
            if before is not None:
                self._stepper.restore(before)
            else:
                self._stepper.reset()
                self._localizer.generator.set_state(generator)
            self._init = init
            raise


    def _start(self, init: ChainStart, *, recovery: bool = False) -> None:
        """Initialise the stepper at `init.frame` (a pose or the global initialisation) and keep the state."""
        if init.kind == "pose":
            self._process(
                lambda: self._stepper.start(init.frame, init.anchor_utm, sigma_xy_m=init.sigma_xy_m,
                                            sigma_yaw_rad=init.sigma_yaw_rad),
                init,
            )
        else:
            particles = self._global_particles(init)
            # Dead reckoning is anchored at the first estimate: the record is completed once it exists.
            self._process(lambda: self._stepper.start_from_particles(init.frame, particles), init,
                          anchor_from_result=True)
        region = None if init.region is None else init.region.to_dict()
        self._journal_op("start", frame=init.frame, kind=init.kind,
                         pose=None if init.kind == "global" else init.anchor_utm.tolist(),
                         sigma_xy_m=init.sigma_xy_m, sigma_yaw_rad=init.sigma_yaw_rad, recovery=recovery,
                         region=region, **self._estimate_fields())


    def _process(self, run: Callable[[], FrameResult | None], init: ChainStart | None = None, *,
                 anchor_from_result: bool = False) -> FrameResult | None:
        """Process one frame with the stepper, then drop the states ahead of it and keep its state.

        Raises:
            NonFiniteEstimate: the estimate is not finite (nothing was recorded; the caller restores).
        """
        result = run()
        if result is not None and not np.isfinite(result.pose_utm).all():
            raise NonFiniteEstimate(f"the estimate {np.round(result.pose_utm, 3).tolist()} is not finite")
        k = self._stepper.index
        if init is not None:
            if anchor_from_result:
                anchor = result.pose_utm.copy() if result is not None else np.full(3, np.nan)
                init = dataclasses.replace(init, anchor_utm=anchor)
            odom = None if result is None else np.asarray(result.odom_pose, dtype=np.float64).copy()
            self._init = init = dataclasses.replace(init, anchor_odom=odom)
        assert self._init is not None
        self._drop_after(k)
        if result is not None:
            self._rows.write(result, self._frame(k))
            info = result.step_info
            if info is not None and info.degenerate:
                self._faults["degenerate_updates"] += 1
                self._add_event(f"frame {k}: {info.reason}")
            if self._view.cleaned(k):
                self._faults["depth_cleaned"] += 1
            self._journal_row(result)
        self._keep(k, self._judge_health(k, result, fresh=init is not None))
        if self._seek is None and self._playing:
            self._pacer.processed()
        return result

    def _judge_health(self, k: int, result: FrameResult | None, *, fresh: bool) -> tuple[HealthState, Health]:
        """The health at frame k: judged on from frame k − 1's state, or afresh at an initialisation."""
        before = None if fresh else self._kept.get(k - 1)
        previous = before.health[0] if before is not None and before.health is not None else HealthState()
        info = None if result is None else result.step_info
        n = self._params.num_particles if result is None or result.particles is None else result.particles.num_particles
        return update_health(self.config.health, self.config.recovery, previous, info, k, n)


    def _advance(self) -> str | None:
        """Process the next frame; returns a message when it had to be skipped or recovered.

        A frame that cannot be read or processed is skipped (the filter state is what it was, the
        next increment spans it); an estimate that is not finite re-initialises around the last one.
        """
        k = self._stepper.index
        before = self._stepper.checkpoint()
        try:
            self._transaction(lambda: self._process(self._stepper.step))
        except NonFiniteEstimate as exc:
            return self._recover(before, k + 1, str(exc))
        except Exception as exc:  # a frame that cannot be read (corrupt), checked (BadFrame) or processed
            if isinstance(exc, ValueError | IndexError):  # the data's fault: the message says what was wrong
                logger.warning("console: frame %d skipped: %s", k + 1, exc)
            else:
                logger.exception("console: frame %d could not be processed", k + 1)
            return self._skip(before, k + 1, f"{type(exc).__name__}: {exc}")
        self._journal_op("step", frame=k + 1, **self._estimate_fields())
        return None


    def _skip(self, before: StepperCheckpoint, j: int, why: str) -> str:
        """Go past frame j without processing it: the state of frame j − 1, with frame j as the last one."""
        self._stepper.restore(before)
        self._stepper.skip_next()
        self._drop_after(j - 1)
        self._rows.skip(j)
        before = self._kept.get(j - 1)
        self._kept[j] = KeptState(self._stepper.checkpoint(), self._init, None if before is None else before.health)
        self._faults["frames_skipped"] += 1
        text = f"frame {j} skipped: {why}"
        self._add_event(text)
        self._journal_op("skip", frame=j, error=why)
        if self._seek is None and self._playing:
            self._pacer.processed()
        return text


    def _recover(self, before: StepperCheckpoint, j: int, why: str) -> str:
        """Re-initialise at frame j around the last finite estimate, carried there by the odometry."""
        last = before.result
        anchor = last.pose_utm if last is not None else (None if self._init is None else self._init.anchor_utm)
        if anchor is None or not np.isfinite(anchor).all():
            return self._skip(before, j, f"{why}; no finite estimate to re-initialise around")
        self._stepper.restore(before)
        pose = self._stepper.carried_pose(anchor, j)
        init = ChainStart(j, "pose", pose.copy())
        try:
            self._transaction(lambda: self._start(init, recovery=True))
        except Exception as exc:
            return self._skip(before, j, f"{why}; re-initialising around the last finite estimate failed: {exc}")
        self._faults["estimate_recoveries"] += 1
        origin = f" (frame {last.index})" if last is not None else ""
        text = (f"frame {j}: {why}: re-initialised around the last finite estimate{origin}, carried by the "
                f"odometry to ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.3f} rad)")
        self._add_event(text)
        return text


    def _keep(self, k: int, health: tuple[HealthState, Health] | None) -> None:
        self._kept[k] = KeptState(self._stepper.checkpoint(), self._init, health)
        old = self._kept.get(k - self.observation_keep)
        if old is not None:
            self._kept[k - self.observation_keep] = dataclasses.replace(old, checkpoint=self._lighten(old.checkpoint))
        while len(self._kept) > self.history_limit:
            del self._kept[min(self._kept)]


    def _lighten(self, checkpoint: StepperCheckpoint) -> StepperCheckpoint:
        """The checkpoint without what can be recomputed (its observation; its crop under "per_frame")."""
        result = checkpoint.result
        if result is not None and result.observation is not None:
            checkpoint = dataclasses.replace(checkpoint, result=dataclasses.replace(result, observation=None))
        state = checkpoint.localizer_state
        if self.aerial_cache == "per_frame" and dataclasses.is_dataclass(state) and getattr(state, "aerial", None):
            checkpoint = dataclasses.replace(checkpoint, localizer_state=dataclasses.replace(state, aerial=None))
        return checkpoint


    def _drop_after(self, k: int) -> None:
        for i in [i for i in self._kept if i > k]:
            del self._kept[i]
        self._rows.clear_after(k)


    def _restore(self, target: int, what: str) -> None:
        entry = self._kept.get(target)
        if entry is None:
            earliest = min(self._kept) if self._kept else None
            if earliest is not None and target < earliest and self._kept[earliest].init.frame == earliest:
                raise NotReady(f"{what}: frame {target} comes before frame {earliest}, where the filter was "
                               "initialised: reset, seek there and initialise")
            if earliest is not None and target < earliest:
                raise NotReady(f"{what}: only the last {self.history_limit} states are kept (from frame {earliest})")
            raise NotReady(f"{what}: the state of frame {target} is not kept")
        self._stepper.restore(entry.checkpoint)
        self._init = entry.init
        state = self._localizer.state
        if state is not None and state.particles.num_particles != self._params.num_particles:
            self._localizer.set_filter_config(self._params)  # the live particle count applies from here
        self._journal_op("restore", frame=target)
