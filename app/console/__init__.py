"""The localization console: a session runtime that owns the filter, a FastAPI app, a viser map view.

- `app.console.session`: `ConsoleSession` (one worker thread owns the `RunStepper`, the filter and its
  tensors; everything else sends it `app.console.commands` and reads immutable
  `app.console.snapshot.SessionSnapshot`s); its parts are the `session_*` modules.
- `app.console.api`: `create_app(session, ...)`, assembling the routers of `app.console.routes`, the
  state websocket, the static page and the proxy to the viser server (`app.console.viser_proxy`);
  `app.console.api_models`: the JSON; `app.console.user_text`: the one check of user text.
- `app.console.server`: `serve(...)` / `start_console(...)`, which wire viser, the map scene, the
  session and uvicorn together.
- `app.console.demo`: the built-in demo (world generated once into a cache, shipped checkpoint).
- `app.console.scene`, `app.console.panels`: the viser map view (per-client layers, rate caps, lag
  probe) and the panel images (RGB, depth, C, G/F PCA, likelihood).
- `app.console.auth`: the operator token, watch-only and private modes, request limits.
- `app.console.journal`: the session journal and trajectory written as it runs; resume on restart.
- `app.console.ingest`: the robot's live ingest websocket; `app.console.bandwidth`: per-client
  latest-wins senders and the link monitor (the measurement harness is `app.console_probe`).

Nothing is imported here: `bevpf --help` stays fast and the console's dependencies load on use.
"""
