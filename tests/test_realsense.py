"""The RealSense driver through the real pyrealsense2 library, without a camera.

Frames come from a software D435i (``hardware.realsense_software``) through the driver's
syncer, align and conversion path, and from a ``.db3`` recorded from it and played back
through ``rs.pipeline``.
"""

from __future__ import annotations

import gc
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hardware.errors import DeviceDisconnectedError, DeviceMissingError
from hardware.interfaces import Camera, CameraIntrinsics, RgbdFrame
from hardware.realsense import (
    HostClockMapper,
    PlaybackEndedError,
    RealSenseCamera,
    StreamInfo,
    SyncerSource,
    list_cameras,
    rs,
    select_serial,
)
from hardware.realsense_software import SoftwareD435i, depth_mm_to_z16

pytestmark = pytest.mark.timeout(60)

H, W = 480, 640
FPS = 30
PERIOD_S = 1.0 / FPS
# Values exact in float32, so that a round trip through librealsense is exact.
INTRINSICS = CameraIntrinsics(
    width=W,
    height=H,
    fx=612.25,
    fy=610.5,
    ppx=318.75,
    ppy=241.125,
    model="brown_conrady",
    coeffs=(0.125, -0.25, 0.001953125, -0.0009765625, 0.0625),
)
DEPTH_SCALE_M = 0.0001  # 0.1 mm per unit: a mm/m slip at the boundary shows


def scene_depth_mm() -> np.ndarray:
    """A 450 mm plane with a 600 mm block and a hole, (H, W) mm."""
    depth = np.full((H, W), 450.0)
    depth[200:280, 300:400] = 600.0
    depth[100:140, 100:180] = 0.0
    return depth


def scene_color(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def wait_until(predicate: Callable[[], bool], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.005)


@contextmanager
def software_camera(
    *, stall_timeout_s: float = 3.0, source_wrapper: Callable[[Any], Any] | None = None, **kw: Any
) -> Iterator[tuple[SoftwareD435i, RealSenseCamera, list[RgbdFrame]]]:
    sw = SoftwareD435i(INTRINSICS, depth_scale_m=DEPTH_SCALE_M, fps=FPS, **kw)
    frames: list[RgbdFrame] = []
    source: Any = SyncerSource(sw.device)
    if source_wrapper is not None:
        source = source_wrapper(source)
    camera = RealSenseCamera(source=source, stall_timeout_s=stall_timeout_s, on_frame=frames.append)
    try:
        yield sw, camera, frames
    finally:
        camera.close()


def inject_paced(sw: SoftwareD435i, depth: np.ndarray | None, color: np.ndarray | None, **kw):
    sw.inject(depth, color, **kw)
    time.sleep(PERIOD_S)


# -- device discovery (no camera attached) ----------------------------------------------


def _no_camera_attached() -> None:
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is attached to this machine")


def test_list_cameras_is_empty_without_a_camera():
    _no_camera_attached()
    assert list_cameras() == []


def test_opening_a_missing_camera_says_what_was_found():
    _no_camera_attached()
    with pytest.raises(DeviceMissingError, match=r"serial 123 \(no RealSense camera is attached"):
        RealSenseCamera(serial="123")
    with pytest.raises(DeviceMissingError, match="no RealSense camera found: plug the D435i"):
        RealSenseCamera()


def test_select_serial_explains_every_ambiguity():
    found = [
        {"name": "Intel RealSense D435I", "serial": "111", "firmware": "5", "usb_type": "3.2"},
        {"name": "Intel RealSense D435I", "serial": "222", "firmware": "5", "usb_type": "2.1"},
    ]
    assert select_serial(found[:1], None) == "111"
    assert select_serial(found, "222") == "222"
    with pytest.raises(DeviceMissingError, match=r"2 RealSense cameras found .*111.*222.*serial="):
        select_serial(found, None)
    with pytest.raises(DeviceMissingError, match=r"serial 333 \(found: .*111.*222"):
        select_serial(found, "333")


def test_a_missing_playback_file_is_named(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="no RealSense recording"):
        RealSenseCamera.from_file(tmp_path / "nothing.db3")


# -- the software device through syncer + align ------------------------------------------


@pytest.mark.parametrize("color_format", ["rgb8", "bgr8"])
def test_depth_color_and_intrinsics_round_trip(color_format: str):
    depth_z16 = depth_mm_to_z16(scene_depth_mm(), DEPTH_SCALE_M)
    color = scene_color(1)
    with software_camera(color_format=color_format) as (sw, camera, frames):
        assert isinstance(camera, Camera)
        assert camera.intrinsics == INTRINSICS
        assert camera.depth_scale_m == DEPTH_SCALE_M
        assert camera.serial == sw.serial
        for _ in range(3):  # the syncer splits the first pair
            inject_paced(sw, depth_z16, color)
        wait_until(lambda: len(frames) >= 2)
        frame = camera.read_latest(max_age_s=1.0)

    assert frame.intrinsics == INTRINSICS
    assert frame.serial == sw.serial
    assert frame.color.dtype == np.uint8 and frame.color.shape == (H, W, 3)
    np.testing.assert_array_equal(frame.color, color)
    assert frame.depth_mm.dtype == np.float32 and frame.depth_mm.shape == (H, W)
    depth = frame.depth_mm
    valid = depth > 0
    # Same intrinsics both ways and identity extrinsics: align keeps each value where it
    # writes one (it leaves rounding holes: zero rows/columns, ~5 % of the pixels).
    assert valid[150:, 200:].mean() > 0.9
    assert set(np.unique(depth[valid]).tolist()) == {450.0, 600.0}
    block = depth[202:278, 302:398]
    assert (block[block > 0] == 600.0).all()
    plane = depth[300:470, 10:630]
    assert (plane[plane > 0] == 450.0).all()
    assert (depth[102:138, 102:178] == 0).all()


def test_align_uses_the_depth_to_color_extrinsics():
    # The color camera sits 15 mm to the -x of the depth camera, so a point at z = 450 mm
    # lands fx * 15 / 450 = 20.4 px further right in color than in depth.
    color_from_depth = np.eye(4)
    color_from_depth[0, 3] = 15.0
    depth_mm = np.full((H, W), 450.0)
    depth_mm[100:140, 100:180] = 0.0
    with software_camera(color_from_depth=color_from_depth) as (sw, _camera, frames):
        for _ in range(3):
            inject_paced(sw, depth_mm_to_z16(depth_mm, DEPTH_SCALE_M), scene_color(7))
        wait_until(lambda: bool(frames))
        depth = frames[-1].depth_mm
    # (the first ~20 columns get no depth at all: nothing in the depth image maps there)
    hole_columns = 40 + np.nonzero((depth[105:135, 40:300] == 0).mean(axis=0) > 0.9)[0]
    shift = INTRINSICS.fx * 15.0 / 450.0
    assert abs(hole_columns.min() - (100 + shift)) <= 1.5
    assert abs(hole_columns.max() - (179 + shift)) <= 1.5
    assert set(np.unique(depth).tolist()) == {0.0, 450.0}


def test_depth_mm_to_z16_refuses_what_z16_cannot_hold():
    np.testing.assert_array_equal(
        depth_mm_to_z16(np.array([[0.0, 450.04, np.nan]]), 0.0001), [[0, 4500, 0]]
    )
    with pytest.raises(ValueError, match="depth must be in"):
        depth_mm_to_z16(np.array([[-1.0]]), 0.001)
    with pytest.raises(ValueError, match="depth must be in"):
        depth_mm_to_z16(np.array([[7000.0]]), 0.0001)


def test_frame_numbers_and_dropped_frames_are_counted():
    depth_z16 = depth_mm_to_z16(scene_depth_mm(), DEPTH_SCALE_M)
    color = scene_color(2)
    base_ms = time.time() * 1000.0
    with software_camera() as (sw, camera, frames):
        for n in range(1, 13):
            stamp = base_ms + n * 1000.0 / FPS
            if n in (5, 8, 9):  # lost on the device: nothing arrives
                time.sleep(PERIOD_S)
                continue
            depth = None if n == 11 else depth_z16  # color without its depth
            inject_paced(sw, depth, color, frame_number=n, timestamp_ms=stamp)
        wait_until(lambda: bool(frames) and frames[-1].frame_number == 12)
        stats = camera.stats

    assert [f.frame_number for f in frames] == [2, 3, 4, 6, 7, 10, 12]
    assert stats.frames == 7
    assert stats.dropped == 4  # 5, 8, 9 and 11 (unpaired); 1 precedes the first frame
    assert stats.unmatched >= 3  # frame 1 came split in two, frame 11 without depth
    assert stats.errors == 0 and stats.running


def test_host_time_maps_wall_clock_stamps_onto_the_monotonic_clock():
    depth_z16 = depth_mm_to_z16(scene_depth_mm(), DEPTH_SCALE_M)
    color = scene_color(0)
    injected: dict[int, float] = {}
    with software_camera() as (sw, camera, frames):
        for n in range(1, 9):
            injected[n], wall_ms = time.monotonic(), time.time() * 1000
            inject_paced(sw, depth_z16, color, frame_number=n, timestamp_ms=wall_ms)
        wait_until(lambda: bool(frames) and frames[-1].frame_number == 8)
        assert camera.stats.clock_method == "wall_clock"

    times = np.array([f.time_s for f in frames])
    assert len(frames) >= 6
    assert (np.diff(times) > 0).all()
    errors = times - np.array([injected[f.frame_number] for f in frames])
    assert np.abs(errors).max() < 0.001


def test_host_time_from_a_device_clock_is_close_to_injection():
    depth_z16 = depth_mm_to_z16(scene_depth_mm(), DEPTH_SCALE_M)
    color = scene_color(0)
    injected: dict[int, float] = {}
    origin = time.monotonic()
    with software_camera(timestamp_domain="hardware_clock") as (sw, camera, frames):
        for n in range(1, 11):
            injected[n] = time.monotonic()
            device_ms = 1e9 + (injected[n] - origin) * 1000.0  # a clock with another origin
            inject_paced(sw, depth_z16, color, frame_number=n, timestamp_ms=device_ms)
        wait_until(lambda: bool(frames) and frames[-1].frame_number == 10)
        assert camera.stats.clock_method == "min_offset"

    times = np.array([f.time_s for f in frames])
    assert (np.diff(times) > 0).all()
    errors = times - np.array([injected[f.frame_number] for f in frames])
    # Late by the smallest delivery latency seen so far, never early.
    assert errors.min() >= -1e-6
    assert errors.max() < 0.05


def test_min_offset_mapping_ignores_latency_jitter():
    rng = np.random.default_rng(0)
    mapper = HostClockMapper(host_clock=False, window_s=5.0)
    device_ms = 2e6 + np.arange(300) * 1000.0 / 15
    exposure = device_ms / 1000.0 + 123.0  # the true host time of each exposure
    latency = 0.02 + rng.exponential(0.01, size=exposure.size)
    arrival = exposure + latency
    mapped = np.array(
        [
            mapper.to_host(d, "hardware_clock", a, a + 1e9)
            for d, a in zip(device_ms, arrival, strict=True)
        ]
    )
    error = mapped[30:] - exposure[30:]
    assert latency.std() > 0.008
    assert error.std() < 0.001  # the jitter does not move the offset
    assert 0.02 <= error.min() and error.max() < 0.023  # late by the smallest latency
    assert (np.diff(mapped) > 0).all()

    # A file looping back restarts the estimate instead of mapping into the past.
    again = mapper.to_host(device_ms[0], "hardware_clock", arrival[-1] + 0.1, 0.0)
    assert again == pytest.approx(arrival[-1] + 0.1)


def test_wall_clock_domains_convert_exactly_and_fall_back_when_implausible():
    mapper = HostClockMapper(host_clock=True)
    mono, wall = 1000.0, 1.7e9
    exposure_wall = wall - 0.035
    assert mapper.to_host(exposure_wall * 1000, "global_time", mono, wall) == pytest.approx(
        mono - 0.035, abs=1e-6
    )
    assert mapper.method == "wall_clock"
    # A stamp a day old (a recording, a clock step) is not believed.
    stale = mapper.to_host((wall - 86400 + 1.0) * 1000, "system_time", mono + 1.0, wall + 1.0)
    assert mapper.method == "min_offset"
    assert mono - 0.035 <= stale <= mono + 1.0


# -- freshness, disconnects, close --------------------------------------------------------


class Streamer:
    """Injects frames at the stream's rate on a thread, as a camera would."""

    def __init__(self, sw: SoftwareD435i, color_seed: int) -> None:
        self.sw, self.color_seed = sw, color_seed
        self.depth = depth_mm_to_z16(scene_depth_mm(), DEPTH_SCALE_M)
        self.colors: dict[int, np.ndarray] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        color = scene_color(self.color_seed)
        while not self._stop.is_set():
            number = self.sw.inject(self.depth, color)
            self.colors[number] = color
            self._stop.wait(PERIOD_S)

    def __enter__(self) -> Streamer:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def test_read_latest_refuses_stale_frames_and_read_next_waits_for_a_new_one():
    with software_camera() as (sw, camera, frames):
        with pytest.raises(TimeoutError, match="no frame"):
            camera.read_latest()
        with Streamer(sw, color_seed=3):
            wait_until(lambda: len(frames) >= 2)
            first = camera.read_latest(max_age_s=0.5)
        time.sleep(0.15)
        with pytest.raises(TimeoutError, match="old"):
            camera.read_latest(max_age_s=0.1)
        with pytest.raises(TimeoutError, match="no new frame"):
            camera.read_next(timeout_s=0.1)
        with Streamer(sw, color_seed=4) as streamer:
            called = time.monotonic()
            nxt = camera.read_next(timeout_s=2.0)
        assert nxt.frame_number > first.frame_number and nxt.time_s >= called
        np.testing.assert_array_equal(nxt.color, streamer.colors[nxt.frame_number])
        np.testing.assert_array_equal(nxt.color, scene_color(4))

    with pytest.raises(DeviceDisconnectedError, match="closed"):
        camera.read_latest()
    assert not camera.stats.running
    camera.close()  # idempotent


def test_a_camera_that_stops_delivering_raises_disconnected():
    depth_z16 = depth_mm_to_z16(scene_depth_mm(), DEPTH_SCALE_M)
    with software_camera(stall_timeout_s=0.3) as (sw, camera, frames):
        for _ in range(3):
            inject_paced(sw, depth_z16, scene_color(5))
        wait_until(lambda: bool(frames))
        sw.unplug()
        start = time.monotonic()
        with pytest.raises(DeviceDisconnectedError, match=r"unplugged.*USB 3 cable") as caught:
            camera.read_next(timeout_s=5.0)
        assert time.monotonic() - start < 2.0
        assert not isinstance(caught.value, PlaybackEndedError)
        with pytest.raises(DeviceDisconnectedError, match="delivered no frame"):
            camera.read_latest(max_age_s=10.0)
        wait_until(lambda: not camera.stats.running)


class _UnpluggableSource:
    """Passes frames through until ``unplug`` is set, then raises like librealsense."""

    def __init__(self, inner: SyncerSource) -> None:
        self.inner = inner
        self.description = inner.description
        self.unplugged = threading.Event()

    def start(self) -> StreamInfo:
        return self.inner.start()

    def poll(self, timeout_s: float) -> Any | None:
        if self.unplugged.is_set():
            raise RuntimeError("Frame didn't arrive within 5000")
        return self.inner.poll(timeout_s)

    def finished(self) -> bool:
        return False

    def stop(self) -> None:
        self.inner.stop()


def test_wait_for_frames_raising_repeatedly_raises_disconnected():
    depth_z16 = depth_mm_to_z16(scene_depth_mm(), DEPTH_SCALE_M)
    sources: list[_UnpluggableSource] = []

    def wrap(inner: Any) -> _UnpluggableSource:
        sources.append(_UnpluggableSource(inner))
        return sources[-1]

    with software_camera(stall_timeout_s=0.3, source_wrapper=wrap) as (sw, camera, frames):
        for _ in range(3):
            inject_paced(sw, depth_z16, scene_color(6))
        wait_until(lambda: bool(frames))
        sources[0].unplugged.set()
        start = time.monotonic()
        with pytest.raises(DeviceDisconnectedError, match="Frame didn't arrive within 5000"):
            camera.read_next(timeout_s=5.0)
        assert time.monotonic() - start < 2.0
        wait_until(lambda: not camera.stats.running)
        stats = camera.stats
        assert stats.errors >= 1 and stats.last_error == "Frame didn't arrive within 5000"
        with pytest.raises(DeviceDisconnectedError):
            camera.read_latest()


# -- record and play back -----------------------------------------------------------------


def test_a_recording_plays_back_through_the_pipeline(tmp_path: Path):
    path = tmp_path / "capture.db3"
    base = scene_depth_mm()
    sw = SoftwareD435i(INTRINSICS, depth_scale_m=DEPTH_SCALE_M, fps=FPS, serial="RECORDED-42")
    recorder = rs.recorder(str(path), sw.device)
    live: list[RgbdFrame] = []
    camera = RealSenseCamera(source=SyncerSource(recorder), on_frame=live.append)
    try:
        for n in range(1, 8):
            inject_paced(
                sw, depth_mm_to_z16(base + 10 * n * (base > 0), DEPTH_SCALE_M), scene_color(n)
            )
        wait_until(lambda: bool(live) and live[-1].frame_number == 7)
    finally:
        camera.close()
    del camera, recorder
    gc.collect()  # the recorder writes the file when it goes
    assert path.stat().st_size > 0

    played: list[RgbdFrame] = []
    with RealSenseCamera.from_file(path, real_time=False, on_frame=played.append) as playback:
        assert playback.serial == "RECORDED-42"
        assert playback.intrinsics == INTRINSICS
        assert playback.depth_scale_m == DEPTH_SCALE_M
        with pytest.raises(PlaybackEndedError, match="no more frames"):
            while True:
                playback.read_next(timeout_s=5.0)
        stats = playback.stats

    by_number = {f.frame_number: f for f in played}
    assert [f.frame_number for f in played] == sorted(by_number)
    # Twice in the suite's runs so far (at a9e70ee and 2b7b4fa), the first frame the
    # live syncer delivered was missing from librealsense's recording. From the
    # recording's first frame on, it holds every frame seen live, and it starts at
    # most one live frame late.
    seen = sorted(f.frame_number for f in live)
    assert min(by_number) <= seen[1], (seen, sorted(by_number))
    recorded_live = [f for f in live if f.frame_number >= min(by_number)]
    assert {f.frame_number for f in recorded_live} <= set(by_number), (seen, sorted(by_number))
    assert stats.dropped == 0
    for frame in recorded_live:
        again = by_number[frame.frame_number]
        np.testing.assert_array_equal(again.color, frame.color)
        np.testing.assert_array_equal(again.depth_mm, frame.depth_mm)
        assert again.intrinsics == INTRINSICS and again.serial == "RECORDED-42"
    n = live[-1].frame_number
    expected = (base + 10 * n)[250, 350]
    assert by_number[n].depth_mm[250, 350] == pytest.approx(expected)
