"""`bevpf console`: the operator's web console (`app.console`): map view, panels, controls, REST API."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from app.commands.method_settings import add_method_config_argument, apply_method_settings

if TYPE_CHECKING:
    from bevpf_core.config import SourceConfig

NAME = "console"
HELP = "Start the web console: localize a log interactively in the browser (default: the built-in demo)."

EPILOG = """\
With no --log and no --dataset it opens the built-in demo: the demo world (preset demo, seed 0; its
map and the unseen-test route route_06, generated on the first start into $BEVPF_CACHE/worlds/demo,
default ~/.cache/bevpf/worlds/demo) and models/lite_demo.pt.

On a dataset (--dataset dataset.yaml, docs/datasets.md): --log names the recording to open first
(default: the first unseen_test recording, else the first); its map and source config come from the
dataset, and the page's log list holds the dataset's other recordings on that map.

--model defaults to models/lite_demo.pt on the demo and on synthetic worlds (bevpf world generate),
and to models/lite_real.pt (trained on real orthophotos, models/lite_real.md) on any other map. The filter starts from the checkpoint's own
settings (its learned tau_s) unless --filter names a config.

One URL for everything: the page at /, the REST API under /api (OpenAPI docs at /docs), the map view
(viser, listening on 127.0.0.1 only) proxied under /viser/.

Live (--live, no --log): a robot streams to ws://HOST:PORT/api/ingest (app/ros2_bridge.py, python -m
app.dds_bridge without ROS, or any log with `bevpf replay`); the filter follows the stream once
initialised. Without --map it uses the demo
world's map and the shipped checkpoint. See docs/live.md.

Security (docs/console_security.md): the console binds 127.0.0.1 by default; there, without a token,
anyone on this machine may control it. Any other --host needs an operator token: --token-file F, else
$BEVPF_TOKEN, else one is generated and printed once. Control (POST/PUT, the ingest websocket) needs
it (Authorization: Bearer TOKEN; the browser: open /login?token=TOKEN once); everyone else watches.
--private: nothing without the token.

Resource bounds (docs/console_security.md): at most --max-map-views map views (32) and
--max-stream-clients state streams (64) at once (or --set server.max_map_views=N); the next is closed
with 1013 "try again later".

Journal (--journal DIR; the demo's default: $BEVPF_CACHE/journal/demo): the trajectory CSV and a
JSON-lines journal of commands, events and filter operations, flushed per line; a console started
on a folder holding a journal resumes from it (replaying its operations: the same estimates).

Config: the checkpoint's filter settings over configs/filter/default.yaml (or --filter), configs/map/default.yaml,
the source config (--source, or the dataset's), then --set overrides (section.key=VALUE, YAML values);
the method's own settings (configs/methods/default.yaml or --method-config, as bevpf run) under --set.
--map defaults to the map named in the log's sidecar. Other logs of the same map can be opened from
the page or with POST /api/log: those under --data-root (default: the folder holding --log, or the
dataset's folder).

Examples:
  bevpf console                                   # the demo at http://127.0.0.1:8080
  bevpf console --dataset my_farm/dataset.yaml --log run3   # a recording of a dataset, models/lite_real.pt
  bevpf console --log runs/td06.bag --map ortho.tif --model models/lite_demo.pt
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
                        help="the recording (ROS bag or dataset folder), or with --dataset a recording's name; "
                             "default: the built-in demo")
    parser.add_argument("--dataset", type=Path, default=None, metavar="DATASET",
                        help="a dataset.yaml (or its folder): open its recordings with their maps and source configs")
    parser.add_argument("--map", type=Path, default=None, metavar="M",
                        help="orthophoto GeoTIFF (default: the map named in the log's sidecar)")
    parser.add_argument("--model", type=Path, default=None, metavar="CKPT",
                        help="network checkpoint (default: models/lite_demo.pt on the demo, models/lite_real.pt elsewhere)")
    parser.add_argument("--source", default="default", metavar="CFG",
                        help="source config: a name in configs/sources/ or a YAML file (default: %(default)s)")
    parser.add_argument("--filter", default=None, metavar="CFG",
                        help="filter config: a name in configs/filter/ or a YAML file, e.g. one exported from "
                             "the console (default: the paper's defaults with the checkpoint's own settings)")
    parser.add_argument("--data-root", type=Path, default=None, metavar="DIR",
                        help="logs the console may open (default: the folder holding --log)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. filter.num_particles=512 (repeatable)")
    parser.add_argument("--method", choices=("bevpf", "retrieval"), default="bevpf",
                        help="observation model (default: %(default)s)")
    add_method_config_argument(parser)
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
    parser.add_argument("--max-map-views", type=int, default=None, metavar="N",
                        help="map views served at once; the next is closed with 1013 until one leaves "
                             "(default: server.max_map_views, 32)")
    parser.add_argument("--max-stream-clients", type=int, default=None, metavar="N",
                        help="state streams (/api/stream) served at once; the next is closed with 1013 "
                             "(default: server.max_stream_clients, 64)")
    parser.set_defaults(func=run)


def resolve_config(
    log: Path | None,
    map_path: Path | None,
    source: str | SourceConfig,
    filter_name: str | None,
    overrides: list[str],
    model_path: Path | None = None,
):
    """The `BevpfConfig` of the command line (see the epilog)."""
    from app.commands.run import default_map, resolve_filter
    from app.paths import config_dir, config_file
    from bevpf_core.config import BevpfConfig, ConfigError, MapConfig, SourceConfig, apply_overrides
    from bevpf_core.config.loader import load_section
    from bevpf_core.localization.runner import check_model_overrides

    if isinstance(source, SourceConfig):
        source_config = source
    else:
        path = config_file("sources", source)
        if not path.is_file():
            known = sorted(p.stem for p in (config_dir() / "sources").glob("*.yaml"))
            raise ConfigError(f"--source {source!r}: not found ({path}); known: {', '.join(known) or 'none'}")
        source_config = load_section(path, SourceConfig)
    config = BevpfConfig(filter=resolve_filter(filter_name, model_path), map=load_section(config_file("map"), MapConfig),
                         source=source_config)
    check_model_overrides(overrides)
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
    if args.dataset is not None and (args.live or args.map is not None or args.source != "default"):
        raise ValueError("--dataset brings its recordings' maps and source configs: it takes no --map, "
                         "--source or --live")
    if args.dataset is not None:
        from app.commands.eval import reject_source_overrides

        reject_source_overrides(args.overrides)
    if args.log is None and args.map is not None and not args.live:
        raise ValueError("--map needs --log or --live (the demo brings its own map)")
    from app.console.demo import demo_model_path
    from app.models import default_model

    demo = args.log is None and args.map is None and args.dataset is None  # the built-in demo world
    journal = args.journal
    dataset = None
    source = args.source
    if demo:
        from app.console.demo import DEMO_LOG, demo_journal_dir, ensure_demo_world

        world = ensure_demo_world()
        log = None if args.live else world / "bags" / DEMO_LOG
        map_path = world / "aerial.tif" if args.live else None
        if args.model is None:
            args.model = demo_model_path()
        if journal is None and not args.no_journal:
            journal = demo_journal_dir(live=args.live)
    elif args.dataset is not None:
        from app.paths import config_dir
        from bevpf_core.data.dataset import load_dataset

        dataset = load_dataset(args.dataset)
        recordings = dataset.recordings
        if args.log is not None:
            rec = dataset.recording(str(args.log))
        else:
            rec = next((r for r in recordings if r.split == "unseen_test"), recordings[0])
        log, map_path = dataset.recording_path(rec).resolve(), dataset.map_path(rec.map).resolve()
        source = dataset.source_config(rec, config_dir() / "sources")
        if args.model is None:
            args.model = default_model(dataset=args.dataset)
    else:
        log, map_path = args.log, args.map
        if log is not None and not log.exists():
            raise FileNotFoundError(f"--log {log}: no such recording")
        if args.model is None:
            args.model = default_model(log=log) if log is not None else default_model()
    if not args.model.is_file():
        raise FileNotFoundError(f"--model {args.model}: no such checkpoint")
    data_root = None
    if log is not None:
        default_root = dataset.root if dataset is not None else log.resolve().parent
        data_root = args.data_root if args.data_root is not None else default_root
        if not data_root.is_dir():
            raise FileNotFoundError(f"--data-root {data_root}: no such folder")
    config = resolve_config(log, map_path, source, args.filter, overrides, args.model)
    config, applied = apply_method_settings(config, args.method, args.method_config, overrides)
    if applied:
        print(f"bevpf console: {applied}")
    max_map_views = config.server.max_map_views if args.max_map_views is None else args.max_map_views
    max_stream_clients = config.server.max_stream_clients if args.max_stream_clients is None \
        else args.max_stream_clients
    for flag, value in (("--max-map-views", max_map_views), ("--max-stream-clients", max_stream_clients)):
        if value < 1:
            raise ValueError(f"{flag} must be ≥ 1, got {value}")

    from app.console.auth import AccessPolicy
    from app.console.server import serve
    from app.console.session import ConsoleSession

    if args.token_file is not None and token_file_is_shared(args.token_file):
        print(f"bevpf console: warning: --token-file {args.token_file} is readable by other users "
              f"(chmod 600 {args.token_file})", file=sys.stderr)
    policy = AccessPolicy(token=token, private=args.private)
    print(f"bevpf console: loading {args.model.name} and {'the live source' if args.live else log} …", flush=True)
    from app.paths import config_dir

    kwargs = dict(method=args.method, device=device, seed=args.seed, aerial_cache=args.aerial_cache,
                  data_root=data_root, live=args.live, journal_dir=journal, dataset=dataset,
                  sources_dir=config_dir() / "sources")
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
    serve(session, host=args.host, port=args.port, policy=policy, max_map_views=max_map_views,
          max_stream_clients=max_stream_clients)
    return 0
