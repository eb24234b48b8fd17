"""Server-side picking: which stage-frame point a click in the browser means.

viser reports a click as a ray (origin and unit direction, world frame, metres); it
does not pick point clouds. The console's world frame is the stage frame shown in
metres, so a ray is scaled to mm and met against the live cloud: the hit is the
nearest point (along the ray) of those within a small cone around it. A click into a
small depth hole (or between the decimated cloud's points) looks again in a cone three
times as wide, so it picks the hole's rim; where the cloud has no points at all (a large
hole, no camera frame yet) the ray meets a fallback plane instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

MM_PER_M = 1000.0
CONE_RAD = 0.006  # a click's cone half-angle around its ray, rad
MIN_RADIUS_MM = 1.0  # the cone's radius near the origin, mm
WIDER = 3.0  # the second look into a depth hole widens the cone this much


@dataclass(frozen=True)
class Pick:
    """A picked point: stage frame, mm; ``source`` is ``"cloud"`` or ``"plane"``."""

    xyz_mm: tuple[float, float, float]
    source: str


class PickError(ValueError):
    """The click meets neither the cloud nor the fallback plane."""


def ray_to_mm(
    origin_m: tuple[float, float, float], direction: tuple[float, float, float]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """A viser ray (metres) as origin (3,) mm and unit direction (3,); refuses bad rays."""
    origin = np.asarray(origin_m, dtype=np.float64).reshape(-1) * MM_PER_M
    d = np.asarray(direction, dtype=np.float64).reshape(-1)
    if origin.shape != (3,) or d.shape != (3,):
        raise PickError("a click ray needs a 3-vector origin and direction")
    norm = float(np.linalg.norm(d))
    if not (np.all(np.isfinite(origin)) and math.isfinite(norm)) or norm < 1e-9:
        raise PickError("the click ray is not a finite, non-zero direction")
    return origin, d / norm


def pick_cloud(
    origin_mm: npt.NDArray[np.float64],
    direction: npt.NDArray[np.float64],
    points_mm: npt.NDArray[np.floating] | None,
    *,
    cone_rad: float = CONE_RAD,
    min_radius_mm: float = MIN_RADIUS_MM,
    depth_window_mm: float = 3.0,
) -> npt.NDArray[np.float64] | None:
    """The cloud point a ray hits, mm, or ``None``.

    Points within ``max(min_radius_mm, cone_rad * t)`` of the ray at distance ``t`` in
    front of the origin are candidates; the hit is the mean of those within
    ``depth_window_mm`` of the nearest one (so one noisy point does not decide it).
    """
    if points_mm is None or len(points_mm) == 0:
        return None
    p = np.asarray(points_mm, dtype=np.float64) - origin_mm
    t = p @ direction
    perp2 = np.einsum("ij,ij->i", p, p) - t * t
    reach = np.maximum(min_radius_mm, cone_rad * t)
    candidates = (t > 0) & (perp2 <= reach * reach)
    if not candidates.any():
        return None
    near = t[candidates].min()
    front = candidates & (t <= near + depth_window_mm)
    return np.asarray(points_mm, dtype=np.float64)[front].mean(axis=0)


def pick_plane(
    origin_mm: npt.NDArray[np.float64], direction: npt.NDArray[np.float64], z_mm: float
) -> npt.NDArray[np.float64] | None:
    """Where the ray meets the horizontal plane ``z = z_mm`` in front of it, or ``None``."""
    if abs(direction[2]) < 1e-9:
        return None
    t = (z_mm - origin_mm[2]) / direction[2]
    if t <= 0:
        return None
    return origin_mm + t * direction


def pick(
    origin_m: tuple[float, float, float],
    direction: tuple[float, float, float],
    points_mm: npt.NDArray[np.floating] | None,
    *,
    plane_z_mm: float = 0.0,
) -> Pick:
    """The stage-frame point (mm) a browser click means: the cloud, else the plane."""
    origin, d = ray_to_mm(origin_m, direction)
    hit = pick_cloud(origin, d, points_mm)
    if hit is None:
        hit = pick_cloud(
            origin, d, points_mm, cone_rad=WIDER * CONE_RAD, min_radius_mm=WIDER * MIN_RADIUS_MM
        )
    if hit is not None:
        return Pick((float(hit[0]), float(hit[1]), float(hit[2])), "cloud")
    hit = pick_plane(origin, d, plane_z_mm)
    if hit is None:
        raise PickError("the click is off the sample and the table (the ray points away from them)")
    return Pick((float(hit[0]), float(hit[1]), float(hit[2])), "plane")


def screen_ray(
    position_m: npt.ArrayLike,
    wxyz: npt.ArrayLike,
    fov_rad: float,
    aspect: float,
    screen_xy: tuple[float, float],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The ray (origin m, unit direction) through a screen position of a viser camera.

    ``screen_xy`` is in viser's convention: 0..1 from the top-left (OpenCV). viser's
    camera looks along its +Z with +Y down (OpenCV); ``fov_rad`` is vertical.
    """
    import viser.transforms as vtf

    u, v = screen_xy
    tan_half = math.tan(fov_rad / 2.0)
    d_camera = np.array([(2.0 * u - 1.0) * tan_half * aspect, (2.0 * v - 1.0) * tan_half, 1.0])
    rotation = vtf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    d = rotation @ d_camera
    return np.asarray(position_m, dtype=np.float64), d / np.linalg.norm(d)


def surface_heights(
    points_mm: npt.NDArray[np.floating] | None,
    xy_mm: npt.ArrayLike,
    *,
    radius_mm: float = 2.0,
    default_mm: float = 0.0,
    cell_mm: float = 1.0,
) -> npt.NDArray[np.float64]:
    """The top of the cloud around each of ``xy_mm`` (N, 2) mm: the highest cloud point
    (stage frame, mm) within about ``radius_mm`` of it in X/Y, (N,) mm; ``default_mm``
    where the cloud has no point that near (or there is no cloud).

    Overlays drawn a little above these heights stay above the cloud's surface, where a
    single drawing height would sink under a raised sample."""
    xy = np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2)
    out = np.full(len(xy), float(default_mm))
    if points_mm is None or len(xy) == 0:
        return out
    points = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    lo = xy.min(axis=0) - radius_mm - cell_mm
    hi = xy.max(axis=0) + radius_mm + cell_mm
    near = np.all((points[:, :2] >= lo) & (points[:, :2] <= hi), axis=1)
    near &= np.isfinite(points).all(axis=1)
    points = points[near]
    if len(points) == 0:
        return out
    shape = np.ceil((hi - lo) / cell_mm).astype(int) + 1
    cells = np.floor((points[:, :2] - lo) / cell_mm).astype(int)
    grid = np.full(tuple(shape), -np.inf)
    np.maximum.at(grid, (cells[:, 0], cells[:, 1]), points[:, 2])
    reach = int(np.ceil(radius_mm / cell_mm))
    centre = np.floor((xy - lo) / cell_mm).astype(int)
    best = np.full(len(xy), -np.inf)
    for dx in range(-reach, reach + 1):
        for dy in range(-reach, reach + 1):
            if (dx * dx + dy * dy) * cell_mm**2 > (radius_mm + cell_mm) ** 2:
                continue
            i = np.clip(centre[:, 0] + dx, 0, shape[0] - 1)
            j = np.clip(centre[:, 1] + dy, 0, shape[1] - 1)
            best = np.maximum(best, grid[i, j])
    found = np.isfinite(best)
    out[found] = best[found]
    return out
