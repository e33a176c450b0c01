"""The command routes: initialise, global localisation, the region tool, transport, logs, live reset.
"""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, HTTPException

from app.console.api_models import (
    GlobalLocaliseRequest,
    InitRequest,
    LogRequest,
    LogsModel,
    MarkRequest,
    RegionToolModel,
    RegionToolRequest,
    SeekRequest,
    SpeedRequest,
    StateModel,
    WhatIfModel,
    WhatIfRequest,
    clean_json,
    search_region,
)
from app.console.commands import (
    AddMark,
    ClearWhatIf,
    GlobalLocalise,
    Initialise,
    InitialiseFromGps,
    LoadLog,
    Pause,
    Play,
    RemoveMarks,
    Rerun,
    Reset,
    ResetLiveSource,
    Seek,
    SetSpeed,
    StepBack,
    StepForward,
    WhatIf,
)
from app.console.routes.context import ApiContext


def control_router(ctx: ApiContext) -> APIRouter:
    """The command routes (each sends one command and answers with the state after it)."""
    session, command = ctx.session, ctx.command
    router = APIRouter()

    @router.post("/api/init", response_model=StateModel, tags=["commands"])
    async def init(body: InitRequest) -> Any:
        """Initialise the filter around a pose (UTM, or lon/lat) at the current frame."""
        if body.frame == "gps":
            return await command(InitialiseFromGps(body.theta, body.sigma_xy_m, body.sigma_yaw_rad))
        if body.frame == "latlon":
            if not (-90 <= body.y <= 90 and -180 <= body.x <= 180):
                raise HTTPException(400, detail=f"lat/lon out of range: latitude y={body.y}, longitude x={body.x}")
            xy = session.geomap.local_to_utm(session.geomap.latlon_to_local(body.y, body.x))
            pose = (float(xy[0]), float(xy[1]), body.theta)
        else:
            pose = (body.x, body.y, body.theta)
        return await command(Initialise(pose, body.sigma_xy_m, body.sigma_yaw_rad))

    @router.post("/api/global_localise", response_model=StateModel, tags=["commands"],
              responses={202: {"description": "still searching; the state so far (see progress)"}})
    async def global_localise(body: GlobalLocaliseRequest | None = None) -> Any:
        """Initialise without a pose: search a region of the map (a disc, a box, the GPS fix's k-sigma disc,
        or the whole map when it is small) and seed the particles at the modes found. 400 for a bad or
        off-map region, 409 when the session cannot (not BEV-Patch-PF, region=gps without a fix)."""
        body = GlobalLocaliseRequest() if body is None else body
        try:
            region = search_region(body, session.geomap)
        except ValueError as exc:
            raise HTTPException(400, detail=str(exc)) from None
        return await command(GlobalLocalise(region, k_sigma=body.k_sigma, min_radius_m=body.min_radius_m))

    def region_tool_state() -> dict[str, Any]:
        from app.console.scene import scene_of

        scene = scene_of(session)
        if scene is None:
            raise HTTPException(503, detail="this console has no map view")
        click = scene.last_click
        return {"armed": scene.box_tool_armed, "last_click": None if click is None else {
            "x": float(click.xy_utm[0]), "y": float(click.xy_utm[1]), "lat": click.lat_deg, "lon": click.lon_deg}}

    @router.get("/api/region_tool", response_model=RegionToolModel, tags=["commands"])
    async def get_region_tool() -> Any:
        """The map view's "Search box" tool (armed or not) and the last click on the map."""
        return region_tool_state()

    @router.post("/api/region_tool", response_model=RegionToolModel, tags=["commands"])
    async def set_region_tool(body: RegionToolRequest | None = None) -> Any:
        """Arm the map view's "Search box" tool: the operator's next drag on the map is a box, and global
        localisation searches it (503 without a map view)."""
        from app.console.scene import scene_of

        scene = scene_of(session)
        if scene is None:
            raise HTTPException(503, detail="this console has no map view")
        await asyncio.to_thread(scene.arm_box_tool, True if body is None else body.armed)
        return region_tool_state()

    @router.post("/api/whatif", response_model=StateModel, tags=["parameters"])
    async def what_if(body: WhatIfRequest) -> Any:
        """Run a second parameter set over the current run's frames, from the same start (the same engine);
        both tracks are drawn on the map, both ATEs in the state's ``whatif``. 400 names a bad parameter."""
        return await command(WhatIf(body.values))

    @router.get("/api/whatif", response_model=WhatIfModel, tags=["parameters"])
    def get_what_if() -> Any:
        """The what-if run per frame (estimate, error, ESS) beside the current run's error (404: none has run)."""
        run = session.snapshot().whatif
        if run is None:
            raise HTTPException(404, detail="no what-if has run: POST /api/whatif with the parameters to try")
        return clean_json({**run.summary(), "params": run.params.model_dump(mode="json"), "frames": run.frame.tolist(),
                           "est": run.est_utm.tolist(), "error_m": run.error_m.tolist(), "ess": run.ess.tolist(),
                           "current_error_m": run.current_error_m.tolist()})

    @router.delete("/api/whatif", response_model=StateModel, tags=["parameters"])
    async def clear_what_if() -> Any:
        """Drop the what-if run."""
        return await command(ClearWhatIf())

    @router.post("/api/marks", response_model=StateModel, tags=["commands"])
    async def add_mark(body: MarkRequest) -> Any:
        """Mark a frame on the timeline ("lost here"); kept in the journal, listed in the report."""
        return await command(AddMark(body.text, body.frame))

    @router.delete("/api/marks/{frame}", response_model=StateModel, tags=["commands"])
    async def remove_marks(frame: int) -> Any:
        """Remove the marks at a frame (400 when there is none)."""
        return await command(RemoveMarks(frame))

    @router.post("/api/reset", response_model=StateModel, tags=["commands"])
    async def reset() -> Any:
        """Forget the filter state (uninitialised at the current frame)."""
        return await command(Reset())

    @router.post("/api/step", response_model=StateModel, tags=["commands"])
    async def step() -> Any:
        """Process the next frame."""
        return await command(StepForward())

    @router.post("/api/step_back", response_model=StateModel, tags=["commands"])
    async def step_back() -> Any:
        """Return to the exact filter state at the previous frame."""
        return await command(StepBack())

    @router.post("/api/seek", response_model=StateModel, tags=["commands"],
              responses={202: {"description": "still seeking; the state so far (see progress)"}})
    async def seek(body: SeekRequest) -> Any:
        """Go to a frame (index or seconds since the first frame); 202 while a long forward seek runs."""
        return await command(Seek(frame=body.frame, time_s=body.time_s))

    @router.post("/api/play", response_model=StateModel, tags=["commands"])
    async def play() -> Any:
        """Play from the current frame at the log's rate × speed."""
        return await command(Play())

    @router.post("/api/pause", response_model=StateModel, tags=["commands"])
    async def pause() -> Any:
        """Stop playing (or seeking)."""
        return await command(Pause())

    @router.post("/api/speed", response_model=StateModel, tags=["commands"])
    async def speed(body: SpeedRequest) -> Any:
        """Set the playback speed factor."""
        return await command(SetSpeed(body.factor))

    @router.post("/api/rerun", response_model=StateModel, tags=["commands"])
    async def rerun() -> Any:
        """Process the current frame again from the state before it, with the current parameters."""
        return await command(Rerun())

    @router.get("/api/logs", response_model=LogsModel, tags=["logs"])
    def logs() -> dict[str, Any]:
        """The recordings under the data root."""
        root = session.data_root
        return {"data_root": None if root is None else str(root), "current": session.snapshot().log_path,
                "logs": session.list_logs()}

    @router.post("/api/log", response_model=StateModel, tags=["logs"])
    async def load_log(body: LogRequest) -> Any:
        """Open another log of the same map (under the data root); the filter starts uninitialised."""
        return await command(LoadLog(body.path))


    @router.post("/api/live/reset", response_model=StateModel, tags=["live"],
              responses={409: {"description": "not a live console"}})
    async def reset_live_source() -> Any:
        """Forget the robot's streams and the live frames (after it restarted its clock or odometry)."""
        return await command(ResetLiveSource())

    return router
