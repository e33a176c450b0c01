"""The console's resource bounds against a real console on loopback (docs/console_security.md, "Resource bounds").

At most `max_map_views` map views and `max_stream_clients` state streams at once: the next websocket is
closed with 1013 and a reason naming the bound, while those connected keep getting their updates; once
clients leave, what the console kept for them (the scene's views and tile loaders, the stream senders,
the slots, their widgets in the shared View folder) is gone, so the next ones are admitted.
"""

from __future__ import annotations

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from app.console.commands import Initialise, StepForward
from app.console_probe import StateStreamReader, ViserReader
from bevpf_core.config import ServerConfig
from tests.console.conftest import serve_console, wait_until


def _refusal(url: str, subprotocols: list[str] | None = None) -> tuple[int, str]:
    """Open a websocket and read until the server closes it: (close code, reason)."""
    with connect(url, subprotocols=subprotocols, open_timeout=10, close_timeout=5) as ws:
        try:
            while True:
                ws.recv(timeout=10)
        except ConnectionClosed as closed:
            assert closed.rcvd is not None, "the server closed without a close frame"
            return closed.rcvd.code, closed.rcvd.reason
    raise AssertionError("unreachable")


def _initialise(session) -> int:
    """Initialise at the ground truth of the cursor frame; the version of the state after it."""
    gt = session.snapshot().frame.gt_pose_utm
    return session.submit(Initialise(tuple(float(v) for v in gt))).result(60).version


def _viser_ws(url: str) -> str:
    return "ws://" + url.removeprefix("http://") + "/viser"


def test_the_map_view_beyond_the_bound_is_refused_with_the_reason_while_the_first_keep_working(make_session):
    import viser

    session = make_session()
    with serve_console(session, max_map_views=2) as console:
        ctx, scene = console.app.state.context, console.scene
        with ViserReader(console.url) as first, ViserReader(console.url) as second:
            wait_until(lambda: len(scene.views) == 2, 30, "both map views")
            code, reason = _refusal(_viser_ws(console.url), [f"viser-v{viser.__version__}"])
            assert code == 1013
            assert reason == "the console serves at most 2 map views; try again later"
            assert len(scene.views) == 2 and ctx.map_views.in_use == 2  # the refused one never reached viser
            before = [len(first.received), len(second.received)]
            _initialise(session)
            session.submit(StepForward()).result(60)
            wait_until(lambda: len(first.received) > before[0] and len(second.received) > before[1], 30,
                       "updates to the two admitted map views")
            assert first.error is None and second.error is None
        wait_until(lambda: not scene.views and ctx.map_views.in_use == 0, 30, "the views of the departed browsers")
        with ViserReader(console.url):  # room again
            wait_until(lambda: len(scene.views) == 1, 30, "the next map view")


def test_the_state_stream_beyond_the_bound_is_refused_with_the_reason_while_the_first_keep_working(make_session):
    session = make_session()
    with serve_console(session, max_stream_clients=2) as console:
        ctx = console.app.state.context
        with StateStreamReader(console.url) as first, StateStreamReader(console.url) as second:
            wait_until(lambda: len(ctx.hub.senders) == 2 and first.received and second.received, 30,
                       "both state streams")
            code, reason = _refusal("ws://" + console.url.removeprefix("http://") + "/api/stream")
            assert code == 1013
            assert reason == "the console serves at most 2 state streams; try again later"
            assert len(ctx.hub.senders) == 2 and ctx.streams.in_use == 2
            version = _initialise(session)
            wait_until(lambda: all(any((r.version or 0) >= version for r in reader.received)
                                   for reader in (first, second)), 30, "the new state on both streams")
        wait_until(lambda: not ctx.hub.senders and ctx.streams.in_use == 0, 30, "the senders of the departed clients")
        with StateStreamReader(console.url) as again:
            wait_until(lambda: again.received, 30, "the next state stream")


def test_what_a_map_view_holds_is_gone_after_it_leaves(make_session):
    session = make_session()
    with serve_console(session) as console:
        scene = console.scene
        folder_before = len(scene._view_folder._children)  # viser's container: the per-browser widgets go in it
        readers = [ViserReader(console.url).start() for _ in range(4)]
        try:
            wait_until(lambda: len(scene.views) == 4, 60, "four map views")
            ids = list(scene.views)
            wait_until(lambda: set(scene.orthophoto._clients) == set(ids), 60, "each view's tile loader")
            assert len(scene._view_folder._children) > folder_before
        finally:
            for reader in readers:
                reader.stop()
        wait_until(lambda: not scene.views, 30, "no views")
        assert not scene.orthophoto._clients and all(not scene.orthophoto.tiles(i) for i in ids)
        wait_until(lambda: len(scene._view_folder._children) == folder_before, 30, "the View folder emptied")
        wait_until(lambda: all(not t.is_alive() for t in scene._probe_threads), 30, "the probe threads ended")
        assert console.app.state.context.map_views.in_use == 0


@pytest.mark.parametrize("key", ["max_map_views", "max_stream_clients"])
def test_a_bound_below_one_is_refused(key, make_session):
    from app.console.api import create_app
    from app.paths import REPO_ROOT

    with pytest.raises(ValueError, match=key.split("_")[1]):
        ServerConfig.model_validate({key: 0})
    with pytest.raises(ValueError, match="at least one"):
        create_app(make_session(), viser_url=None, web_assets_dir=REPO_ROOT / "web_assets", **{key: 0})
