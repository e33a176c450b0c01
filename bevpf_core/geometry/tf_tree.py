"""Trees of static rigid transforms (ROS tf): the transform between two frames through the tree.

`chain_transform` walks a mapping of edges once; `TransformTree` collects edges as they arrive (e.g.
`/tf_static` messages on a live link) and looks transforms up from any thread.

Usage::

    edges = {("base_link", "camera_link"): T_base_camera, ("camera_link", "camera_optical"): T_link_optical}
    T_robot_camera = chain_transform(edges, "base_link", "camera_optical")   # None when unconnected
    tree = TransformTree()
    tree.add("base_link", "camera_link", T_base_camera)
    tree.lookup("camera_link", "base_link")                                    # the inverse edge

Convention:
    Transforms are (4, 4) float64 homogeneous matrices; `T_a_b` maps coordinates in frame b into
    frame a. An edge `(parent, child) → T_parent_child` is tf2's `TransformStamped` (header.frame_id
    = parent, child_frame_id = child); it is walked either way (its inverse from child to parent).
    Frame names are compared exactly as given (no leading-slash stripping). The walk is
    breadth-first, so between frames joined by more than one path (not a tree) the one with the
    fewest edges is taken.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Mapping

import numpy as np

__all__ = ["TransformTree", "chain_transform"]


def chain_transform(edges: Mapping[tuple[str, str], np.ndarray], from_frame: str, to_frame: str) -> np.ndarray | None:
    """`T_from_to` (coordinates in `to_frame` → `from_frame`) through a tree of static transforms.

    Args:
        edges: (parent, child) → (4, 4) `T_parent_child`.
        from_frame: the frame the result maps into.
        to_frame: the frame the result maps from.

    Returns:
        The (4, 4) product of the edges (inverted where walked child → parent) along the path from
        `from_frame` to `to_frame`; the identity when the two are the same frame; None when no chain
        of edges joins them.
    """
    adjacency: dict[str, list[tuple[str, np.ndarray]]] = {}
    for (parent, child), T in edges.items():
        adjacency.setdefault(parent, []).append((child, T))
        adjacency.setdefault(child, []).append((parent, np.linalg.inv(T)))
    found = {from_frame: np.eye(4)}
    queue = deque([from_frame])
    while queue:
        frame = queue.popleft()
        if frame == to_frame:
            return found[frame]
        for neighbour, T in adjacency.get(frame, []):
            if neighbour not in found:
                found[neighbour] = found[frame] @ T
                queue.append(neighbour)
    return None


class TransformTree:
    """A thread-safe, growing set of static transforms, looked up through the tree (`chain_transform`).

    A later edge between the same parent and child replaces the earlier one.
    """

    def __init__(self) -> None:
        self._edges: dict[tuple[str, str], np.ndarray] = {}
        self._lock = threading.Lock()

    def add(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        """Keep the edge `parent → child`.

        Args:
            parent, child: the frames' names.
            T_parent_child: (4, 4) coordinates in `child` → `parent`.
        """
        with self._lock:
            self._edges[(parent, child)] = T_parent_child

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """`T_target_source` (4×4: coordinates in `source` → `target`) through the tree, None when unconnected."""
        with self._lock:
            edges = dict(self._edges)
        return chain_transform(edges, target, source)
