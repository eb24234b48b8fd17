"""The point-cloud pipeline: deprojection as librealsense does it, crop, decimation."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pyrealsense2 as rs
import pytest

from analysis.geometry import (
    CloudProjector,
    normalized_rays,
    project,
    transform_points,
    voxel_decimate,
)
from hardware.interfaces import CameraIntrinsics
from hardware.realsense_software import _rs_intrinsics
from hardware.sim.scene import load_scene

D435I_COLOR = CameraIntrinsics(640, 480, 612.4, 610.6, 318.7, 241.2)
DISTORTED = (0.12, -0.07, 0.0015, -0.0021, 0.02)


@pytest.mark.parametrize(
    ("model", "coeffs"),
    [
        ("none", (0.0,) * 5),
        ("inverse_brown_conrady", (0.0,) * 5),
        ("inverse_brown_conrady", DISTORTED),
        ("brown_conrady", DISTORTED),
    ],
)
def test_deprojection_matches_librealsense_to_a_tenth_of_a_micron(model, coeffs):
    k = CameraIntrinsics(640, 480, 612.4, 610.6, 318.7, 241.2, model, coeffs)
    rng = np.random.default_rng(3)
    depth = rng.uniform(180.0, 900.0, size=(480, 640)).astype(np.float32)
    cloud = CloudProjector(k, np.eye(4)).points(depth)
    assert len(cloud) == 480 * 640
    intrinsics = _rs_intrinsics(k)
    for index in rng.choice(480 * 640, size=400, replace=False):
        v, u = divmod(int(index), 640)
        expected = rs.rs2_deproject_pixel_to_point(
            intrinsics, [float(u), float(v)], float(depth[v, u])
        )
        got = cloud.points_mm[np.flatnonzero(cloud.pixels == index)[0]]
        assert np.abs(got - np.asarray(expected)).max() < 1e-4


def test_projecting_a_deprojected_pixel_returns_it():
    rays = normalized_rays(D435I_COLOR)
    rng = np.random.default_rng(5)
    index = rng.choice(rays.shape[0], size=500, replace=False)
    z = rng.uniform(200.0, 800.0, size=500)
    points = rays[index].astype(np.float64) * z[:, None]
    pixels = project(points, D435I_COLOR)
    v, u = np.divmod(index, D435I_COLOR.width)
    assert np.abs(pixels - np.stack([u, v], axis=1)).max() < 1e-3


def test_projection_refuses_points_behind_the_camera():
    with pytest.raises(ValueError, match="behind the camera"):
        project(np.array([[0.0, 0.0, -5.0]]), D435I_COLOR)


def _naive_stage_points(depth, k, pose):
    v, u = np.mgrid[0 : k.height, 0 : k.width]
    z = depth.astype(np.float64)
    cam = np.stack([(u - k.ppx) / k.fx * z, (v - k.ppy) / k.fy * z, z], axis=-1).reshape(-1, 3)
    return transform_points(pose, cam), z.ravel() > 0


def test_transform_and_crop_keep_exactly_the_valid_points_inside_the_box():
    scene = load_scene("concentric")
    pose = scene.camera.camera_to_stage()
    rng = np.random.default_rng(11)
    depth = rng.uniform(250.0, 420.0, size=(480, 640)).astype(np.float32)
    depth[rng.random((480, 640)) < 0.05] = 0.0  # holes
    box = ([40.0, 40.0, -40.0], [160.0, 170.0, 60.0])
    cloud = CloudProjector(D435I_COLOR, pose, crop_box_mm=box).points(depth)
    naive, valid = _naive_stage_points(depth, D435I_COLOR, pose)
    low, high = np.asarray(box[0]), np.asarray(box[1])
    inside = valid & np.all((naive >= low) & (naive <= high), axis=1)
    margin = 1e-3  # float32 rounding on the faces of the box
    near_face = np.any((np.abs(naive - low) < margin) | (np.abs(naive - high) < margin), axis=1)
    kept = np.zeros(naive.shape[0], dtype=bool)
    kept[cloud.pixels] = True
    assert np.array_equal(kept[~near_face], inside[~near_face])
    assert 0.05 < inside.mean() < 0.9  # the box really cuts
    assert np.abs(cloud.points_mm - naive[cloud.pixels]).max() < 1e-3
    assert not np.any(depth.ravel()[cloud.pixels] == 0)


def test_colors_follow_their_points():
    rng = np.random.default_rng(2)
    depth = rng.uniform(300.0, 400.0, size=(480, 640)).astype(np.float32)
    depth[::3, ::5] = 0.0
    color = rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    cloud = CloudProjector(D435I_COLOR, np.eye(4)).points(depth, color)
    assert cloud.colors is not None
    assert np.array_equal(cloud.colors, color.reshape(-1, 3)[cloud.pixels])


def test_one_projector_serves_several_threads_at_once():
    """The live feed and a keyframe writer may share a projector."""
    rng = np.random.default_rng(5)
    depths = [rng.uniform(250.0, 420.0, size=(480, 640)).astype(np.float32) for _ in range(4)]
    for depth in depths:
        depth[rng.random((480, 640)) < 0.1] = 0.0
    projector = CloudProjector(D435I_COLOR, np.eye(4), crop_box_mm=([-80, -60, 0], [80, 60, 400]))
    alone = [projector.points(depth) for depth in depths]
    with ThreadPoolExecutor(max_workers=4) as pool:
        together = list(pool.map(projector.points, depths * 8))
    for index, cloud in enumerate(together):
        expected = alone[index % len(depths)]
        assert np.array_equal(cloud.pixels, expected.pixels)
        assert np.array_equal(cloud.points_mm, expected.points_mm)


def test_a_degenerate_crop_box_or_a_wrong_image_size_is_refused():
    with pytest.raises(ValueError, match="lower < upper"):
        CloudProjector(D435I_COLOR, np.eye(4), crop_box_mm=([0, 0, 0], [10, 0, 10]))
    with pytest.raises(ValueError, match="4x4"):
        CloudProjector(D435I_COLOR, np.eye(3))
    projector = CloudProjector(D435I_COLOR, np.eye(4))
    with pytest.raises(ValueError, match="intrinsics say"):
        projector.points(np.ones((240, 320), dtype=np.float32))


def test_voxel_decimation_keeps_one_point_per_occupied_voxel():
    rng = np.random.default_rng(8)
    depth = rng.uniform(300.0, 301.0, size=(480, 640)).astype(np.float32)
    cloud = CloudProjector(D435I_COLOR, np.eye(4)).points(depth)
    voxel = 2.0
    thin = voxel_decimate(cloud, voxel)
    low = cloud.points_mm.min(axis=0)
    cells_all = {tuple(c) for c in np.floor((cloud.points_mm - low) / voxel).astype(int)}
    cells_kept = [tuple(c) for c in np.floor((thin.points_mm - low) / voxel).astype(int)]
    assert len(cells_kept) == len(set(cells_kept)) == len(cells_all)
    assert len(thin) < len(cloud) / 2
    # every kept point is one of the originals, with its own pixel
    assert np.array_equal(
        thin.points_mm, cloud.points_mm[np.searchsorted(cloud.pixels, thin.pixels)]
    )
    with pytest.raises(ValueError, match="> 0"):
        voxel_decimate(cloud, 0.0)
