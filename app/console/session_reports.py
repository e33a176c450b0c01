"""The part of `ConsoleSession` that writes what an operator downloads: trajectory, parameters, report.
"""

from __future__ import annotations

import datetime
import io

import numpy as np
import yaml

from app.console.snapshot import FAULT_KEYS, SessionSnapshot
from bevpf_core.config.schema import FilterConfig
from bevpf_core.geometry import se2_np
from bevpf_core.localization.runner import (
    CSV_COLUMNS,
)


class SessionReports:
    """The trajectory CSV, the parameter YAML and the Markdown report; a part of `ConsoleSession`."""

    def trajectory_csv(self, snapshot: SessionSnapshot | None = None) -> str:
        """The trajectory up to the snapshot's frame as CSV in `runner.CSV_COLUMNS` (as `bevpf run` writes it)."""
        snap = snapshot or self.snapshot()
        out = io.StringIO()
        out.write(",".join(CSV_COLUMNS) + "\n")
        for row in snap.history.csv:
            out.write(",".join(repr(float(v)) for v in row) + "\n")
        return out.getvalue()


    def params_yaml(self, snapshot: SessionSnapshot | None = None) -> str:
        """The live parameters as a complete `configs/filter/` YAML file (load it with `--set` or as the filter config)."""
        snap = snapshot or self.snapshot()
        changed = [k for k in FilterConfig.model_fields if getattr(snap.params, k) != getattr(snap.config_params, k)]
        header = (
            "# Filter parameters exported from the bevpf console "
            f"({datetime.datetime.now(datetime.UTC).strftime('%Y-%m-%d %H:%M:%S UTC')}).\n"
            f"# Log: {snap.log_path}\n"
            f"# Changed from the config: {', '.join(changed) if changed else 'none'}\n"
        )
        return header + yaml.safe_dump(snap.params.model_dump(mode="json"), sort_keys=False)


    def report_markdown(self, snapshot: SessionSnapshot | None = None) -> str:
        """The session report: log, frames, ATE so far against ground truth and dead reckoning, parameters, events."""
        snap = snapshot or self.snapshot()
        h = snap.history
        now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
        lines = [
            "# bevpf console session report",
            "",
            f"- Generated: {now}",
            f"- Log: `{snap.log_path}` ({snap.num_frames} frames"
            + (f", {snap.log_rate_hz:.2f} Hz" if snap.log_rate_hz else "") + ")",
            f"- Map: `{self.config.map.path}` ({self.geomap.zone}, {self.geomap.res_m_per_px:.2f} m/px)",
            f"- Method: {self.method}; device {self.device}; seed {self.seed}; aerial crops: {self.aerial_cache}",
        ]
        if snap.frame_index is None:
            lines.append("- State: not initialised")
        else:
            lines.append(
                f"- Frames in the trajectory: {len(h)} (frames {int(h.frame[0])}–{int(h.frame[-1])}); "
                f"current frame {snap.frame_index}, initialised at frame {snap.init_frame}"
            )
        lines += ["", "## Accuracy so far", ""]
        has_gt = np.isfinite(h.gt_utm[:, 0]) if len(h) else np.zeros(0, dtype=bool)
        if not has_gt.any():
            lines.append("No ground truth at the processed frames: no ATE.")
        else:
            from bevpf_core.evaluation.metrics import AteResult

            lines += [
                "ATE without alignment over the frames with ground truth (position RMSE; heading RMSE).",
                "",
                "| trajectory | poses | ATE (m) | mean (m) | max (m) | heading RMSE (deg) |",
                "|---|---|---|---|---|---|",
            ]
            for name, poses in (("estimate", h.est_utm), ("dead reckoning", h.odom_utm)):
                err = np.hypot(*(poses[has_gt, :2] - h.gt_utm[has_gt, :2]).T)
                heading = se2_np.wrap_angle(poses[has_gt, 2] - h.gt_utm[has_gt, 2])
                a = AteResult.from_errors(h.t[has_gt], err, heading)
                lines.append(
                    f"| {name} | {a.n} | {a.rmse_m:.3f} | {a.mean_m:.3f} | {a.max_m:.3f} | {a.heading_rmse_deg:.2f} |"
                )
        lines += ["", "## Filter parameters", "", "| parameter | live | config |", "|---|---|---|"]
        for key in FilterConfig.model_fields:
            live, conf = getattr(snap.params, key), getattr(snap.config_params, key)
            mark = " **(changed)**" if live != conf else ""
            lines.append(f"| {key} | {live}{mark} | {conf} |")
        lines += ["", "## Faults", ""]
        lines += [f"- {key.replace('_', ' ')}: {snap.faults.get(key, 0)}" for key in FAULT_KEYS]
        lines.append(f"- localisation health now: {snap.health.state} ({snap.health.reason})")
        if snap.ingest is not None:
            ingest = snap.ingest
            refused = ", ".join(f"{k} {v}" for k, v in sorted(ingest["rejected"].items())) or "none"
            lines += [f"- live: {ingest['frames_emitted']} frames assembled, {ingest['frames_taken']} taken, "
                      f"{ingest['frames_dropped']} dropped (latest wins); refused: {refused}"]
        if self.journal_dir is not None:
            lines.append(f"- journal: `{self.journal_dir}`" + (f" ({snap.resumed})" if snap.resumed else ""))
        lines += ["", "## Marks", ""]
        lines += [f"- frame {m.frame}" + (f" ({m.t_s:.1f} s)" if m.t_s is not None else "") + f": {m.text}"
                  for m in snap.marks] or ["- none"]
        lines += ["", "## Events", ""]
        lines += [f"- {e}" for e in snap.events] or ["- none"]
        if snap.earliest_frame is not None:
            lines += [
                "",
                "## Step-back history",
                "",
                f"States kept from frame {snap.earliest_frame} (at most {self.history_limit}); "
                f"{self.history_nbytes() / 2**20:.1f} MiB.",
            ]
        return "\n".join(lines) + "\n"
