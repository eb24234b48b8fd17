"""Camera keyframes: stored as PNG with the job, exported as a stage-frame PLY cloud."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from analysis.geometry import deproject, transform_points
from analysis.planning import raster
from app.recording.bus import EventBus
from app.recording.export import export_session
from app.recording.jobs import Job, JobSpec, JobState, SessionWriter, Worker
from app.recording.session import Session, SessionReader
from hardware.interfaces import Camera, CameraIntrinsics, RgbdFrame
from hardware.sim.bench import SimBench

INTRINSICS = CameraIntrinsics(width=64, height=48, fx=60.0, fy=60.0, ppx=31.5, ppy=23.5)
# Straight down from 350 mm above the table centre: image x = +X, image y = -Y.
LOOKING_DOWN = np.array(
    [[1.0, 0, 0, 100.0], [0, -1.0, 0, 100.0], [0, 0, -1.0, 350.0], [0, 0, 0, 1.0]]
)


class PlaneCamera:
    """A camera seeing the bare table plane 350 mm away (a synthetic test double)."""

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return INTRINSICS

    def read_latest(self, max_age_s: float = 0.5) -> RgbdFrame:
        depth = np.full((48, 64), 350.0, dtype=np.float32)
        depth[0, 0] = 0.0  # a hole
        color = np.zeros((48, 64, 3), dtype=np.uint8)
        color[..., 0] = np.arange(64, dtype=np.uint8)[None, :] * 4
        return RgbdFrame(color, depth, INTRINSICS, time_s=1.0, frame_number=7, serial="TEST")


def test_deprojection_inverts_the_pinhole_model():
    depth = np.zeros((48, 64))
    depth[30, 40] = 500.0
    points, pixels = deproject(depth, 60.0, 60.0, 31.5, 23.5)
    assert pixels.tolist() == [30 * 64 + 40]
    assert points[0] == pytest.approx([(40 - 31.5) / 60 * 500, (30 - 23.5) / 60 * 500, 500])
    assert transform_points(LOOKING_DOWN, points)[0][2] == pytest.approx(-150.0)


def test_a_job_keeps_a_keyframe_and_exports_it_as_a_stage_frame_cloud(tmp_path):
    assert isinstance(PlaneCamera(), Camera)
    bench = SimBench("materials", seed=0)
    plan = raster(bench.scene.sample("tpu").center_xy_mm, 1, 1, 1.0)
    session = Session.create(tmp_path / "s", {})
    spec = JobSpec(plan=plan.to_dict())
    job_id = session.add_job("scan", spec.to_dict())
    bus = EventBus()
    SessionWriter(session, bus)
    worker = Worker(bench, bench.audio, bus, camera=PlaneCamera(), camera_to_stage=LOOKING_DOWN)
    assert worker.submit(Job(id=job_id, spec=spec)).wait(60) == JobState.COMPLETED
    worker.shutdown()
    session.close()

    ((_, frame, transform),) = SessionReader(tmp_path / "s").keyframes()
    assert frame.serial == "TEST" and frame.depth_mm[5, 5] == 350.0
    assert np.array_equal(transform, LOOKING_DOWN)
    (path,) = export_session(tmp_path / "s", "ply", tmp_path / "out")
    cloud = trimesh.load(path)
    assert len(cloud.vertices) == 64 * 48 - 1  # the hole is left out
    assert np.allclose(cloud.vertices[:, 2], 0.0, atol=1e-6)  # the table plane, Z = 0
    centre = cloud.vertices.mean(axis=0)
    assert centre[:2] == pytest.approx([100.0, 100.0], abs=3.0)
    assert cloud.colors[:, 0].max() > 200  # colours travel with the points


def test_a_session_recorded_without_a_camera_has_no_cloud_to_export(tmp_path):
    bench = SimBench("materials", seed=0)
    plan = raster(bench.scene.sample("tpu").center_xy_mm, 1, 1, 1.0)
    session = Session.create(tmp_path / "s", {})
    spec = JobSpec(plan=plan.to_dict())
    job_id = session.add_job("scan", spec.to_dict())
    bus = EventBus()
    SessionWriter(session, bus)
    worker = Worker(bench, bench.audio, bus)
    assert worker.submit(Job(id=job_id, spec=spec)).wait(60) == JobState.COMPLETED
    worker.shutdown()
    session.close()
    with pytest.raises(Exception, match="no camera keyframes"):
        export_session(tmp_path / "s", "ply", tmp_path / "out")
