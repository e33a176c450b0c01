"""The part of `ConsoleSession` that lists recordings and switches between them.
"""

from __future__ import annotations

from concurrent.futures import Future
from pathlib import Path
from typing import Any

from app.console.commands import (
    CommandError,
    InvalidCommand,
    LoadLog,
)
from bevpf_core.data.frame import Log


class LogSwitching:
    """Listing and opening logs (`list_logs`, `LoadLog`); a part of `ConsoleSession`."""

    def list_logs(self, max_entries: int = 500) -> list[dict[str, Any]]:
        """The recordings below the data root (empty without one), for `LoadLog`.

        A recording is a ROS 2 bag folder (with `metadata.yaml`), a `.bag` / `.mcap` file, or for the
        TartanDrive source kinds a folder of that layout. Each entry: `path` (relative to the data
        root), `name`, `kind`, `size_bytes`, and the sidecar's `split` / `route` where present.
        Symbolic links that lead outside the data root are not followed (nor listed).
        """
        if self.dataset is not None:
            return self._dataset_logs(max_entries)
        if self.data_root is None or not self.data_root.is_dir():
            return []
        from bevpf_core.data.bag_files import BagError, read_sidecar

        kind = self.config.source.kind
        entries: list[dict[str, Any]] = []
        root = self.data_root

        def inside(path: Path) -> bool:
            try:
                return path.resolve().is_relative_to(root)
            except (OSError, RuntimeError):  # a symlink loop, an unreadable folder
                return False

        def add(path: Path, what: str) -> None:
            size = (sum(p.stat().st_size for p in path.rglob("*") if p.is_file() and inside(p))
                    if path.is_dir() else path.stat().st_size)
            entry: dict[str, Any] = {"path": str(path.relative_to(self.data_root)), "name": path.name, "kind": what,
                                     "size_bytes": int(size)}
            try:
                sidecar = read_sidecar(path) or {}
            except BagError:
                sidecar = {}
            for key in ("split", "route"):
                if key in sidecar:
                    entry[key] = sidecar[key]
            entries.append(entry)

        def walk(folder: Path, depth: int) -> None:
            if depth > 4 or len(entries) >= max_entries:
                return
            try:
                children = sorted(folder.iterdir())
            except OSError:
                return
            for child in children:
                if len(entries) >= max_entries or child.name.startswith(".") or not inside(child):
                    continue
                if child.is_dir():
                    if kind == "rosbag" and (child / "metadata.yaml").is_file():
                        add(child, "ros2 bag")
                    elif kind == "tartandrive_scene" and (child / "odom.csv").is_file():
                        add(child, "tartandrive scene")
                    elif kind == "tartandrive_kitti" and (child / "image_left_color").is_dir():
                        add(child, "tartandrive kitti")
                    else:
                        walk(child, depth + 1)
                elif kind == "rosbag" and child.suffix in (".bag", ".mcap"):
                    add(child, "ros1 bag" if child.suffix == ".bag" else "mcap")

        walk(self.data_root, 0)
        return entries


    def _dataset_logs(self, max_entries: int) -> list[dict[str, Any]]:
        """The dataset's recordings on this console's map (`list_logs`); `path` is the recording's name."""
        return [
            {"path": rec.name, "name": rec.name, "kind": "recording", "size_bytes": size, "split": rec.split,
             "map": rec.map}
            for rec, _, size in list(self._dataset_logs_allowed.values())[:max_entries]
        ]

    def _on_load_log(self, command: LoadLog, future: Future) -> str:
        if self.live:
            raise InvalidCommand("this console runs on a live source: it opens no logs")
        if self.dataset is not None:
            raw = command.path
            if not isinstance(raw, str | Path) or not str(raw) or len(str(raw)) > 4096 or "\x00" in str(raw):
                raise InvalidCommand(f"log must be a recording's name (at most 4096 characters), got {str(raw)[:80]!r}")
            return self._load_dataset_log(str(raw))
        if self.data_root is None:
            raise InvalidCommand("no data root: start the console with --data-root DIR to open other logs")
        raw = command.path
        if not isinstance(raw, str | Path) or not str(raw) or len(str(raw)) > 4096 or "\x00" in str(raw):
            raise InvalidCommand(f"log path must be a non-empty path of at most 4096 characters, got {str(raw)[:80]!r}")

        try:
            path = Path(raw)
            path = (path if path.is_absolute() else self.data_root / path).resolve()
            inside = path.is_relative_to(self.data_root)
            exists = inside and path.exists()
        except (OSError, RuntimeError, ValueError) as exc:  # too long, a symlink loop
            raise InvalidCommand(f"{str(raw)[:200]}: not a usable path ({exc})") from None
        if not inside:
            raise InvalidCommand(f"{raw}: outside the data root {self.data_root}")
        if not exists:
            raise FileNotFoundError(f"{raw}: no such log under the data root {self.data_root}")
        self._switch_log(path)
        self._journal_op("load", log=str(path))
        text = f"opened {path.name} ({len(self._log)} frames)"
        self._add_event(text)
        return text


    def _load_dataset_log(self, name: str) -> str:
        """`LoadLog` on a dataset: a recording of it on this map, by name (or by its path)."""
        by_name = {rec.name: path for path, (rec, _, _) in self._dataset_logs_allowed.items()}
        path = by_name.get(name)
        if path is None:
            try:
                candidate = Path(name).resolve()
            except (OSError, RuntimeError, ValueError):
                candidate = None
            path = candidate if candidate in self._dataset_logs_allowed else None
        if path is None:
            known = ", ".join(by_name) or "none"
            raise InvalidCommand(f"{name[:200]}: not a recording of dataset {self.dataset.name!r} on this map "
                                 f"(its recordings here: {known})")
        self._switch_log(path)
        self._journal_op("load", log=str(path))
        text = f"opened {self._dataset_logs_allowed[path][0].name} ({len(self._log)} frames)"
        self._add_event(text)
        return text


    def _open_log(self, path: Path) -> Log:
        from bevpf_core.data.bag_files import read_sidecar, sidecar_path
        from bevpf_core.data.loginfo import open_log

        if not path.exists():
            raise FileNotFoundError(f"{path}: no such log")
        allowed = self._dataset_logs_allowed.get(path.resolve())
        if allowed is not None:  # a dataset's recording: its own source config, the dataset's map
            log = open_log(path, allowed[1], require_depth=True)
            if len(log) == 0:
                raise InvalidCommand(f"{path}: the log has no frames")
            return log
        if self.config.source.kind == "rosbag":
            sidecar = read_sidecar(path) or {}
            if sidecar.get("map_path"):
                map_path = Path(sidecar["map_path"])
                map_path = map_path if map_path.is_absolute() else sidecar_path(path).parent / map_path
                shown = Path(self.config.map.path)
                if map_path.resolve() != shown.resolve():
                    raise InvalidCommand(
                        f"{path} was recorded on the map {map_path.resolve()}, but this console shows {shown}: "
                        "start a console with that map"
                    )
        log = open_log(path, self.config.source, require_depth=True)
        epsg = log.metadata.get("utm_epsg")
        if epsg is not None and int(epsg) != self.geomap.epsg:
            if hasattr(log, "close"):
                log.close()
            raise InvalidCommand(f"{path} is in EPSG:{epsg} but the map {self.config.map.path} in EPSG:{self.geomap.epsg}")
        if len(log) == 0:
            raise InvalidCommand(f"{path}: the log has no frames")
        return log


    def _switch_log(self, path: Path) -> None:
        """Open another log and start fresh on it (the current one stays open if it cannot be opened)."""
        try:
            log = self._open_log(path)
        except (FileNotFoundError, CommandError):
            raise
        except Exception as exc:  # not a recording the source config can read
            raise InvalidCommand(f"{path}: cannot be opened as a log ({type(exc).__name__}: {exc})") from None
        if hasattr(self._log, "close"):
            self._log.close()
        self._log, self._log_path = log, path
        self._fresh_log_state()
        self._clear_marks()
