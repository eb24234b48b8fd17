"""Deprojection and rigid/similarity transforms (millimetres, pinhole camera model).

Camera frame: RealSense convention, x right, y down, z forward (mm). A 4x4
``T_stage_from_camera`` maps camera-frame points to the stage frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numba
import numpy as np
import numpy.typing as npt


class CameraIntrinsics(Protocol):
    """Pinhole intrinsics, pixels (what ``hardware.interfaces.CameraIntrinsics`` holds)."""

    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def fx(self) -> float: ...
    @property
    def fy(self) -> float: ...
    @property
    def ppx(self) -> float: ...
    @property
    def ppy(self) -> float: ...
    @property
    def model(self) -> str: ...
    @property
    def coeffs(self) -> tuple[float, float, float, float, float]: ...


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


# -- distortion (the formulas of librealsense's rsutil.h, vectorised) ---------------------------

DISTORTION_MODELS = ("none", "inverse_brown_conrady", "brown_conrady")
"""Pixel models :func:`normalized_rays` handles (the D435i's color stream uses the first two)."""


def _undistort(
    x: npt.NDArray[np.float32], y: npt.NDArray[np.float32], model: str, coeffs: Sequence[float]
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    k1, k2, p1, p2, k3 = (np.float32(c) for c in coeffs)
    if model == "none" or not any(coeffs):
        return x, y
    one, two = np.float32(1), np.float32(2)
    xo, yo = x, y
    for _ in range(10):  # librealsense's fixed-point iteration count
        r2 = x * x + y * y
        icdist = one / (one + ((k3 * r2 + k2) * r2 + k1) * r2)
        if model == "inverse_brown_conrady":
            xq, yq = x / icdist, y / icdist
        else:
            xq, yq = x, y
        delta_x = two * p1 * xq * yq + p2 * (r2 + two * xq * xq)
        delta_y = two * p2 * xq * yq + p1 * (r2 + two * yq * yq)
        x = (xo - delta_x) * icdist
        y = (yo - delta_y) * icdist
    return x, y


def normalized_rays(intrinsics: CameraIntrinsics) -> npt.NDArray[np.float32]:
    """Per-pixel rays (H*W, 3) float32 in the camera frame with z = 1, row-major.

    A pixel (u, v) at depth z is at ``z * rays[v * W + u]``: what
    ``rs2_deproject_pixel_to_point`` computes, for the models in ``DISTORTION_MODELS``.
    """
    if intrinsics.model not in DISTORTION_MODELS:
        raise ValueError(
            f"distortion model {intrinsics.model!r} is not supported "
            f"(supported: {', '.join(DISTORTION_MODELS)})"
        )
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width].astype(np.float32)
    x = (u.ravel() - np.float32(intrinsics.ppx)) / np.float32(intrinsics.fx)
    y = (v.ravel() - np.float32(intrinsics.ppy)) / np.float32(intrinsics.fy)
    x, y = _undistort(x, y, intrinsics.model, intrinsics.coeffs)
    return np.stack([x, y, np.ones_like(x)], axis=1)


def project(
    points_camera_mm: npt.NDArray[np.floating], intrinsics: CameraIntrinsics
) -> npt.NDArray[np.float64]:
    """Pixel coordinates (N, 2) (u, v) of camera-frame points (N, 3) mm (no distortion;
    for ``inverse_brown_conrady`` with zero coefficients, as the D435i color stream)."""
    if intrinsics.model == "brown_conrady" and any(intrinsics.coeffs):
        raise ValueError("projecting through brown_conrady distortion is not supported")
    p = np.asarray(points_camera_mm, dtype=np.float64).reshape(-1, 3)
    if np.any(p[:, 2] <= 0):
        raise ValueError("cannot project points at or behind the camera (z <= 0)")
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    if intrinsics.model == "inverse_brown_conrady" and any(intrinsics.coeffs):
        k1, k2, p1, p2, k3 = intrinsics.coeffs
        r2 = x * x + y * y
        f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        xf, yf = x * f, y * f
        x = xf + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        y = yf + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return np.stack([x * intrinsics.fx + intrinsics.ppx, y * intrinsics.fy + intrinsics.ppy], 1)


# -- the per-frame pipeline -----------------------------------------------------------------------


class Cloud:
    """Points of one frame in the stage frame.

    ``points_mm`` (N, 3) float32 stage frame, mm (possibly a view; use
    ``np.ascontiguousarray`` before handing it to C code); ``pixels`` (N,) flat indices
    into the (H, W) image the points came from; ``colors`` (N, 3) uint8 RGB or ``None``.
    """

    def __init__(
        self,
        points_mm: npt.NDArray[np.float32],
        pixels: npt.NDArray[np.intp] | None = None,
        colors: npt.NDArray[np.uint8] | None = None,
        *,
        mask: npt.NDArray[np.bool_] | None = None,
    ) -> None:
        if pixels is None and mask is None:
            raise ValueError("a cloud needs its pixel indices or the pixel mask")
        self.points_mm = points_mm
        self.colors = colors
        self._pixels = pixels
        self._mask = mask

    @property
    def pixels(self) -> npt.NDArray[np.intp]:
        """Flat pixel index (N,) of each point (computed on first use)."""
        if self._pixels is None:
            assert self._mask is not None
            self._pixels = np.flatnonzero(self._mask)
        return self._pixels

    def __len__(self) -> int:
        return int(self.points_mm.shape[0])


@numba.njit(cache=True, nogil=True)
def _project_window(
    z: npt.NDArray[np.float32],
    lo: npt.NDArray[np.float32],
    hi: npt.NDArray[np.float32],
    rays: npt.NDArray[np.float32],
    origin: npt.NDArray[np.float32],
    v0: int,
    u0: int,
    width: int,
    points: npt.NDArray[np.float32],
    pixels: npt.NDArray[np.intp],
) -> int:
    """Writes ``origin + z * ray`` for every window pixel with ``lo <= z <= hi`` into
    ``points`` (N, 3) and its flat full-image index into ``pixels``; returns N."""
    n = 0
    for v in range(z.shape[0]):
        for u in range(z.shape[1]):
            d = z[v, u]
            if d >= lo[v, u] and d <= hi[v, u]:
                points[n, 0] = origin[0] + d * rays[0, v, u]
                points[n, 1] = origin[1] + d * rays[1, v, u]
                points[n, 2] = origin[2] + d * rays[2, v, u]
                pixels[n] = (v0 + v) * width + u0 + u
                n += 1
    return n


class CloudProjector:
    """Depth image -> stage-frame points, with everything frame-independent done once.

    The per-pixel rays are rotated into the stage frame once (``R @ ray``), so a frame
    costs one multiply-add per axis per kept pixel: ``p = t + z * (R @ ray)``. The crop
    box becomes a per-pixel depth interval once, by the slab test of each ray against the
    box, so cropping (and dropping holes, z = 0) is two comparisons on the depth, and only
    the rectangle of pixels whose rays meet the box is visited. One compiled pass over that
    rectangle tests, projects and compacts (numba; compiled on first use and cached on
    disk). Safe to call from several threads at once.
    """

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        stage_from_camera: npt.NDArray[np.floating],
        *,
        crop_box_mm: tuple[Sequence[float], Sequence[float]] | None = None,
        max_depth_mm: float = 10_000.0,
    ) -> None:
        """``stage_from_camera`` is the 4x4 transform (rigid or similarity, mm);
        ``crop_box_mm`` is (lower corner, upper corner) in the stage frame, mm."""
        transform = np.asarray(stage_from_camera, dtype=np.float64)
        if transform.shape != (4, 4) or not np.all(np.isfinite(transform)):
            raise ValueError(f"stage_from_camera must be a finite 4x4 matrix, got {transform}")
        self.intrinsics = intrinsics
        self.stage_from_camera = transform
        self.crop_box_mm = crop_box_mm
        self.shape = (intrinsics.height, intrinsics.width)
        rays = normalized_rays(intrinsics).astype(np.float64) @ transform[:3, :3].T
        origin = transform[:3, 3]
        lo_z = np.full(rays.shape[0], np.finfo(np.float32).tiny, dtype=np.float64)
        hi_z = np.full(rays.shape[0], max_depth_mm, dtype=np.float64)
        if crop_box_mm is not None:
            low = np.asarray(crop_box_mm[0], dtype=np.float64)
            high = np.asarray(crop_box_mm[1], dtype=np.float64)
            if low.shape != (3,) or high.shape != (3,) or np.any(high <= low):
                raise ValueError(
                    f"crop box must be two 3-vectors with lower < upper: {crop_box_mm}"
                )
            with np.errstate(divide="ignore", invalid="ignore"):
                for axis in range(3):
                    r = rays[:, axis]
                    a = (low[axis] - origin[axis]) / r
                    b = (high[axis] - origin[axis]) / r
                    near, far = np.minimum(a, b), np.maximum(a, b)
                    flat = r == 0  # parallel to the slab: all or nothing
                    inside = low[axis] <= origin[axis] <= high[axis]
                    near[flat] = -np.inf if inside else np.inf
                    far[flat] = np.inf if inside else -np.inf
                    lo_z = np.maximum(lo_z, near)
                    hi_z = np.minimum(hi_z, far)
        # Only the pixels whose ray meets the box can ever give a point: keep their
        # bounding rectangle, and work on that sub-image only.
        h, w = self.shape
        can = (lo_z <= hi_z).reshape(h, w)
        rows, cols = np.flatnonzero(can.any(axis=1)), np.flatnonzero(can.any(axis=0))
        if rows.size == 0:
            self._window = (0, 0, 0, 0)
        else:
            self._window = (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)
        v0, v1, u0, u1 = self._window

        def window(a: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
            return np.ascontiguousarray(a.reshape(-1, h, w)[:, v0:v1, u0:u1], dtype=np.float32)

        self._lo = window(lo_z)[0]
        self._hi = window(hi_z)[0]
        self._rays = window(rays.T)  # (3, h', w')
        self._origin = origin.astype(np.float32)
        self._capacity = (v1 - v0) * (u1 - u0)

    def points(
        self,
        depth_mm: npt.NDArray[np.floating],
        color: npt.NDArray[np.uint8] | None = None,
    ) -> Cloud:
        """The stage-frame cloud of a depth image (H, W) mm (0 = hole), cropped; with
        ``color`` (H, W, 3) the points carry their RGB."""
        if depth_mm.shape != self.shape:
            raise ValueError(f"depth image is {depth_mm.shape}, the intrinsics say {self.shape}")
        if color is not None and color.shape[:2] != self.shape:
            raise ValueError(f"color image is {color.shape}, the depth is {self.shape}")
        v0, v1, u0, u1 = self._window
        z = np.asarray(depth_mm, dtype=np.float32)[v0:v1, u0:u1]
        points = np.empty((self._capacity, 3), dtype=np.float32)
        pixels = np.empty(self._capacity, dtype=np.intp)
        n = _project_window(
            z, self._lo, self._hi, self._rays, self._origin, v0, u0, self.shape[1], points, pixels
        )
        cloud = Cloud(points[:n], pixels[:n])
        if color is not None:
            cloud.colors = np.take(color.reshape(-1, 3), cloud.pixels, axis=0)
        return cloud


STAGE_MARGIN_MM = 20.0
"""How far the stage-frame crop reaches past the X and Y travel on each side, mm."""
BELOW_TABLE_MM = 5.0
"""How far below the table plane (Z = 0) the crop reaches, mm."""


def stage_crop_box_mm(
    travel_mm: Sequence[float],
    *,
    margin_mm: float = STAGE_MARGIN_MM,
    below_mm: float = BELOW_TABLE_MM,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The stage-frame box (lower corner, upper corner), mm, that a camera cloud is
    cropped to, live and in review: the X and Y travel widened by ``margin_mm`` on each
    side, from ``below_mm`` under the table plane up to the Z travel (``travel_mm`` is
    the stage's X, Y, Z travel, mm). What lies above the travel (the tool's body, its
    bracket, the Z carriage) and off the table is left out. Pass it to
    ``CloudProjector(..., crop_box_mm=...)``."""
    tx, ty, tz = (float(t) for t in travel_mm)
    if not (tx > 0 and ty > 0 and tz > 0):
        raise ValueError(f"the stage travel must be positive on every axis, got {travel_mm}")
    return (-margin_mm, -margin_mm, -below_mm), (tx + margin_mm, ty + margin_mm, tz)


def voxel_decimate(cloud: Cloud, voxel_mm: float) -> Cloud:
    """One point per occupied ``voxel_mm`` cube (an arbitrary one of its points).

    No sorting: every point writes its index into a dense voxel grid and keeps itself
    when its write is the one that stuck, so the cost is linear in the points.
    """
    if voxel_mm <= 0:
        raise ValueError(f"voxel size must be > 0 mm, got {voxel_mm}")
    n = len(cloud)
    if n == 0:
        return cloud
    planar = cloud.points_mm.T  # (3, N) view: one row per axis
    scale = np.float32(1.0 / voxel_mm)
    cells = [np.floor((row - row.min()) * scale).astype(np.int64) for row in planar]
    dims = [int(c.max()) + 1 for c in cells]
    key = (cells[0] * dims[1] + cells[1]) * dims[2] + cells[2]
    order = np.arange(n, dtype=np.int64)
    if dims[0] * dims[1] * dims[2] <= 8 * n + 1_000_000:
        owner = np.empty(dims[0] * dims[1] * dims[2], dtype=np.int64)
        owner[key] = order
        kept = np.flatnonzero(owner[key] == order)
    else:  # a sparse, far-flung cloud: fall back to sorting
        kept = np.sort(np.unique(key, return_index=True)[1])
    colors = cloud.colors[kept] if cloud.colors is not None else None
    return Cloud(np.take(cloud.points_mm, kept, axis=0), cloud.pixels[kept], colors)


def deproject_pixel(intrinsics: CameraIntrinsics, u: float, v: float, z_mm: float) -> np.ndarray:
    """Camera-frame point (3,) mm of subpixel (u, v) at depth ``z_mm`` (as
    ``rs2_deproject_pixel_to_point``, for the models in ``DISTORTION_MODELS``)."""
    if intrinsics.model not in DISTORTION_MODELS:
        raise ValueError(f"distortion model {intrinsics.model!r} is not supported")
    x = np.array([(u - intrinsics.ppx) / intrinsics.fx], dtype=np.float32)
    y = np.array([(v - intrinsics.ppy) / intrinsics.fy], dtype=np.float32)
    x, y = _undistort(x, y, intrinsics.model, intrinsics.coeffs)
    return np.array([float(x[0]) * z_mm, float(y[0]) * z_mm, z_mm])
