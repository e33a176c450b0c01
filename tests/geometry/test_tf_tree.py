"""Static transform trees (bevpf_core.geometry.tf_tree): chains, inverse edges, unconnected frames, threads."""

from __future__ import annotations

import threading

import numpy as np

from bevpf_core.geometry.tf_tree import TransformTree, chain_transform


def _rigid(yaw: float, pitch: float, t: tuple[float, float, float]) -> np.ndarray:
    """A 4×4 rigid transform: a rotation about z by `yaw`, then about y by `pitch`, and a translation."""
    cz, sz, cy, sy = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    T = np.eye(4)
    T[:3, :3] = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
        [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]]
    )
    T[:3, 3] = t
    return T


# base_link → camera_link → camera_optical, and base_link → gps; "map" and "odom" apart.
T_BASE_LINK = _rigid(0.3, 0.1, (0.5, 0.0, 1.2))
T_LINK_OPTICAL = _rigid(-np.pi / 2, -np.pi / 2, (0.0, 0.02, 0.0))
T_BASE_GPS = _rigid(0.0, 0.0, (-0.3, 0.1, 0.8))
T_MAP_ODOM = _rigid(1.0, 0.0, (10.0, -4.0, 0.0))
EDGES = {
    ("base_link", "camera_link"): T_BASE_LINK,
    ("camera_link", "camera_optical"): T_LINK_OPTICAL,
    ("base_link", "gps"): T_BASE_GPS,
    ("map", "odom"): T_MAP_ODOM,
}


def test_a_chain_is_the_product_of_its_edges():
    T = chain_transform(EDGES, "base_link", "camera_optical")
    np.testing.assert_allclose(T, T_BASE_LINK @ T_LINK_OPTICAL, atol=1e-12)
    point_optical = np.array([0.1, -0.2, 3.0, 1.0])  # 3 m ahead of the camera
    np.testing.assert_allclose(T @ point_optical, T_BASE_LINK @ (T_LINK_OPTICAL @ point_optical), atol=1e-12)


def test_edges_are_walked_backwards_as_their_inverse():
    np.testing.assert_allclose(chain_transform(EDGES, "camera_link", "base_link"), np.linalg.inv(T_BASE_LINK),
                               atol=1e-12)
    # Up from the camera to base_link and down again to the GPS antenna.
    T_optical_gps = chain_transform(EDGES, "camera_optical", "gps")
    np.testing.assert_allclose(T_optical_gps, np.linalg.inv(T_BASE_LINK @ T_LINK_OPTICAL) @ T_BASE_GPS, atol=1e-12)
    np.testing.assert_allclose(T_optical_gps @ chain_transform(EDGES, "gps", "camera_optical"), np.eye(4), atol=1e-12)


def test_unconnected_frames_give_none_and_a_frame_is_itself():
    assert chain_transform(EDGES, "base_link", "odom") is None
    assert chain_transform(EDGES, "map", "camera_optical") is None
    assert chain_transform(EDGES, "base_link", "no_such_frame") is None
    assert chain_transform({}, "base_link", "camera_link") is None
    np.testing.assert_array_equal(chain_transform(EDGES, "gps", "gps"), np.eye(4))
    np.testing.assert_array_equal(chain_transform({}, "anything", "anything"), np.eye(4))


def test_frame_names_are_compared_as_given():
    assert chain_transform(EDGES, "/base_link", "camera_link") is None


def test_the_tree_grows_and_looks_up_as_chain_transform():
    tree = TransformTree()
    assert tree.lookup("base_link", "camera_optical") is None
    tree.add("camera_link", "camera_optical", T_LINK_OPTICAL)
    assert tree.lookup("base_link", "camera_optical") is None
    tree.add("base_link", "camera_link", T_BASE_LINK)
    np.testing.assert_allclose(tree.lookup("base_link", "camera_optical"), T_BASE_LINK @ T_LINK_OPTICAL, atol=1e-12)
    np.testing.assert_allclose(tree.lookup("camera_optical", "base_link"),
                               np.linalg.inv(T_BASE_LINK @ T_LINK_OPTICAL), atol=1e-12)
    tree.add("base_link", "camera_link", T_BASE_GPS)  # a later edge replaces the earlier one
    np.testing.assert_allclose(tree.lookup("base_link", "camera_link"), T_BASE_GPS, atol=1e-12)


def test_the_tree_is_safe_to_share_between_threads():
    tree = TransformTree()
    results: list[np.ndarray | None] = []
    errors: list[BaseException] = []

    def write() -> None:
        for k in range(300):
            tree.add(f"frame{k}", f"frame{k + 1}", T_BASE_GPS)

    def read() -> None:
        try:
            for _ in range(300):
                results.append(tree.lookup("frame0", "frame5"))
        except BaseException as exc:  # noqa: BLE001 - a dict changing size during the walk would land here
            errors.append(exc)

    threads = [threading.Thread(target=write), *(threading.Thread(target=read) for _ in range(3))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    expected = np.linalg.matrix_power(T_BASE_GPS, 5)
    for T in results:
        assert T is None or np.allclose(T, expected, atol=1e-9)
    np.testing.assert_allclose(tree.lookup("frame0", "frame5"), expected, atol=1e-9)
