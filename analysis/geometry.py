"""Deprojection and rigid/similarity transforms (millimetres, pinhole camera model).

Camera frame: RealSense convention, x right, y down, z forward (mm). A 4x4
``T_stage_from_camera`` maps camera-frame points to the stage frame.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def deproject(
    depth_mm: npt.NDArray[np.floating],
    fx: float,
    fy: float,
    ppx: float,
    ppy: float,
    *,
    stride: int = 1,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.intp]]:
    """Camera-frame points (N, 3) mm of the valid (non-zero) depth pixels, and their
    flat pixel indices (N,) into the (H, W) image; ``stride`` decimates rows and columns."""
    depth = np.asarray(depth_mm, dtype=np.float64)
    h, w = depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    z = depth[v, u]
    valid = z > 0
    u, v, z = u[valid], v[valid], z[valid]
    points = np.stack([(u - ppx) / fx * z, (v - ppy) / fy * z, z], axis=1)
    return points, (v * w + u).astype(np.intp)


def transform_points(
    transform: npt.NDArray[np.floating], points: npt.NDArray[np.floating]
) -> npt.NDArray[np.float64]:
    """Apply a 4x4 transform to (N, 3) points."""
    t = np.asarray(transform, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    return p @ t[:3, :3].T + t[:3, 3]
