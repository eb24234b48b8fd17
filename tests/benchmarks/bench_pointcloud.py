"""Depth frame -> stage-frame point cloud: ours against pyrealsense2 and Open3D.

One run on the same frames (rendered by the simulated D435i on ``concentric`` with the
tool in view, 640x480): the median time per frame of

* ``ours_ms``: ``CloudProjector.points`` — deprojection, transform into the stage frame
  and the crop to the workspace box;
* ``rs_pointcloud_ms``: ``rs.pointcloud().calculate`` on the same depth as a z16 frame of
  a pyrealsense2 software device, plus a numpy transform into the stage frame (mm);
* ``open3d_ms``: ``PointCloud.create_from_depth_image`` plus ``transform``.

The anchors are the two libraries in the same run; ``speedup_vs_best`` is the faster of
them over ours (goal >= 3). ``sim_camera_fps`` is the simulated camera's frame rate with
the tool moving (goal >= 15). The tool's own points: ``tool_mask_ms`` tests the cropped
cloud against the tool's volume at the frame's tip (``app.bench.tool_mask.inside_tool``),
``tool_mask_full_frame_ms`` the uncropped cloud of every pixel, and ``tool_crop_feed_ms``
is what the live feed pays per frame (``app.recording.live.without_tool`` on the 1.5 mm decimated
cloud at the tip before and after the frame, here 1 mm apart, colors and pixels
compacted with the points). Goal: a small part of the 66 ms a frame has at 15 fps.
Prints one JSON line.

    .venv/bin/python tests/benchmarks/bench_pointcloud.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable

import numpy as np
import open3d as o3d
import pyrealsense2 as rs

from analysis.geometry import CloudProjector, voxel_decimate
from app.bench.tool_mask import ToolVolume, inside_tool
from app.recording.live import without_tool
from hardware.interfaces import StagePosition
from hardware.realsense_software import SoftwareD435i, depth_mm_to_z16
from hardware.sim.camera import SimCamera
from hardware.sim.scene import load_scene


def median_ms(work: Callable[[int], object], frames: int, repeats: int) -> float:
    """Median wall time of ``work(frame_index)`` over ``repeats`` passes of all frames, ms."""
    times = []
    for _ in range(repeats):
        for index in range(frames):
            start = time.perf_counter()
            work(index)
            times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def rs_depth_frames(depths_z16: list[np.ndarray], camera: SimCamera) -> list:
    """The depth images as pyrealsense2 depth frames from a software device."""
    device = SoftwareD435i(camera.intrinsics, fps=15)
    queue = rs.frame_queue(len(depths_z16) + 2, keep_frames=True)
    device.depth_sensor.open(device.depth_profile)
    device.depth_sensor.start(queue)
    frames = []
    for depth in depths_z16:
        device.inject(depth, None)
        frames.append(queue.wait_for_frame(2000).as_depth_frame())
    return frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and repeats")
    args = parser.parse_args()
    n_frames, repeats = (3, 3) if args.quick else (10, 10)

    scene = load_scene("concentric")
    camera = SimCamera(scene, seed=1)
    camera.render(0, None)  # the one-off static raycast is not part of the frame rate
    tips = [(60.0 + 8.0 * i, 80.0 + 4.0 * i, 40.0) for i in range(max(n_frames, 30))]
    start = time.perf_counter()
    frames = [camera.render(i, tips[i]) for i in range(len(tips))]
    sim_fps = len(tips) / (time.perf_counter() - start)
    frames = frames[:n_frames]

    pose = camera.stage_from_camera
    travel = scene.stage.travel_mm
    box = ((0.0, 0.0, -5.0), (travel[0], travel[1], travel[2]))
    projector = CloudProjector(camera.intrinsics, pose, crop_box_mm=box)
    depths = [f.depth_mm for f in frames]
    ours_points = [len(projector.points(d)) for d in depths]
    ours = median_ms(lambda i: projector.points(depths[i]), n_frames, repeats)

    z16 = [depth_mm_to_z16(d, 0.001) for d in depths]
    rs_frames = rs_depth_frames(z16, camera)
    pointcloud = rs.pointcloud()
    # metres -> mm folded into the rotation: the transform is one matmul and one add
    scaled_rotation_t = (1000.0 * pose[:3, :3]).T.astype(np.float32)
    translation = pose[:3, 3].astype(np.float32)

    def rs_cloud(i: int) -> np.ndarray:
        vertices = pointcloud.calculate(rs_frames[i]).get_vertices()
        metres = np.asanyarray(vertices).view(np.float32).reshape(-1, 3)
        return metres @ scaled_rotation_t + translation

    rs_ms = median_ms(rs_cloud, n_frames, repeats)

    k = camera.intrinsics
    o3d_intrinsics = o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.ppx, k.ppy)
    o3d_images = [o3d.geometry.Image(d) for d in z16]

    def open3d_cloud(i: int) -> o3d.geometry.PointCloud:
        cloud = o3d.geometry.PointCloud.create_from_depth_image(
            o3d_images[i], o3d_intrinsics, depth_scale=1.0, depth_trunc=10_000.0
        )
        return cloud.transform(pose)

    o3d_ms = median_ms(open3d_cloud, n_frames, repeats)

    volume = ToolVolume()
    clouds = [projector.points(d).points_mm for d in depths]
    mask_ms = median_ms(lambda i: inside_tool(clouds[i], tips[i], volume), n_frames, repeats)
    removed = [int(inside_tool(clouds[i], tips[i], volume).sum()) for i in range(n_frames)]
    full = CloudProjector(camera.intrinsics, pose)
    full_clouds = [full.points(d).points_mm for d in depths]
    full_mask_ms = median_ms(
        lambda i: inside_tool(full_clouds[i], tips[i], volume), n_frames, repeats
    )
    streamed = [voxel_decimate(projector.points(f.depth_mm, f.color), 1.5) for f in frames]
    moved = [
        {StagePosition(*tips[i]), StagePosition(tips[i][0] + 1.0, *tips[i][1:])}
        for i in range(n_frames)
    ]
    feed_ms = median_ms(lambda i: without_tool(streamed[i], moved[i], volume), n_frames, repeats)

    # the three agree on where the points are (same pixels, same pose)
    reference = rs_cloud(0)
    valid = z16[0].ravel() > 0
    ours_all = CloudProjector(k, pose).points(depths[0])
    disagreement = float(np.abs(ours_all.points_mm - reference[valid]).max())

    print(
        json.dumps(
            {
                "benchmark": "bench_pointcloud",
                "resolution": f"{k.width}x{k.height}",
                "frames": n_frames,
                "ours_ms": round(ours, 3),
                "rs_pointcloud_ms": round(rs_ms, 3),
                "open3d_ms": round(o3d_ms, 3),
                "speedup_vs_best": round(min(rs_ms, o3d_ms) / ours, 2),
                "ours_points_median": int(np.median(ours_points)),
                "max_disagreement_with_rs_mm": round(disagreement, 5),
                "sim_camera_fps": round(sim_fps, 1),
                "tool_mask_ms": round(mask_ms, 3),
                "tool_points_removed_median": int(np.median(removed)),
                "tool_mask_full_frame_ms": round(full_mask_ms, 3),
                "full_frame_points_median": int(np.median([len(c) for c in full_clouds])),
                "tool_crop_feed_ms": round(feed_ms, 3),
                "streamed_points_median": int(np.median([len(c) for c in streamed])),
                "goal_speedup_vs_best": 3,
                "goal_sim_camera_fps": 15,
                "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            }
        )
    )


if __name__ == "__main__":
    main()
