"""ROS bag files: their format, their YAML sidecar, an opened `rosbags` reader and its messages.

The lowest layer of the bag reader (`bag_index` scans a bag, `rosbag_reader.BagLog` reads its
frames): what kind of bag a path is, the `<bag>.yaml` sidecar `write_bag` puts beside it, and the
messages of an opened reader, with the library's many errors on damaged data turned into one
`BagError` that names the file (and the topic and time of a message that does not deserialize).

Usage::

    meta = read_sidecar("run1/") or {}                  # run1.yaml beside the bag, None without one
    with open_bag_reader("run1/") as reader:            # ROS 1 .bag, ROS 2 directory, bare .mcap
        for conn, bag_ns, raw in iter_messages(reader, reader.connections, Path("run1/")):
            msg = deserialize_message(reader, raw, conn, bag_ns, Path("run1/"))
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

__all__ = [
    "SIDECAR_VERSION",
    "BagError",
    "BagWarning",
    "bag_format",
    "deserialize_message",
    "iter_messages",
    "open_bag_reader",
    "read_sidecar",
    "sidecar_path",
]

SIDECAR_VERSION = 1  # of the <bag>.yaml sidecar written by write_bag
_NS = 1_000_000_000
# What rosbags raises on a truncated or corrupt bag (beside ValueError, KeyError, IndexError, AssertionError).
_READER_ERRORS = (AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError, EOFError, OSError)


class BagError(ValueError):
    """A bag cannot be used as configured; the message names the file, topic or field at fault."""


class BagWarning(UserWarning):
    """Something in a bag was repaired or ignored (out-of-order stamps, missing optional topics, …)."""


def sidecar_path(bag_path: Path | str) -> Path:
    """The YAML sidecar of a bag: `<bag name>.yaml` beside it (`run1/` → `run1.yaml`, `x.mcap` → `x.mcap.yaml`)."""
    bag_path = Path(bag_path)
    return bag_path.parent / f"{bag_path.name}.yaml"


def read_sidecar(bag_path: Path | str) -> dict[str, Any] | None:
    """The `metadata` mapping stored in a bag's sidecar by `write_bag`, or None without a sidecar.

    Raises:
        BagError: the sidecar exists but is not a bevpf sidecar.
    """
    path = sidecar_path(bag_path)
    if not path.is_file():
        return None
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise BagError(f"{path}: sidecar is not valid YAML: {exc}") from None
    if not isinstance(data, dict) or "bevpf_sidecar_version" not in data or not isinstance(data.get("metadata"), dict):
        raise BagError(f"{path}: not a bevpf bag sidecar (expected keys 'bevpf_sidecar_version' and 'metadata')")
    if data["bevpf_sidecar_version"] > SIDECAR_VERSION:
        raise BagError(
            f"{path}: sidecar version {data['bevpf_sidecar_version']} is newer than this reader ({SIDECAR_VERSION})"
        )
    return dict(data["metadata"])


def bag_format(path: Path | str) -> str:
    """ "ros1", "ros2-mcap" or "ros2-sqlite3" from a bag path (a ROS 2 directory's metadata.yaml decides).

    Raises:
        FileNotFoundError: the path does not exist. BagError: not a bag path.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: bag not found")
    if path.is_dir():
        meta = path / "metadata.yaml"
        if not meta.is_file():
            raise BagError(f"{path}: a directory without metadata.yaml is not a ROS 2 bag")
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            storage = str(info["storage_identifier"])
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise BagError(f"{meta}: not a rosbag2 metadata file ({type(exc).__name__}: {exc})") from None
        return f"ros2-{storage}"
    suffix = path.suffix.lower()
    formats = {".bag": "ros1", ".mcap": "ros2-mcap", ".db3": "ros2-sqlite3"}
    if suffix not in formats:
        raise BagError(f"{path}: unknown bag type {suffix!r}; expected a .bag, .mcap, .db3 file or a ROS 2 directory")
    return formats[suffix]


def _corrupt(path: Path, exc: BaseException) -> BagError:
    return BagError(f"{path}: cannot read bag, it may be truncated or corrupt ({type(exc).__name__}: {exc})")


def open_bag_reader(path: Path | str) -> AnyReader:
    """An opened `rosbags` `AnyReader` over one bag (close it, or use it as a context manager).

    Bags without embedded message definitions are read with the ROS 1 Noetic / ROS 2 Humble types.

    Raises:
        FileNotFoundError: no such path. BagError: not a bag, or unreadable (truncated, corrupt).
    """
    path = Path(path)
    fmt = bag_format(path)
    store = Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE
    try:
        reader = AnyReader([path], default_typestore=get_typestore(store))
        reader.open()
    except FileNotFoundError:
        raise
    except (*_READER_ERRORS, ValueError, KeyError, IndexError, AssertionError) as exc:
        raise _corrupt(path, exc) from exc
    return reader


def iter_messages(
    reader: AnyReader, connections: list, path: Path, *, start: int | None = None, stop: int | None = None
) -> Iterator[tuple[Any, int, bytes]]:
    """`reader.messages(connections, start, stop)`, with the library's errors on damaged data turned into `BagError`.

    Args:
        reader: an opened reader of the bag.
        connections: the reader's connections to read; none: nothing is read.
        path: the bag (for messages).
        start, stop: read the messages received in [start, stop) (bag time, ns); None: from the
            first / to the last.

    Yields:
        (connection, bag receive time in ns, raw message bytes), in receive-time order.

    Raises:
        BagError: the bag is truncated or corrupt.
    """
    if not connections:
        return
    gen = reader.messages(connections=connections, start=start, stop=stop)
    try:
        while True:
            try:
                item = next(gen)
            except StopIteration:
                return
            except (*_READER_ERRORS, ValueError, KeyError, IndexError, AssertionError) as exc:
                raise _corrupt(path, exc) from exc
            yield item
    finally:
        gen.close()


def deserialize_message(reader: AnyReader, raw: bytes, conn: Any, bag_ns: int, path: Path) -> Any:
    """One message of a connection, deserialised.

    Raises:
        BagError: the bytes do not deserialize as the connection's type (naming topic, type and bag time).
    """
    try:
        return reader.deserialize(raw, conn.msgtype)
    except (*_READER_ERRORS, ValueError, KeyError, IndexError, AssertionError) as exc:
        raise BagError(
            f"{path}: message on topic {conn.topic} ({conn.msgtype}) at bag time {bag_ns / _NS:.9f} s "
            f"does not deserialize: {type(exc).__name__}: {exc}"
        ) from exc
