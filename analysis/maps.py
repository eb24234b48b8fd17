"""Probability maps from classified probes, the boundary they imply, and its error.

Radial interpolation (the paper's spokes): a point at polar (r, θ) about the spokes'
centre takes, on each of the two spokes around θ, the value linearly interpolated at
radius r along that spoke (held constant past its ends), then blends the two linearly
in angle. It reproduces every probe value exactly and stays between its neighbours.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Spoke:
    """The probes along one spoke: angle (deg), radii (mm, increasing), values."""

    angle_deg: float
    radii_mm: npt.NDArray[np.floating]
    values: npt.NDArray[np.floating]


def spokes_from_plan(
    spoke_of_target: Sequence[int],
    radius_of_target_mm: Sequence[float],
    angles_deg: Sequence[float],
    values: Sequence[float],
) -> list[Spoke]:
    """Group per-target values into spokes; the centre (spoke -1) joins every spoke at r=0."""
    spoke_index = np.asarray(spoke_of_target)
    radius = np.asarray(radius_of_target_mm, dtype=np.float64)
    value = np.asarray(values, dtype=np.float64)
    centre = value[spoke_index == -1]
    out = []
    for k, angle in enumerate(angles_deg):
        mask = spoke_index == k
        r, v = radius[mask], value[mask]
        if centre.size:
            r = np.concatenate([[0.0], r])
            v = np.concatenate([[centre.mean()], v])
        order = np.argsort(r)
        out.append(Spoke(float(angle), r[order], v[order]))
    return out


def radial_map(
    center_xy_mm: tuple[float, float],
    spokes: Sequence[Spoke],
    points_xy_mm: npt.NDArray[np.floating],
) -> npt.NDArray[np.floating]:
    """Radially interpolated values at ``points_xy_mm`` (N, 2); shape (N,)."""
    if len(spokes) < 2:
        raise ValueError("radial interpolation needs at least two spokes")
    order = np.argsort([s.angle_deg % 360 for s in spokes])
    spokes = [spokes[i] for i in order]
    angles = np.array([s.angle_deg % 360 for s in spokes])
    d = np.asarray(points_xy_mm, dtype=np.float64) - np.asarray(center_xy_mm)
    r = np.hypot(d[:, 0], d[:, 1])
    theta = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360
    along = np.stack([np.interp(r, s.radii_mm, s.values) for s in spokes])  # (S, N)
    upper = np.searchsorted(angles, theta, side="right") % len(spokes)
    lower = (upper - 1) % len(spokes)
    span = (angles[upper] - angles[lower]) % 360
    span = np.where(span == 0, 360.0, span)
    weight = ((theta - angles[lower]) % 360) / span
    columns = np.arange(d.shape[0])
    return (1 - weight) * along[lower, columns] + weight * along[upper, columns]


def spoke_crossings(spokes: Sequence[Spoke], level: float = 0.5) -> list[float | None]:
    """Radius (mm) where each spoke's value first crosses ``level`` going outward."""
    out: list[float | None] = []
    for spoke in spokes:
        above = spoke.values >= level
        crossing = None
        for i in range(len(spoke.values) - 1):
            if above[i] != above[i + 1]:
                v0, v1 = spoke.values[i], spoke.values[i + 1]
                t = (level - v0) / (v1 - v0)
                crossing = float(
                    spoke.radii_mm[i] + t * (spoke.radii_mm[i + 1] - spoke.radii_mm[i])
                )
                break
        out.append(crossing)
    return out


def boundary_error_mm(
    estimated_xy_mm: npt.NDArray[np.floating], true_xy_mm: npt.NDArray[np.floating]
) -> tuple[float, float]:
    """Mean and maximum distance (mm) from estimated boundary points to the true boundary
    (a densely sampled closed polyline, (M, 2))."""
    truth = np.asarray(true_xy_mm, dtype=np.float64)
    a = truth
    b = np.roll(truth, -1, axis=0)
    distances = []
    for p in np.asarray(estimated_xy_mm, dtype=np.float64):
        ab = b - a
        t = np.clip(((p - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-12), 0, 1)
        nearest = a + t[:, None] * ab
        distances.append(float(np.min(np.hypot(*(nearest - p).T))))
    if not distances:
        raise ValueError("no estimated boundary points to compare")
    return float(np.mean(distances)), float(np.max(distances))


class MapError(ValueError):
    """A probability map cannot be made from these probes (too few, all on a line)."""


@dataclass(frozen=True)
class GridMap:
    """Values on a regular XY grid in the stage frame.

    ``x_mm`` (W,) and ``y_mm`` (H,) are the grid lines, mm; ``values`` is (H, W) with NaN
    where the probes say nothing (outside their hull or the spokes' reach).
    """

    x_mm: npt.NDArray[np.float64]
    y_mm: npt.NDArray[np.float64]
    values: npt.NDArray[np.float64]

    @property
    def step_mm(self) -> float:
        """Grid spacing, mm."""
        return float(self.x_mm[1] - self.x_mm[0]) if self.x_mm.size > 1 else 0.0


def _grid_axes(
    lo: npt.NDArray[np.float64], hi: npt.NDArray[np.float64], step_mm: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    if not np.isfinite(step_mm) or step_mm <= 0:
        raise MapError(f"the map's grid step must be a positive number of mm, got {step_mm}")
    counts = np.floor((hi - lo) / step_mm).astype(int) + 1
    if counts.prod() > 4_000_000:
        raise MapError(
            f"a {counts[0]} x {counts[1]} grid is too fine; use a step above {step_mm} mm"
        )
    return lo[0] + step_mm * np.arange(counts[0]), lo[1] + step_mm * np.arange(counts[1])


def interpolated_map(
    points_xy_mm: npt.ArrayLike, values: npt.ArrayLike, *, step_mm: float = 0.5
) -> GridMap:
    """Piecewise-linear interpolation of probe values (N,) at ``points_xy_mm`` (N, 2) over
    their Delaunay triangulation; NaN outside the probes' convex hull.

    Needs at least three probes not on one line.
    """
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import QhullError

    points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
    value = np.asarray(values, dtype=np.float64).reshape(-1)
    if points.shape[0] != value.shape[0]:
        raise MapError(f"{points.shape[0]} probe positions but {value.shape[0]} values")
    if points.shape[0] < 3:
        raise MapError(f"a map needs at least 3 probes, got {points.shape[0]}")
    spread = points - points.mean(axis=0)
    if np.linalg.matrix_rank(spread, tol=1e-6) < 2:
        raise MapError("the probes lie on one line: a map needs an area")
    x, y = _grid_axes(points.min(axis=0), points.max(axis=0), step_mm)
    try:
        interpolator = LinearNDInterpolator(points, value)
    except QhullError as error:
        raise MapError(f"the probes cannot be triangulated: {error}") from None
    gx, gy = np.meshgrid(x, y)
    return GridMap(x, y, np.asarray(interpolator(gx, gy), dtype=np.float64))


def radial_grid_map(
    center_xy_mm: tuple[float, float], spokes: Sequence[Spoke], *, step_mm: float = 0.5
) -> GridMap:
    """``radial_map`` on a grid covering the spokes; NaN beyond the longest spoke's reach
    in each direction (the paper's probability map)."""
    reach = max(float(s.radii_mm.max()) for s in spokes if s.radii_mm.size)
    center = np.asarray(center_xy_mm, dtype=np.float64)
    x, y = _grid_axes(center - reach, center + reach, step_mm)
    gx, gy = np.meshgrid(x, y)
    flat = np.stack([gx.ravel(), gy.ravel()], axis=1)
    values = np.asarray(radial_map(center_xy_mm, spokes, flat), dtype=np.float64)
    order = np.argsort([s.angle_deg % 360 for s in spokes])
    angles = np.array([spokes[i].angle_deg % 360 for i in order])
    ends = np.array([float(spokes[i].radii_mm.max()) for i in order])
    d = flat - center
    theta = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360
    limit = np.interp(theta, angles, ends, period=360.0)
    values[np.hypot(d[:, 0], d[:, 1]) > limit + 1e-9] = np.nan
    return GridMap(x, y, values.reshape(gx.shape))


def level_lines(grid: GridMap, level: float = 0.5) -> list[npt.NDArray[np.float64]]:
    """Where ``grid`` crosses ``level``: polylines (K, 2) in mm (closed ones repeat their
    first point), longest first. Empty when the level is never crossed."""
    import contourpy

    if grid.x_mm.size < 2 or grid.y_mm.size < 2:
        return []
    z = np.ma.masked_invalid(grid.values)
    generator = contourpy.contour_generator(grid.x_mm, grid.y_mm, z)
    lines = [np.asarray(line, dtype=np.float64) for line in generator.lines(level)]
    lines = [line for line in lines if line.shape[0] >= 2]
    lengths = [float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum()) for line in lines]
    return [lines[i] for i in np.argsort(lengths)[::-1]]
