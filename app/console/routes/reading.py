"""The reading routes: health, state, estimate, trajectory, history, report, panels.
"""

from __future__ import annotations

import importlib.util
import logging
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import PlainTextResponse, Response

from app.console.api_models import (
    EstimateResponse,
    HealthModel,
    HistoryModel,
    MarkModel,
    StateModel,
    TrajectoryModel,
    clean_json,
    state_dict,
)
from app.console.marks import marks_csv
from app.console.routes.context import ApiContext
from bevpf_core.localization.runner import CSV_COLUMNS

logger = logging.getLogger("bevpf.console")

PANEL_NAMES = ("rgb", "depth", "bev_c", "bev_g", "aerial_f", "likelihood")



_PANEL_CACHE_ENTRIES = 24




class _PanelCache:
    """PNG bytes per (panel, snapshot version): each panel is rendered once per state."""

    def __init__(self, entries: int = _PANEL_CACHE_ENTRIES) -> None:
        self.entries = entries
        self._items: OrderedDict[tuple[str, int], bytes] = OrderedDict()

    def get(self, key: tuple[str, int]) -> bytes | None:
        return self._items.get(key)

    def put(self, key: tuple[str, int], value: bytes) -> None:
        self._items[key] = value
        while len(self._items) > self.entries:
            self._items.popitem(last=False)




def reading_router(ctx: ApiContext) -> APIRouter:
    """The GET routes of the state: health, state, estimate, trajectory, history, report, panels."""
    session, started = ctx.session, ctx.started
    panels = _PanelCache()
    router = APIRouter()

    @router.get("/api/health", response_model=HealthModel, tags=["state"])
    def health() -> dict[str, Any]:
        """Liveness: answers as soon as the server runs."""
        snap = session.snapshot()
        return {"status": "ok", "version": snap.version, "log_name": snap.log_name,
                "worker_alive": session.worker_alive, "uptime_s": time.monotonic() - started}

    @router.get("/api/state", response_model=StateModel, tags=["state"])
    def state() -> dict[str, Any]:
        """The session's state (the same JSON `/api/stream` pushes)."""
        return state_dict(session.snapshot(), session)

    @router.get("/api/estimate", response_model=EstimateResponse, tags=["state"])
    def estimate() -> dict[str, Any]:
        """The current estimate (UTM and lat/lon) with its covariance, and the ground truth if known."""
        snap = session.snapshot()
        data = state_dict(snap, session)
        return {k: data[k] for k in ("frame_index", "timestamp_s", "estimate", "gt", "error_m")}

    @router.get(
        "/api/trajectory",
        response_model=TrajectoryModel,
        tags=["state"],
        responses={200: {"content": {"text/csv": {}}, "description": "JSON, or CSV with ?format=csv"}},
    )
    def trajectory(format: Literal["json", "csv"] = Query("json", description="json or csv")) -> Any:
        """The trajectory up to the current frame: JSON, or the CSV `bevpf run` writes (`runner.CSV_COLUMNS`)."""
        snap = session.snapshot()
        if format == "csv":
            name = Path(snap.log_name).stem or "log"
            return PlainTextResponse(
                session.trajectory_csv(snap),
                media_type="text/csv",
                headers={"Content-Disposition": f'attachment; filename="{name}_trajectory.csv"'},
            )
        h = snap.history
        return clean_json({"columns": list(CSV_COLUMNS), "frames": h.frame.tolist(), "rows": h.csv.tolist(),
                           "marks": [m.to_dict() for m in snap.marks]})

    @router.get("/api/marks", tags=["state"], response_model=list[MarkModel],
                responses={200: {"content": {"text/csv": {}}, "description": "JSON, or CSV with ?format=csv"}})
    def marks(format: Literal["json", "csv"] = Query("json", description="json or csv")) -> Any:
        """The timeline marks (frame, seconds since the log's start, text): JSON, or CSV to go with the trajectory."""
        snap = session.snapshot()
        if format == "csv":
            name = Path(snap.log_name).stem or "log"
            return PlainTextResponse(marks_csv(snap.marks), media_type="text/csv",
                                     headers={"Content-Disposition": f'attachment; filename="{name}_marks.csv"'})
        return [m.to_dict() for m in snap.marks]

    @router.get("/api/history", response_model=HistoryModel, tags=["state"])
    def history() -> dict[str, Any]:
        """Per-frame series up to the current frame (estimate, ground truth, dead reckoning, GPS, ESS, α, σ², error)."""
        h = session.snapshot().history
        return clean_json({name: getattr(h, name).tolist() for name in HistoryModel.model_fields})

    @router.get("/api/report", response_class=PlainTextResponse, tags=["state"],
             responses={200: {"content": {"text/markdown": {}}}})
    def report() -> PlainTextResponse:
        """The session report (Markdown): log, frames, ATE so far vs ground truth and dead reckoning, parameters, events."""
        snap = session.snapshot()
        name = Path(snap.log_name).stem or "log"
        return PlainTextResponse(
            session.report_markdown(snap),
            media_type="text/markdown",
            headers={"Content-Disposition": f'attachment; filename="{name}_report.md"'},
        )

    @router.get("/api/panels/{name}.png", tags=["state"], responses={200: {"content": {"image/png": {}}}})
    def panel(name: str) -> Response:
        """A panel of the current frame as PNG: rgb, depth, bev_c, bev_g, aerial_f or likelihood."""
        if name not in PANEL_NAMES:
            raise HTTPException(404, detail=f"no panel {name!r}; panels: {', '.join(PANEL_NAMES)}")
        if importlib.util.find_spec("app.console.panels") is None:
            raise HTTPException(503, detail="panels are not available: app/console/panels.py is not installed")
        from app.console.panels import render_panel

        snap = session.snapshot()
        key = (name, snap.version)
        png = panels.get(key)
        if png is None:
            try:
                png = render_panel(name, snap, session)
            except (LookupError, ValueError) as exc:
                raise HTTPException(404, detail=f"panel {name}: {exc}") from None
            except Exception as exc:  # a state the panel cannot draw: say so, keep serving
                logger.exception("console: panel %s failed at version %d", name, snap.version)
                raise HTTPException(404, detail=f"panel {name} cannot be drawn now ({type(exc).__name__}: {exc})") from None
            panels.put(key, png)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    return router
