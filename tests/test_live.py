"""The live feed (camera -> stage-frame cloud events) and the console showing it."""

from __future__ import annotations

import time

import numpy as np
import pytest

from app.console.server import MM, show_live, start_console
from app.recording.bus import CloudFrame, DeviceLost, EventBus, ToolMoved
from app.recording.live import LiveFeed
from hardware.errors import DeviceDisconnectedError
from hardware.sim.bench import SimBench
from hardware.sim.camera import SimCamera, ToolShape
from tests.conftest import ideal_camera

BOX = ((0.0, 0.0, -5.0), (200.0, 200.0, 80.0))


@pytest.fixture
def bench_and_camera():
    bench = SimBench("concentric", seed=1)
    bench.home()
    bench.move_to(70.0, 90.0, 40.0)
    return bench, ideal_camera(bench, seed=1)  # its true pose: the cloud's heights


def test_a_feed_step_publishes_a_cropped_decimated_cloud_and_the_tool(bench_and_camera):
    bench, camera = bench_and_camera
    bus = EventBus()
    seen: list[object] = []
    bus.subscribe(seen.append)
    feed = LiveFeed(camera, camera.stage_from_camera, bus, tool=bench.position, crop_box_mm=BOX)
    event = feed.step()
    tool, cloud = seen  # the tool first: the console moves it with the frame's cloud
    assert cloud is event and isinstance(cloud, CloudFrame) and isinstance(tool, ToolMoved)
    points = np.asarray(cloud.points_mm)
    assert 5_000 < len(points) < 200_000
    assert np.all(points >= np.array(BOX[0]) - 1e-3) and np.all(points <= np.array(BOX[1]) + 1e-3)
    assert cloud.colors.shape == (len(points), 3) and cloud.colors.dtype == np.uint8
    # decimated: one point per occupied 1.5 mm voxel of the full cloud of that frame
    raw = feed.projector.points(camera.read_latest().depth_mm).points_mm.astype(np.float64)
    cells = np.floor((raw - raw.min(axis=0)) / 1.5).astype(np.int64)
    assert len(raw) > 2 * len(points)
    assert abs(len(np.unique(cells, axis=0)) - len(points)) <= 0.01 * len(points)
    assert (tool.x_mm, tool.y_mm, tool.z_mm) == pytest.approx((70.0, 90.0, 40.0), abs=0.01)
    # the TPU top is in the cloud at its height (8 + 5 + 4 mm)
    top = np.hypot(points[:, 0] - 100, points[:, 1] - 100) < 8
    assert np.median(points[top, 2]) == pytest.approx(17.0, abs=1.0)


def test_the_console_shows_the_frustum_the_cloud_and_the_moving_tool(bench_and_camera):
    bench, camera = bench_and_camera
    console = start_console(bench.scene, port=0)
    try:
        bus = EventBus()
        pose = camera.stage_from_camera
        show_live(console, bus, pose, camera.intrinsics, tool_mesh=ToolShape().mesh())
        assert np.allclose(console.nodes["/stage/camera"].position, pose[:3, 3] * MM)
        feed = LiveFeed(camera, pose, bus, tool=bench.position, crop_box_mm=BOX)
        first = feed.step()
        stream = console.cloud
        assert stream is not None and stream.frame_number == first.frame_number
        tiled = [stream.tiles.tile(t) for t in range(stream.tiles.n_tiles)]
        assert sum(len(t.points_mm) for t in tiled if t is not None) == len(first.points_mm)
        assert np.allclose(stream.tool_position_m, (0.070, 0.090, 0.040))  # type: ignore[arg-type]
        bench.move_to(120.0, 60.0, 45.0)
        second = feed.step()
        assert np.allclose(stream.tool_position_m, (0.120, 0.060, 0.045))  # type: ignore[arg-type]
        assert stream.frame_number == second.frame_number
        assert "points" in console.nodes["gui/live"].content  # type: ignore[attr-defined]
    finally:
        console.stop()


class _Unplugged:
    """A camera that works once and then is gone."""

    def __init__(self, camera: SimCamera) -> None:
        self.camera = camera
        self.intrinsics = camera.intrinsics
        self.calls = 0

    def read_latest(self, max_age_s: float = 0.5):
        self.calls += 1
        if self.calls > 1:
            raise DeviceDisconnectedError("the camera went away (USB unplugged)")
        return self.camera.read_latest(max_age_s)


def test_a_camera_lost_mid_run_ends_the_feed_with_a_notice_and_the_console_lives(
    bench_and_camera,
):
    bench, camera = bench_and_camera
    console = start_console(bench.scene, port=0)
    try:
        bus = EventBus()
        lost: list[DeviceLost] = []
        bus.subscribe(lost.append, kinds=(DeviceLost,))
        show_live(console, bus, camera.stage_from_camera, camera.intrinsics)
        feed = LiveFeed(
            _Unplugged(camera), camera.stage_from_camera, bus, crop_box_mm=BOX, fps=50
        ).start()
        deadline = time.monotonic() + 10
        while feed.running and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not feed.running and feed.frames == 1
        assert lost and "unplugged" in lost[0].message
        assert "camera lost" in console.nodes["gui/live"].content  # type: ignore[attr-defined]
        # the last cloud stays on screen
        assert console.cloud is not None and console.cloud.frame_number >= 0
        import urllib.request

        assert urllib.request.urlopen(console.url, timeout=5).status == 200
    finally:
        console.stop()
