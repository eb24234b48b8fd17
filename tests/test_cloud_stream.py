"""The live cloud in tiles, sent to each browser at its link's pace (``CloudTiles``,
``CloudStream``): what changes is sent, what does not is not; a late joiner gets it
all; a slow or stalled observer holds nobody back and catches up."""

from __future__ import annotations

import re
import time
from typing import Any

import numpy as np
import pytest

from app.console.cloud_stream import AUTO_LIGHT_SKIPS
from app.console.cloud_tiles import CloudTiles
from app.console.server import show_live, start_console
from app.recording.bus import CloudFrame, EventBus
from hardware.sim.camera import SimCamera
from hardware.sim.noise import noise_profile
from hardware.sim.scene import load_scene
from tests.shaped_link import ShapedLink
from tests.viser_wire import ViserWireClient

STATUS = re.compile(r"cloud frame (\d+) ")


def _table_with_box(
    rng: np.random.Generator, box_xy: tuple[float, float], noise_mm: float = 0.5
) -> np.ndarray:
    """A 150 x 150 mm table at z = 0 in 1.5 mm steps with a 20 x 20 x 10 mm box whose
    corner is at ``box_xy``; every point's height has ``noise_mm`` RMS noise."""
    grid = np.arange(0.75, 150.0, 1.5)
    x, y = np.meshgrid(grid, grid, indexing="ij")
    z = np.zeros_like(x)
    inside = (x >= box_xy[0]) & (x < box_xy[0] + 20) & (y >= box_xy[1]) & (y < box_xy[1] + 20)
    z[inside] = 10.0
    points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    points[:, 2] += rng.normal(0.0, noise_mm, len(points))
    return points.astype(np.float32)


def _tiles_touching(tiles: CloudTiles, x0: float, y0: float, x1: float, y1: float) -> set[int]:
    touching = set()
    for t in range(tiles.n_tiles):
        a, b, c, d = tiles.tile_rect_mm(t)
        if a < x1 and c > x0 and b < y1 and d > y0:
            touching.add(t)
    return touching


def test_a_still_noisy_scene_is_sent_once_and_a_moved_box_sends_only_its_tiles():
    rng = np.random.default_rng(0)
    tiles = CloudTiles((0.0, 0.0), (150.0, 150.0))
    first = tiles.update(_table_with_box(rng, (40.0, 40.0)))
    assert len(first) == tiles.n_tiles  # every tile has points
    for _ in range(60):  # four seconds of a still scene, 0.5 mm noise per point
        assert tiles.update(_table_with_box(rng, (40.0, 40.0))) == []
    before = tiles.versions()
    changed: set[int] = set()
    for _ in range(10):  # the box moved 25 mm in +x
        changed |= set(tiles.update(_table_with_box(rng, (65.0, 40.0))))
    left_and_reached = _tiles_touching(tiles, 40.0, 40.0, 85.0, 60.0)
    assert changed and changed <= left_and_reached
    # the tiles wholly inside the old or the new top (same height before and after)
    # may stay; every tile its edges crossed was sent again
    edges = _tiles_touching(tiles, 40.0, 40.0, 41.5, 60.0) | _tiles_touching(
        tiles, 83.5, 40.0, 85.0, 60.0
    )
    assert edges <= changed
    after = tiles.versions()
    assert np.all(after[sorted(changed)] > before[sorted(changed)])
    untouched = [t for t in range(tiles.n_tiles) if t not in changed]
    assert np.array_equal(after[untouched], before[untouched])
    # the published tiles show the box where it is now, within a voxel
    shown = np.concatenate([tiles.tile(t).points_mm for t in range(tiles.n_tiles)])  # type: ignore[union-attr]
    on_new_top = (shown[:, 0] > 67) & (shown[:, 0] < 83) & (shown[:, 1] > 42) & (shown[:, 1] < 58)
    assert np.all(np.abs(shown[on_new_top, 2] - 10.0) < 3.0)
    where_it_was = (shown[:, 0] > 42) & (shown[:, 0] < 63) & (shown[:, 1] > 42) & (shown[:, 1] < 58)
    assert np.all(np.abs(shown[where_it_was, 2]) < 3.0)


def test_the_evidence_camera_watching_a_still_bench_republishes_almost_nothing():
    scene = load_scene("concentric")
    box = ((0.0, 0.0, -5.0), (200.0, 200.0, 80.0))
    republished = {}
    cameras = {
        "ideal": SimCamera(scene, seed=1, noise=noise_profile("ideal").camera),
        "evidence": SimCamera(scene, seed=1),
    }
    for name, camera in cameras.items():
        from analysis.geometry import CloudProjector, voxel_decimate

        projector = CloudProjector(camera.intrinsics, camera.stage_from_camera, crop_box_mm=box)
        tiles = CloudTiles((0.0, 0.0), (200.0, 200.0))
        counts = []
        for i in range(31):
            frame = camera.render(i, (180.0, 180.0, 70.0))
            cloud = voxel_decimate(projector.points(frame.depth_mm, frame.color), 1.5)
            counts.append(len(tiles.update(cloud.points_mm, cloud.colors)))
        assert counts[0] > 100
        republished[name] = sum(counts[1:])
    assert republished["ideal"] == 0
    # two seconds of the noisy camera: a handful of ~140 tiles x 30 frames sent again
    # (sending every frame whole is 4,000 tile sends)
    assert republished["evidence"] <= 6, republished


# -- the stream to browsers --------------------------------------------------------------


@pytest.fixture
def live_console():
    scene = load_scene("concentric")
    camera = SimCamera(scene, seed=1, noise=noise_profile("ideal").camera)
    console = start_console(scene, port=0)
    bus = EventBus()
    show_live(console, bus, camera.stage_from_camera, camera.intrinsics)
    try:
        yield console, bus
    finally:
        console.stop()


def _frame(number: int, box_xy: tuple[float, float], seed: int) -> CloudFrame:
    points = _table_with_box(np.random.default_rng(seed), box_xy)
    colors = np.full((len(points), 3), 120, dtype=np.uint8)
    return CloudFrame(number / 15.0, 0, number, points, colors, render_ms=0.0)


def _cloud_frame(client: ViserWireClient) -> int:
    """The newest cloud frame the console told ``client`` it has (-1: none yet)."""
    newest = -1
    for message in client.messages_of("GuiUpdateMessage"):
        for value in message.data.get("updates", {}).values():
            match = STATUS.search(value) if isinstance(value, str) else None
            if match:
                newest = int(match.group(1))
    return newest


def _wait(predicate: Any, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("the condition did not come true")
        time.sleep(0.01)


def _tile_points(client: ViserWireClient) -> dict[str, int]:
    """Each /stage/cloud tile's point count as the client has it now."""
    counts: dict[str, int] = {}
    for message in list(client.messages):
        name = str(message.data.get("name", ""))
        if not name.startswith("/stage/cloud/"):
            continue
        if message.type == "PointCloudMessage":
            counts[name] = np.asarray(message.data["props"]["points"]).size // 3
        elif message.type == "SceneNodeUpdateMessage" and "points" in message.data["updates"]:
            counts[name] = np.asarray(message.data["updates"]["points"]).size // 3
    return counts


def test_a_late_joiner_gets_the_whole_current_cloud_at_once(live_console):
    console, bus = live_console
    stream = console.cloud
    for number in range(5):
        bus.publish(_frame(number, (40.0, 40.0), number))
    bus.publish(_frame(5, (80.0, 90.0), 5))  # the box moved before the browser came
    with ViserWireClient(console.server.get_port()) as client:
        client.wait_replay_done()
        _wait(lambda: _cloud_frame(client) == 5)
        counts = _tile_points(client)
        expected = {
            t: len(stream.tiles.tile(t).points_mm)  # type: ignore[union-attr]
            for t in range(stream.tiles.n_tiles)
            if stream.tiles.tile(t) is not None
        }
        assert len(counts) == len(expected)
        assert sum(counts.values()) == sum(expected.values()) == 100 * 100
        # the frame after sends nothing new: the scene is still
        sent = len(client.messages_of("SceneNodeUpdateMessage"))
        bus.publish(_frame(6, (80.0, 90.0), 6))
        _wait(lambda: _cloud_frame(client) == 6)
        updates = client.messages_of("SceneNodeUpdateMessage")[sent:]
        assert not [m for m in updates if str(m.data.get("name")).startswith("/stage/cloud/")]


def test_a_slow_and_a_stalled_observer_hold_back_neither_the_other_nor_the_server(live_console):
    console, bus = live_console
    port = console.server.get_port()
    with (
        ShapedLink(port, rate_bytes_per_s=60_000) as slow_link,
        ShapedLink(port) as frozen_link,
        ViserWireClient(port) as fast,
        ViserWireClient(slow_link.port) as slow,
        ViserWireClient(frozen_link.port) as frozen,
    ):
        for client in (fast, slow, frozen):
            client.wait_replay_done()
        frozen_link.pause()
        frozen_id = max(console.server.get_clients())  # the newest client
        meter = console.guard.link_meter(frozen_id)
        stream = console.cloud
        assert stream is not None
        # its first whole cloud, never confirmed, counts against it after 0.2 s
        stream.whole_grace_s = 0.2
        number = 0
        while number < 45 or stream.stats(frozen_id).skipped_share <= AUTO_LIGHT_SKIPS:  # type: ignore[union-attr]
            assert number < 2000, "the frozen observer's frames never counted as skipped"
            # the box moves every frame: each frame changes tiles
            bus.publish(_frame(number, (20.0 + number % 60, 40.0), number))
            # the unshaped client has every frame, whatever the others do
            _wait(lambda number=number: _cloud_frame(fast) == number, timeout_s=10.0)
            number += 1
        n = number
        # the slow one got fewer, newer updates, never an old backlog: it is
        # within a few frames of the newest once its link drains
        _wait(lambda: _cloud_frame(slow) == n - 1, timeout_s=30.0)
        slow_updates = len({m.frame.index for m in slow.messages_of("GuiUpdateMessage")})
        assert 0 < slow_updates
        # the frozen one: what waits for it is bounded (at most one message per tile
        # and property in viser's buffer, and the backlog of its socket)
        assert console.guard.unsent_messages(frozen_id) <= 3 * console.cloud.tiles.n_tiles  # type: ignore[union-attr]
        assert meter.unacked_bytes < 2_000_000
        assert _cloud_frame(frozen) < n - 1
        frozen_link.resume()
        _wait(lambda: _cloud_frame(frozen) == n - 1, timeout_s=30.0)
        # it fell behind, so its auto detail went light; it has every tile of the newest
        # frame at that detail
        stats = stream.stats(frozen_id)
        assert stats is not None and stats.level == "light"
        assert sum(_tile_points(frozen).values()) == sum(
            len(stream.tiles.light(t).points_mm)  # type: ignore[union-attr]
            for t in range(stream.tiles.n_tiles)
            if stream.tiles.tile(t) is not None
        )


def test_an_observer_choosing_light_detail_gets_a_coarser_cloud(live_console):
    console, bus = live_console
    bus.publish(_frame(0, (40.0, 40.0), 0))
    with ViserWireClient(console.server.get_port()) as client:
        client.wait_replay_done()
        _wait(lambda: _cloud_frame(client) == 0)
        full = sum(_tile_points(client).values())
        dropdown = client.gui_id("Cloud detail")
        client.send_gui_update(dropdown, {"value": "light"})
        stream = console.cloud
        assert stream is not None
        _wait(
            lambda: (
                (s := stream.stats(max(console.server.get_clients()))) is not None
                and s.level == "light"
            )
        )
        bus.publish(_frame(1, (40.0, 40.0), 1))
        _wait(lambda: _cloud_frame(client) == 1)
        light = sum(_tile_points(client).values())
        assert light < full / 2.5
        status = [
            v
            for m in client.messages_of("GuiUpdateMessage")
            for v in m.data.get("updates", {}).values()
            if isinstance(v, str) and STATUS.search(v)
        ]
        assert "light detail" in status[-1] and "updates/s" in status[-1]


def test_a_slow_observer_receiving_its_first_whole_cloud_does_not_count_as_falling_behind(
    live_console,
):
    # 50 browsers joining together are each busy with a whole cloud for a while; were
    # that counted, every one would turn light, then full again ten seconds later, all
    # resending their whole clouds at once.
    console, bus = live_console
    port = console.server.get_port()
    bus.publish(_frame(0, (40.0, 40.0), 0))
    with (
        ShapedLink(port, rate_bytes_per_s=100_000) as link,
        ViserWireClient(port) as fast,
        ViserWireClient(link.port) as slow,
    ):
        fast.wait_replay_done()
        slow.wait_replay_done()
        client_id = max(console.server.get_clients())  # the newest: the slow one
        stream = console.cloud
        assert stream is not None
        # a still scene, each frame as soon as the unshaped client has the one before:
        # the slow one's whole cloud (~90 kB) takes ~1 s of its link, and every frame
        # meanwhile finds it busy
        number = 1
        while _cloud_frame(slow) < 0 or number < 40:
            assert number < 5000, "the slow observer never got its first cloud"
            bus.publish(_frame(number, (40.0, 40.0), number))
            _wait(lambda number=number: _cloud_frame(fast) == number, timeout_s=10.0)
            number += 1
        _wait(lambda: _cloud_frame(slow) == number - 1)
        stats = stream.stats(client_id)
        assert stats is not None
        assert stats.level == "full"
        assert sum(_tile_points(slow).values()) == 100 * 100


def test_the_stream_and_its_status_hold_under_concurrent_frames_choices_and_joiners(
    live_console, caplog
):
    """Frames published from two threads, detail choices and stats read from others,
    browsers joining and leaving meanwhile: no thread raises and nothing is logged as an
    error (a live-cloud status update once raised 'deque mutated during iteration'), and
    the browsers that stay get the last frame."""
    import logging
    import random
    import threading

    console, bus = live_console
    stream = console.cloud
    port = console.server.get_port()
    raised: list[BaseException] = []
    previous_hook = threading.excepthook
    threading.excepthook = lambda hook: raised.append(hook.exc_value)  # type: ignore[assignment]
    stop = threading.Event()
    numbers = iter(range(1, 10_000))
    numbers_lock = threading.Lock()

    def publish() -> None:
        while not stop.is_set():
            with numbers_lock:
                number = next(numbers)
            bus.publish(_frame(number, (20.0 + number % 150, 40.0), number))

    def choose_and_read() -> None:
        rng = random.Random(0)
        while not stop.is_set():
            for client_id in list(console.server.get_clients()):
                stream.set_quality(client_id, rng.choice(("auto", "full", "light")))
                stream.stats(client_id)

    joined = [0]

    def join_and_leave() -> None:
        while not stop.is_set():
            with ViserWireClient(port) as passer:
                passer.wait_replay_done()
            joined[0] += 1

    caplog.set_level(logging.ERROR)
    with ViserWireClient(port) as a, ViserWireClient(port) as b:
        a.wait_replay_done()
        b.wait_replay_done()
        workers = [threading.Thread(target=t, daemon=True) for t in (publish, publish)]
        workers += [threading.Thread(target=choose_and_read, daemon=True)]
        workers += [threading.Thread(target=join_and_leave, daemon=True)]
        try:
            for worker in workers:
                worker.start()
            _wait(lambda: stream.frame_number >= 300 and joined[0] >= 5, 60.0)
        finally:
            stop.set()
            for worker in workers:
                worker.join(10)
            threading.excepthook = previous_hook
        last = stream.frame_number
        bus.publish(_frame(last + 1, (50.0, 50.0), last + 1))
        _wait(lambda: _cloud_frame(a) == last + 1 and _cloud_frame(b) == last + 1, 30.0)
    assert raised == []
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == [], [r.getMessage() for r in errors]
