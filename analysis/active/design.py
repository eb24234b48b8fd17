"""Where the active search may probe, and where it probes first.

``candidate_grid``: the candidate points, a square grid over the ROI clipped to the
workspace, on the stage resolution (stage frame, mm). ``initial_design``: the first
probes, spread over the region (a third along its edge, the rest a shifted Halton
sequence), snapped to candidates and put in nearest-neighbour order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon, box

from analysis.active.config import KIND, MAX_CANDIDATES, Config
from analysis.active.numerics import radical_inverse
from analysis.planning import PlanError, _roi_polygon


@dataclass(frozen=True)
class Candidates:
    """The candidate grid: points (M, 2) mm, their (row, column) in the bounding grid of
    ``shape`` (H, W) with axes ``x_mm`` (W,), ``y_mm`` (H,); the search region polygon
    (the ROI clipped to the workspace, stage frame, mm)."""

    points: np.ndarray
    rows: np.ndarray
    columns: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    region: Polygon


def candidate_grid(config: Config) -> Candidates:
    """The candidates of ``config``: every node of a ``grid_mm`` grid (aligned to the
    stage resolution) that lies in the ROI and the workspace. ``PlanError`` if the ROI
    is outside the workspace, holds no node, or the grid would exceed
    ``MAX_CANDIDATES`` nodes."""
    where = KIND
    roi = _roi_polygon(where, config.roi)
    space = config.workspace
    region = shapely.intersection(
        roi, box(space.x_mm[0], space.y_mm[0], space.x_mm[1], space.y_mm[1])
    )
    if region.is_empty or region.area <= 0:
        raise PlanError(f"{where}: the ROI lies outside the workspace")
    if not isinstance(region, Polygon):  # a non-convex ROI cut by the workspace edge
        region = max(getattr(region, "geoms", []), key=lambda g: g.area)
    res, grid = space.resolution_mm, config.grid_mm
    minx, miny, maxx, maxy = region.bounds
    x0 = math.ceil(minx / res - 1e-9) * res
    y0 = math.ceil(miny / res - 1e-9) * res
    nx = math.floor((maxx - x0) / grid + 1e-9) + 1
    ny = math.floor((maxy - y0) / grid + 1e-9) + 1
    if nx * ny > MAX_CANDIDATES:
        raise PlanError(
            f"{where}: a {nx} x {ny} candidate grid is too fine; use a grid above {grid:g} mm"
        )
    steps_per_cell = round(grid / res)
    xs = (round(x0 / res) + steps_per_cell * np.arange(nx)) * res
    ys = (round(y0 / res) + steps_per_cell * np.arange(ny)) * res
    gx, gy = np.meshgrid(xs, ys)
    inside = shapely.intersects_xy(region, gx, gy)
    rows, columns = np.nonzero(inside)
    if rows.size == 0:
        raise PlanError(f"{where}: the ROI holds no point of a {grid:g} mm grid; draw it larger")
    points = np.column_stack([xs[columns], ys[rows]])
    return Candidates(points, rows, columns, xs, ys, region)


def initial_design(
    grid: Candidates, count: int, min_spacing_mm: float, rng: np.random.Generator
) -> list[int]:
    """``count`` candidates (indices into ``grid.points``) spread over the region, in
    nearest-neighbour order (fewer if the region runs out of room).

    A third at equal arc length along the region's edge (from a seeded start), so the
    probes' hull covers the region; the rest from a Halton sequence (bases 2 and 3)
    shifted by a seeded random offset (a Cranley-Patterson rotation) over the region's
    bounding box, those inside it. Each point is snapped to the nearest candidate not
    within ``min_spacing_mm`` (mm) of one already chosen. Draws three numbers from
    ``rng``.
    """
    candidates = grid.points
    region = grid.region
    minx, miny, maxx, maxy = region.bounds
    offset = rng.uniform(0.0, 1.0, 3)
    spacing = min_spacing_mm - 1e-9
    chosen: list[int] = []
    free = np.ones(candidates.shape[0], dtype=bool)

    def take(point: np.ndarray) -> None:
        nonlocal free
        d = np.hypot(*(candidates - point).T)
        d[~free] = np.inf
        index = int(np.argmin(d))
        chosen.append(index)
        free &= np.hypot(*(candidates - candidates[index]).T) >= spacing

    # a third on the region's edge, so the probes' hull covers it ...
    edge = region.exterior
    on_edge = count // 3
    for k in range(on_edge):
        if free.any():
            at = (k + offset[2]) / on_edge * edge.length
            take(np.asarray(edge.interpolate(at).coords[0]))
    # ... the rest spread over it
    n = 0
    while len(chosen) < count and free.any() and n < 10_000 + 100 * count:
        n += 1
        u = (np.array([radical_inverse(n, 2), radical_inverse(n, 3)]) + offset[:2]) % 1.0
        point = np.array([minx + u[0] * (maxx - minx), miny + u[1] * (maxy - miny)])
        if shapely.intersects_xy(region, point[0], point[1]):
            take(point)
    if not chosen:
        return []
    order = [chosen[0]]
    rest = chosen[1:]
    while rest:
        last = candidates[order[-1]]
        gaps = [float(np.hypot(*(candidates[i] - last))) for i in rest]
        order.append(rest.pop(int(np.argmin(gaps))))
    return order
