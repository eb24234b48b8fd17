"""The tool's own points are left out of the camera's cloud: live and in the keyframes."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.geometry import CloudProjector
from analysis.planning import raster
from app.bench.tool_mask import ToolVolume, frame_without_tool, inside_tool, points_outside_tool
from app.recording.bus import CloudFrame, EventBus
from app.recording.jobs import Job, JobSpec, JobState, SessionWriter, Worker
from app.recording.live import LiveFeed
from app.recording.session import Session, SessionReader
from hardware.sim.bench import SimBench
from hardware.sim.camera import SimCamera, ToolShape

BOX = ((0.0, 0.0, -5.0), (200.0, 200.0, 80.0))
TIP = (55.0, 55.0, 15.0)
"""5 mm above the PLA 15 % sample of ``materials`` (its top is at 10 mm)."""


def test_points_inside_the_shaft_the_housing_and_the_bracket_are_the_tools():
    volume = ToolVolume(margin_mm=2.0, tip_margin_mm=0.5)
    tip = np.array([100.0, 50.0, 20.0])
    inside = [
        (0.0, 0.0, 0.0),  # the tip
        (0.0, 4.4, 10.0),  # the shaft (radius 2.5) and its margin
        (0.0, 0.0, -0.4),  # just under the tip
        (12.5, -12.5, 40.0),  # the housing (22 mm square from 30 to 58 mm)
        (0.0, 61.0, 52.0),  # the bracket (toward +y to 60 mm, from 46 to 58 mm)
    ]
    outside = [
        (0.0, 4.6, 10.0),  # just off the shaft's margin
        (0.0, 0.0, -0.6),  # below the tip's margin: the surface under a lowered tool
        (14.0, 0.0, 40.0),  # beside the housing
        (0.0, 30.0, 20.0),  # under the bracket, beside the shaft
        (0.0, 0.0, 61.0),  # above the housing
    ]
    points = np.array(inside + outside, dtype=np.float32) + tip.astype(np.float32)
    mask = inside_tool(points, tip, volume)
    assert mask.tolist() == [True] * len(inside) + [False] * len(outside)
    kept = points_outside_tool(points, tip, volume)
    np.testing.assert_array_equal(kept, points[len(inside) :])
    assert inside_tool(np.zeros((0, 3)), tip, volume).shape == (0,)
    with pytest.raises(ValueError, match=r"points must be \(N, 3\)"):
        inside_tool(np.zeros((4, 2)), tip, volume)
    with pytest.raises(ValueError, match="tool tip must be a finite"):
        inside_tool(points, (np.nan, 0.0, 0.0), volume)
    with pytest.raises(ValueError, match="margin_mm must be in"):
        ToolVolume(margin_mm=-1.0)


def test_the_volume_of_the_simulated_tool_is_its_shape():
    shape = ToolShape(shaft_radius_mm=3.0, body_size_mm=(20.0, 24.0, 26.0))
    volume = ToolVolume.of(shape, margin_mm=0.0, tip_margin_mm=0.0)
    low, high = volume.bounds_mm()
    mesh_low, mesh_high = shape.mesh().bounds
    np.testing.assert_allclose(low, mesh_low, atol=1e-6)
    np.testing.assert_allclose(high, mesh_high, atol=1e-6)


@pytest.fixture
def lowered():
    """A simulated bench with the tool lowered over a sample, and its camera."""
    bench = SimBench("materials", seed=2)
    bench.home()
    bench.move_to(*TIP)
    camera = SimCamera(bench.scene, tool=bench.position, clock=bench.clock, seed=2)
    return bench, camera


def _tool_points(camera: SimCamera, projector: CloudProjector, frame_number: int) -> np.ndarray:
    """The points the camera sees of the tool itself in frame ``frame_number``: the pixels
    whose depth the tool changes (the noise is the frame's, with or without the tool)."""
    with_tool = camera.render(frame_number, TIP).depth_mm
    without = camera.render(frame_number, None).depth_mm
    tool_pixels = with_tool != without
    depth = np.where(tool_pixels, with_tool, 0.0).astype(np.float32)
    return projector.points(depth).points_mm


def _rows(points: np.ndarray) -> set[tuple[float, float, float]]:
    return {tuple(p) for p in np.asarray(points, dtype=np.float32).tolist()}


def _surface_near_tool(points: np.ndarray) -> int:
    """Points of the sample's top within 6-25 mm of the tool's axis."""
    p = np.asarray(points)
    r = np.hypot(p[:, 0] - TIP[0], p[:, 1] - TIP[1])
    return int(np.count_nonzero((np.abs(p[:, 2] - 10.0) < 1.5) & (r > 6.0) & (r < 25.0)))


def test_the_live_cloud_has_no_tool_points_and_keeps_the_sample_beside_it(lowered):
    bench, camera = lowered
    frames: dict[str, CloudFrame] = {}
    for name, volume in (("raw", None), ("cropped", ToolVolume())):
        bus = EventBus()
        feed = LiveFeed(
            camera,
            camera.stage_from_camera,
            bus,
            tool=bench.position,
            tool_volume=volume,
            crop_box_mm=BOX,
        )
        frames[name] = feed.step()
    raw, cropped = frames["raw"], frames["cropped"]
    assert raw.frame_number == cropped.frame_number
    projector = CloudProjector(camera.intrinsics, camera.stage_from_camera, crop_box_mm=BOX)
    tool = _rows(_tool_points(camera, projector, cropped.frame_number))
    assert len(tool) > 300  # the tool is in the picture...
    assert len(tool & _rows(raw.points_mm)) > 100  # ...and, uncropped, in the cloud
    assert not tool & _rows(cropped.points_mm)  # cropped: not one of its points
    assert cropped.colors.shape == (len(cropped.points_mm), 3)
    # the sample's surface round the tool stays: the crop took none of it
    beside = _surface_near_tool(cropped.points_mm)
    assert beside > 100 and beside >= 0.98 * _surface_near_tool(raw.points_mm)


def test_a_scans_keyframe_leaves_the_tool_out_of_its_depth(lowered, tmp_path):
    bench, camera = lowered
    pose = camera.stage_from_camera
    session = Session.create(tmp_path / "s", {"scene": "materials"})
    plan = raster(bench.scene.sample("pla15").center_xy_mm, 1, 1, 1.0)
    spec = JobSpec(plan=plan.to_dict())
    job_id = session.add_job("scan", spec.to_dict())
    bus = EventBus()
    writer = SessionWriter(session, bus)
    worker = Worker(
        bench, bench.audio, bus, camera=camera, camera_to_stage=pose, tool_volume=ToolVolume()
    )
    try:
        assert worker.submit(Job(id=job_id, spec=spec)).wait(120) == JobState.COMPLETED
    finally:
        worker.shutdown()
        writer.close()
        session.close()
    ((_, frame, transform),) = SessionReader(session.directory).keyframes()
    projector = CloudProjector(camera.intrinsics, transform, crop_box_mm=BOX)
    stored = projector.points(frame.depth_mm).points_mm
    number = round(frame.time_s * camera.fps)  # a stored frame is numbered by its keyframe
    tool = _rows(_tool_points(camera, projector, number))
    assert len(tool) > 300  # the tool was in the picture
    assert not tool & _rows(stored)  # and none of it is in the stored depth
    raw = camera.render(number, TIP)
    beside = _surface_near_tool(stored)
    assert beside > 100 and beside >= 0.98 * _surface_near_tool(
        projector.points(raw.depth_mm).points_mm
    )
    np.testing.assert_array_equal(frame.color, raw.color)  # the color image is kept whole


def test_frame_without_tool_changes_nothing_when_the_tool_is_out_of_the_picture(lowered):
    _bench, camera = lowered
    frame = camera.render(3, None)
    far = frame_without_tool(frame, camera.stage_from_camera, (500.0, 500.0, 60.0), ToolVolume())
    assert far is frame
