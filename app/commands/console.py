"""`bevpf console`: the operator's web console (`app.console`): map view, panels, controls, REST API."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

NAME = "console"
HELP = "Start the web console: localize a log interactively in the browser (default: the built-in demo)."

EPILOG = """\
With no --log it opens the built-in demo: the demo world (preset demo, seed 0; its map and the
unseen-test route route_06, generated on the first start into $BEVPF_CACHE/worlds/demo, default
~/.cache/bevpf/worlds/demo) and models/lite_demo.pt with filter.tau_s=0.05 (its learned temperature).

One URL for everything: the page at /, the REST API under /api (OpenAPI docs at /docs), the map view
(viser, listening on 127.0.0.1 only) proxied under /viser/.

Live (--live, no --log): a robot streams to ws://HOST:PORT/api/ingest (app/ros2_bridge.py, or any log
with `bevpf replay`); the filter follows the stream once initialised. Without --map it uses the demo
world's map and the shipped checkpoint. See docs/live.md.

Security (docs/console_security.md): the console binds 127.0.0.1 by default; there, without a token,
anyone on this machine may control it. Any other --host needs an operator token: --token-file F, else
$BEVPF_TOKEN, else one is generated and printed once. Control (POST/PUT, the ingest websocket) needs
it (Authorization: Bearer TOKEN; the browser: open /login?token=TOKEN once); everyone else watches.
--private: nothing without the token.

Journal (--journal DIR; the demo's default: $BEVPF_CACHE/journal/demo): the trajectory CSV and a
JSON-lines journal of commands, events and filter operations, flushed per line; a console started
on a folder holding a journal resumes from it (replaying its operations: the same estimates).

Config: configs/filter/<--filter>.yaml, configs/map/default.yaml, the source config (--source), then
--set overrides (section.key=VALUE, YAML values). --map defaults to the map named in the log's sidecar.
Other logs of the same map can be opened from the page or with POST /api/log: those under --data-root
(default: the folder holding --log).

Examples:
  bevpf console                                   # the demo at http://127.0.0.1:8080
  bevpf console --log runs/td06.bag --map ortho.tif --model models/lite_demo.pt --set filter.tau_s=0.05
  bevpf console --host 0.0.0.0 --port 9000 --log worlds/demo/bags/route_06 --model models/lite_demo.pt
  bevpf console --live                            # then: bevpf replay --log ... --url ws://127.0.0.1:8080/api/ingest
  BEVPF_TOKEN=... bevpf console --live --host 0.0.0.0 --map ortho.tif --model models/lite_demo.pt --private
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: %(default)s)")
    parser.add_argument("--port", type=int, default=8080, help="port to listen on (default: %(default)s)")
    parser.add_argument("--log", type=Path, default=None, metavar="L",
                        help="the recording (ROS bag or dataset folder); default: the built-in demo")
    parser.add_argument("--map", type=Path, default=None, metavar="M",
                        help="orthophoto GeoTIFF (default: the map named in the log's sidecar)")
    parser.add_argument("--model", type=Path, default=None, metavar="CKPT",
                        help="network checkpoint (default with the demo: models/lite_demo.pt; required with --log)")
    parser.add_argument("--source", default="default", metavar="CFG",
                        help="source config: a name in configs/sources/ or a YAML file (default: %(default)s)")
    parser.add_argument("--filter", default="default", metavar="CFG",
                        help="filter config: a name in configs/filter/ or a YAML file, e.g. one exported from "
                             "the console (default: %(default)s)")
    parser.add_argument("--data-root", type=Path, default=None, metavar="DIR",
                        help="logs the console may open (default: the folder holding --log)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. filter.num_particles=512 (repeatable)")
    parser.add_argument("--method", choices=("bevpf", "retrieval"), default="bevpf",
                        help="observation model (default: %(default)s)")
    parser.add_argument("--device", default="cpu", metavar="cpu|cuda|cuda:N|auto",
                        help="device; auto: cuda where available, else cpu (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the filter's random generator (default: 0)")
    parser.add_argument("--threads", type=int, default=None, metavar="N", help="torch CPU threads (default: torch's)")
    parser.add_argument("--aerial-cache", choices=("reuse", "per_frame"), default="reuse",
                        help="reuse aerial features while the particles stay in the crop (default: %(default)s)")
    parser.add_argument("--live", action="store_true",
                        help="run on a live source streamed to /api/ingest instead of a log")
    parser.add_argument("--token-file", type=Path, default=None, metavar="F",
                        help="file holding the operator token (default: $BEVPF_TOKEN, else generated when needed)")
    parser.add_argument("--private", action="store_true",
                        help="nothing (page, API, stream, map view) without the operator token")
    parser.add_argument("--journal", type=Path, default=None, metavar="DIR",
                        help="write the journal and trajectory there and resume from a journal found there "
                             "(default with the demo: $BEVPF_CACHE/journal/demo[-live])")
    parser.add_argument("--no-journal", action="store_true", help="write no journal (also for the demo)")
    parser.set_defaults(func=run)


def resolve_config(log: Path | None, map_path: Path | None, source: str, filter_name: str, overrides: list[str]):
    """The `BevpfConfig` of the command line (see the epilog)."""
    from app.commands.run import INFERENCE_MODEL_KEYS, default_map
    from app.paths import config_dir, config_file
    from bevpf_core.config import BevpfConfig, ConfigError, FilterConfig, MapConfig, SourceConfig, apply_overrides
    from bevpf_core.config.loader import load_section

    sections = {}
    for section, name, schema in (("sources", source, SourceConfig), ("filter", filter_name, FilterConfig)):
        path = config_file(section, name)
        if not path.is_file():
            known = sorted(p.stem for p in (config_dir() / section).glob("*.yaml"))
            flag = "--source" if section == "sources" else "--filter"
            raise ConfigError(f"{flag} {name!r}: not found ({path}); known: {', '.join(known) or 'none'}")
        sections[section] = load_section(path, schema)
    config = BevpfConfig(filter=sections["filter"], map=load_section(config_file("map"), MapConfig),
                         source=sections["sources"])
    for item in overrides:
        key = item.partition("=")[0].strip()
        if key.startswith("model.") and key.removeprefix("model.") not in INFERENCE_MODEL_KEYS:
            raise ConfigError(f"--set {item!r}: the architecture comes from the checkpoint; only "
                              + ", ".join(f"model.{k}" for k in INFERENCE_MODEL_KEYS) + " may be set")
    if map_path is None and not any(o.strip().startswith("map.path=") for o in overrides):
        if log is None:
            raise ValueError("--map is required with --live (or leave out --map, --model and --log for the demo)")
        map_path = default_map(log)
    if map_path is not None:
        if not Path(map_path).is_file():
            raise FileNotFoundError(f"--map {map_path}: no such orthophoto")
        config = config.model_copy(update={"map": config.map.model_copy(update={"path": Path(map_path)})})
    return apply_overrides(config, overrides)


def run(args: argparse.Namespace) -> int:
    from app.commands.run import parse_device

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("bevpf.console").setLevel(logging.INFO)
    if not 0 < args.port < 65536:
        raise ValueError(f"--port {args.port}: expected 1 … 65535")
    if args.live and args.log is not None:
        raise ValueError("--live takes no --log: the robot streams to /api/ingest")
    if args.journal is not None and args.no_journal:
        raise ValueError("--journal and --no-journal exclude each other")
    from app.console.auth import resolve_token, token_file_is_shared

    token, token_source = resolve_token(args.host, token_file=args.token_file, private=args.private)
    if args.device == "auto":
        import torch

        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    device = parse_device(args.device)
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be ≥ 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    overrides = list(args.overrides)
    if args.log is None and args.map is not None and not args.live:
        raise ValueError("--map needs --log or --live (the demo brings its own map)")
    demo = args.log is None and args.map is None  # the demo world (with the shipped checkpoint unless --model)
    journal = args.journal
    if demo:
        from app.console.demo import DEMO_LOG, DEMO_OVERRIDES, demo_journal_dir, demo_model_path, ensure_demo_world

        world = ensure_demo_world()
        log = None if args.live else world / "bags" / DEMO_LOG
        map_path = world / "aerial.tif" if args.live else None
        if args.model is None:
            args.model = demo_model_path()
            overrides = [*DEMO_OVERRIDES, *overrides]
        if journal is None and not args.no_journal:
            journal = demo_journal_dir(live=args.live)
    else:
        log, map_path = args.log, args.map
        if log is not None and not log.exists():
            raise FileNotFoundError(f"--log {log}: no such recording")
        if args.model is None:
            raise ValueError(f"--model is required with {'--live' if args.live else '--log'} "
                             "(the console runs the learned particle filter)")
    if not args.model.is_file():
        raise FileNotFoundError(f"--model {args.model}: no such checkpoint")
    data_root = None
    if log is not None:
        data_root = args.data_root if args.data_root is not None else log.resolve().parent
        if not data_root.is_dir():
            raise FileNotFoundError(f"--data-root {data_root}: no such folder")
    config = resolve_config(log, map_path, args.source, args.filter, overrides)

    from app.console.auth import AccessPolicy
    from app.console.server import serve
    from app.console.session import ConsoleSession

    if args.token_file is not None and token_file_is_shared(args.token_file):
        print(f"bevpf console: warning: --token-file {args.token_file} is readable by other users "
              f"(chmod 600 {args.token_file})", file=sys.stderr)
    policy = AccessPolicy(token=token, private=args.private)
    print(f"bevpf console: loading {args.model.name} and {'the live source' if args.live else log} …", flush=True)
    kwargs = dict(method=args.method, device=device, seed=args.seed, aerial_cache=args.aerial_cache,
                  data_root=data_root, live=args.live, journal_dir=journal)
    try:
        session = ConsoleSession.open(config, log, args.model, **kwargs)
    except ValueError as exc:
        if not (demo and args.journal is None and journal is not None and str(exc).startswith("--journal")):
            raise
        # The demo's own journal was written by another set-up (a moved checkpoint, another seed): keep it aside.
        import time

        aside = journal.with_name(f"{journal.name}.{time.strftime('%Y%m%d-%H%M%S')}")
        journal.rename(aside)
        print(f"bevpf console: {exc}\nbevpf console: the demo's journal was moved to {aside}; starting fresh",
              file=sys.stderr)
        session = ConsoleSession.open(config, log, args.model, **kwargs)
    if journal is not None:
        print(f"bevpf console: journal {journal} (trajectory.csv, journal.jsonl)", flush=True)
    if token_source == "generated":
        print(f"bevpf console: operator token (printed once): {token}", flush=True)
    if token is not None:
        shown = "127.0.0.1" if args.host in ("0.0.0.0", "::", "") else args.host
        print(f"bevpf console: control needs the token ({'from ' + token_source if token_source != 'generated' else 'above'}); "
              f"in a browser open http://{shown}:{args.port}/login?token=<token> once"
              + ("; private: watchers need it too" if args.private else ""), flush=True)
    serve(session, host=args.host, port=args.port, policy=policy)
    return 0
