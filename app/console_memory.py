"""`python -m app.console_memory`: where the demo console's memory goes, stage by stage, and whether it comes back.

The demo console (the demo world's route_06, `models/lite_demo.pt`, one torch thread, no journal) is
started in a child process (``python -m app.console_memory --child``) that builds it one stage at a
time — the bare interpreter; torch imported; viser, FastAPI and uvicorn; the console's modules; the network;
the session (the map, the log, the observation model); the console (viser, the map scene and its base
layer, uvicorn) — and waits on its stdin after each, so that the parent reads the child's
``/proc/<pid>/smaps`` between stages. Then the parent drives the running console from outside, as its
clients do: it plays `frames` frames (a seek: the kept states), connects 1, 8 and 32 map views (raw
viser clients through the ``/viser`` proxy, `app.console_probe.ViserReader`: each answers the lag
probes like a browser but never moves its camera, so it shows the fitted whole map, the base layer,
and loads no finer tiles) together with as many state-stream clients
(`StateStreamReader`), steps a few frames so that each gets updates, disconnects them, and adds
`marks` marks (each also an event). At each stage it records:

- **RSS** (resident set), **PSS** (proportional: shared pages split between the processes that map
  them) and **USS** (private pages only: what ending the process frees), from ``smaps``;
- the resident set split into *torch's libraries* (file-backed mappings under ``torch/``), *other
  libraries* (every other file-backed mapping: Python, NumPy, GDAL, ...) and *anonymous* memory (the
  heaps: Python objects, NumPy arrays, torch tensors and its allocator);
- what the console itself says it holds (the child answers ``facts``): network weights, kept states
  (`history_nbytes`), the map's decoded-block cache, global localisation's feature tiles, the map
  views and their tile nodes, the stream senders, events and marks;
- the peak resident set (VmHWM).

The console is started with `max_map_views` / `max_stream_clients` of at least the most clients
measured. ``--out FILE`` writes the command line, the machine's load and the tables there (Markdown;
docs/results/bench/console_memory.md explains them).

Convention:
    MiB = 2^20 bytes. Figures are of one process on a shared machine: other work there changes
    timings, not these sizes (the file-backed pages of libraries may be shared with other processes:
    PSS says how much).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["MemoryStage", "format_memory_table", "main", "read_memory", "run_console_memory"]

_MIB = 2**20


@dataclass
class MemoryStage:
    """The console's memory at one stage (MiB), and what it says it holds then.

    Attributes:
        name: the stage. rss, pss, uss: resident, proportional and private set. torch_libs, other_libs,
        anon: the resident set by mapping (see the module docstring). peak_rss: VmHWM so far.
        facts: the console's own counts and sizes (`_facts`), empty before it runs.
    """

    name: str
    rss: float
    pss: float
    uss: float
    torch_libs: float
    other_libs: float
    anon: float
    peak_rss: float
    facts: dict[str, Any] = field(default_factory=dict)


def read_memory(pid: int, name: str) -> MemoryStage:
    """The memory of process `pid` now, from ``/proc/<pid>/smaps`` and ``status``.

    Raises:
        OSError: no such process (or not readable).
    """
    totals = dict.fromkeys(("rss", "pss", "uss", "torch_libs", "other_libs", "anon"), 0)
    path = ""
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        head, _, rest = line.partition(" ")
        if "-" in head and not head.endswith(":"):  # a mapping's header: address perms offset dev inode [path]
            parts = line.split(None, 5)
            path = parts[5] if len(parts) == 6 else ""
            continue
        if head == "Rss:":
            kib = int(rest.split()[0])
            totals["rss"] += kib
            if path.startswith("/") and "/torch/" in path:
                totals["torch_libs"] += kib
            elif path.startswith("/"):
                totals["other_libs"] += kib
            else:
                totals["anon"] += kib
        elif head == "Pss:":
            totals["pss"] += int(rest.split()[0])
        elif head in ("Private_Clean:", "Private_Dirty:"):
            totals["uss"] += int(rest.split()[0])
    peak = 0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            peak = int(line.split()[1])
    return MemoryStage(name=name, peak_rss=peak / 1024, **{k: v / 1024 for k, v in totals.items()})


# ------------------------------------------------------------------------------------------------ the child


def _facts(session: Any, net: Any, console: Any) -> dict[str, Any]:
    """What the console holds, as it says it (sizes in MiB)."""
    facts: dict[str, Any] = {"network_weights_mib": sum(t.numel() * t.element_size()
                                                        for t in [*net.parameters(), *net.buffers()]) / _MIB}
    if session is None:
        return facts
    facts.update(kept_states=len(session._kept), kept_states_mib=session.history_nbytes() / _MIB,
                 map_block_cache_mib=session.geomap._blocks.nbytes / _MIB,
                 events=len(session.snapshot().events), marks=len(session._marks))
    if session._map_tiles is not None:
        facts["global_feature_tiles_mib"] = session._map_tiles.nbytes / _MIB
    if console is not None:
        scene, ctx = console.scene, console.app.state.context
        views = scene.views
        facts.update(map_views=len(views), tile_nodes=sum(len(scene.orthophoto.tiles(i)) for i in views),
                     viser_clients=len(console.viser_server.get_clients()), stream_senders=len(ctx.hub.senders))
    return facts


def _child(port: int) -> None:
    """Build the demo console stage by stage (see the module docstring); the protocol on stdin / stdout is
    ``STAGE <name><tab><facts JSON>`` then one line in, until ``quit``."""

    def stage(name: str, facts: dict[str, Any]) -> str:
        print(f"STAGE {name}\t{json.dumps(facts)}", flush=True)
        return sys.stdin.readline().strip()

    stage("interpreter", {})
    import torch  # (measured: the imports, one stage each)

    stage("import torch", {})
    import fastapi  # noqa: F401
    import uvicorn  # noqa: F401
    import viser  # noqa: F401

    stage("import viser, fastapi, uvicorn", {})
    import app.console.api
    import app.console.scene  # noqa: F401
    from app.commands.console import resolve_config
    from app.console.demo import DEMO_LOG, demo_model_path, ensure_demo_world
    from app.console.server import start_console
    from app.console.session import ConsoleSession
    from bevpf_core.localization.runner import load_network

    torch.set_num_threads(1)
    stage("import the console", {})
    world, model = ensure_demo_world(progress=False), demo_model_path()
    log = world / "bags" / DEMO_LOG
    config = resolve_config(log, None, "default", None, [], model)
    net, config = load_network(model, config, "cpu")
    stage("network", _facts(None, net, None))
    session = ConsoleSession(config, log, net=net, model_path=model, data_root=log.parent)
    stage("session", _facts(session, net, None))
    limit = int(os.environ.get("BEVPF_MEMORY_CLIENTS", "32"))
    console = start_console(session, host="127.0.0.1", port=port, max_map_views=limit, max_stream_clients=limit)
    command = stage("console", {**_facts(session, net, console), "url": console.url})
    try:
        while command == "facts":
            command = stage("facts", _facts(session, net, console))
    finally:
        console.stop()
        session.close()


# ------------------------------------------------------------------------------------------------ the parent


class _Child:
    """The child process and its stage protocol."""

    def __init__(self, port: int, clients: int) -> None:
        env = {**os.environ, "BEVPF_MEMORY_CLIENTS": str(clients)}
        self.process = subprocess.Popen([sys.executable, "-m", "app.console_memory", "--child", "--port", str(port)],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)

    def stage(self) -> tuple[str, dict[str, Any]]:
        """The next ``STAGE`` line (the child stops there until `reply`)."""
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.startswith("STAGE "):
                name, _, facts = line.rstrip("\n").removeprefix("STAGE ").partition("\t")
                return name, json.loads(facts)
        raise RuntimeError(f"the console's child process ended ({self.process.wait()}) before its next stage")

    def reply(self, text: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(text + "\n")
        self.process.stdin.flush()

    def facts(self) -> dict[str, Any]:
        self.reply("facts")
        return self.stage()[1]

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self.reply("quit")
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _clients(url: str, count: int) -> Iterator[list[Any]]:
    """`count` map views and `count` state streams, connected (and closed on exit)."""
    from app.console_probe import StateStreamReader, ViserReader

    readers: list[Any] = []
    try:
        for _ in range(count):
            readers.append(ViserReader(url).start())
            readers.append(StateStreamReader(url).start())
        yield readers
    finally:
        for reader in readers:
            reader.stop()


def _wait(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.2)


def run_console_memory(*, frames: int = 300, clients: Sequence[int] = (1, 8, 32), marks: int = 2000,
                       settle_s: float = 5.0, say: Any = print) -> list[MemoryStage]:
    """Measure the demo console stage by stage (see the module docstring)."""
    import httpx

    port = _free_port()
    child = _Child(port, max(clients))
    rows: list[MemoryStage] = []
    try:
        for expected in ("interpreter", "import torch", "import viser, fastapi, uvicorn", "import the console",
                         "network", "session", "console"):
            name, facts = child.stage()
            if name != expected:
                raise RuntimeError(f"the console's child process reported stage {name!r}, expected {expected!r}")
            rows.append(read_memory(child.process.pid, name))
            rows[-1].facts = facts
            say(f"{name}: RSS {rows[-1].rss:.0f} MiB")
            url = facts.get("url")
            if name != "console":
                child.reply("next")
        http = httpx.Client(base_url=url, timeout=120.0)

        def measure(name: str) -> None:
            time.sleep(settle_s)
            facts = child.facts()
            rows.append(read_memory(child.process.pid, name))
            rows[-1].facts = facts
            say(f"{name}: RSS {rows[-1].rss:.0f} MiB")

        state = http.get("/api/state").raise_for_status().json()
        http.post("/api/init", json=state["gt"]).raise_for_status()
        http.post("/api/seek", json={"frame": frames}).raise_for_status()
        _wait(lambda: http.get("/api/state").json()["cursor_frame"] >= frames, 1800, f"the seek to frame {frames}")
        measure(f"{frames} frames played")
        for count in clients:
            with _clients(url, count):
                for _ in range(3):
                    http.post("/api/step").raise_for_status()
                measure(f"{count} map views + {count} streams")
            measure(f"after the {count} + {count} left")
        for k in range(marks):
            http.post("/api/marks", json={"text": f"mark {k} " + "x" * 180, "frame": k % frames})
        measure(f"{marks} marks (events)")
        http.close()
    finally:
        child.close()
    return rows


def format_memory_table(rows: Sequence[MemoryStage]) -> str:
    """The stages as a Markdown table (MiB), then the console's own figures per stage."""
    lines = ["| stage | RSS | PSS | USS | torch libs | other libs | anonymous | peak RSS |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r.name} | {r.rss:.0f} | {r.pss:.0f} | {r.uss:.0f} | {r.torch_libs:.0f} | "
                     f"{r.other_libs:.0f} | {r.anon:.0f} | {r.peak_rss:.0f} |")
    keys = ["network_weights_mib", "kept_states", "kept_states_mib", "map_block_cache_mib", "global_feature_tiles_mib",
            "map_views", "tile_nodes", "viser_clients", "stream_senders", "events", "marks"]
    lines += ["", "| stage | " + " | ".join(k.removesuffix("_mib") + (" (MiB)" if k.endswith("_mib") else "")
                                          for k in keys) + " |", "|---|" + "---:|" * len(keys)]
    for r in rows:
        cells = [r.facts.get(k) for k in keys]
        lines.append(f"| {r.name} | " + " | ".join("" if c is None else (f"{c:.1f}" if isinstance(c, float) else str(c))
                                                  for c in cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m app.console_memory", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="frames to play before the clients (default: 300)")
    parser.add_argument("--clients", default="1,8,32", help="map views (and as many streams) per stage (default: 1,8,32)")
    parser.add_argument("--marks", type=int, default=2000, help="marks added at the end (default: 2000)")
    parser.add_argument("--settle-s", type=float, default=5.0, help="wait before each reading (default: 5)")
    parser.add_argument("--out", type=Path, default=None, metavar="FILE", help="write the tables there (Markdown)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        _child(args.port)
        return 0
    clients = [int(c) for c in args.clients.split(",") if c.strip()]
    if not clients or min(clients) < 1 or args.frames < 1 or args.marks < 0:
        parser.error("--clients needs counts ≥ 1, --frames ≥ 1, --marks ≥ 0")
    load_before = os.getloadavg()
    rows = run_console_memory(frames=args.frames, clients=clients, marks=args.marks, settle_s=args.settle_s)
    load_after = os.getloadavg()
    table = format_memory_table(rows)
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        command = "python -m app.console_memory " + shlex.join(sys.argv[1:] if argv is None else list(argv))
        header = (f"Command: `{command}`; {os.cpu_count()} CPU cores, load average {load_before[0]:.2f} before, "
                  f"{load_after[0]:.2f} after (1 min).")
        args.out.write_text(f"{header}\n\n{table}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
