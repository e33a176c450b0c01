"""The filter parameters: read, change, reset, export (`/api/params…`).
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Body, HTTPException, Query
from fastapi.responses import PlainTextResponse

from app.console.api_models import ParamsModel
from app.console.commands import (
    ResetParams,
    SetParams,
)
from app.console.routes.context import ApiContext
from app.console.snapshot import SessionSnapshot
from bevpf_core.config.schema import FilterConfig


def parameters_router(ctx: ApiContext) -> APIRouter:
    """``/api/params`` (GET, PUT), ``/api/params/reset`` and ``/api/params/export``."""
    session, command = ctx.session, ctx.command
    router = APIRouter()

    def params_dict(snap: SessionSnapshot) -> dict[str, Any]:
        changed = [k for k in FilterConfig.model_fields if getattr(snap.params, k) != getattr(snap.config_params, k)]
        return {"params": snap.params.model_dump(mode="json"), "config": snap.config_params.model_dump(mode="json"),
                "changed": changed}

    @router.get("/api/params", response_model=ParamsModel, tags=["parameters"])
    def get_params() -> dict[str, Any]:
        """The live filter parameters and those of the config files."""
        return params_dict(session.snapshot())

    @router.put("/api/params", response_model=ParamsModel, tags=["parameters"])
    async def put_params(
        values: dict[str, Any] = Body(..., examples=[{"tau_s": 0.05, "num_particles": 256}]),
    ) -> dict[str, Any]:
        """Change parameters (any keys of the filter config); applied from the next step. 400 names a bad key."""
        await command(SetParams(values))
        return params_dict(session.snapshot())

    @router.post("/api/params/reset", response_model=ParamsModel, tags=["parameters"])
    async def reset_params() -> dict[str, Any]:
        """Return to the parameters of the config files (from the next step)."""
        await command(ResetParams())
        return params_dict(session.snapshot())

    @router.get("/api/params/export", response_class=PlainTextResponse, tags=["parameters"],
             responses={200: {"content": {"application/x-yaml": {}}}})
    def export_params(
        which: Literal["live", "whatif", "winner"] = Query(
            "live", description="live: the parameters now; whatif: the what-if's; winner: the what-if's when it won "
            "(lower ATE over its frames), else the live ones"),
    ) -> PlainTextResponse:
        """The live (or the what-if's) parameters as a filter config YAML (usable as configs/filter/<name>.yaml)."""
        run = session.snapshot().whatif
        if which != "live" and run is None:
            raise HTTPException(409, detail="no what-if has run: POST /api/whatif with the parameters to try")
        use_whatif = which == "whatif" or (which == "winner" and run is not None and run.winner == "whatif")
        return PlainTextResponse(
            session.whatif_params_yaml() if use_whatif else session.params_yaml(), media_type="application/x-yaml",
            headers={"Content-Disposition": 'attachment; filename="filter.yaml"'},
        )

    return router
