"""Probability maps from classified probes, the boundary they imply, and its error.

Boundaries from any classified probes (``estimate_boundary``): the 0.5 line of one
class's probability, or the borders between the argmax regions of several classes, on a
grid, inside an ROI. Errors against the truth (``region_errors``, ``boundary_errors``):
the mean and Hausdorff boundary distance (mm) and the symmetric-difference area (mm²).

Radial interpolation (the paper's spokes): a point at polar (r, θ) about the spokes'
centre takes, on each of the two spokes around θ, the value linearly interpolated at
radius r along that spoke (held constant past its ends), then blends the two linearly
in angle. It reproduces every probe value exactly and stays between its neighbours.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import LineString, MultiLineString, MultiPoint, MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry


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


def triangulate(points_xy_mm: npt.ArrayLike) -> Any:
    """The Delaunay triangulation of probe positions (N, 2) mm, as a
    ``matplotlib.tri.Triangulation`` (scipy's Qhull builds it; matplotlib's trapezoid
    map finds the triangle of each grid point, fast even on a regular raster, where
    scipy's own point location degrades badly). Needs three probes not on one line."""
    import matplotlib.tri as mtri
    from scipy.spatial import Delaunay, QhullError

    points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
    if points.shape[0] < 3:
        raise MapError(f"a map needs at least 3 probes, got {points.shape[0]}")
    spread = points - points.mean(axis=0)
    if np.linalg.matrix_rank(spread, tol=1e-6) < 2:
        raise MapError("the probes lie on one line: a map needs an area")
    try:
        simplices = Delaunay(points).simplices
    except QhullError as error:
        raise MapError(f"the probes cannot be triangulated: {error}") from None
    triangulation = mtri.Triangulation(points[:, 0], points[:, 1], simplices)
    try:
        # built here, once: matplotlib refuses Qhull's near-flat slivers (a spoke's first
        # probes and one beside them) only when it first locates a point
        triangulation.get_trifinder()
    except RuntimeError as error:
        raise MapError(f"the probes' triangulation is degenerate ({error})") from None
    return triangulation


def interpolate_on(
    triangulation: Any, values: npt.ArrayLike, x_mm: npt.ArrayLike, y_mm: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """Piecewise-linear values (one per triangulated probe) at grid lines ``x_mm`` (W,)
    by ``y_mm`` (H,): (H, W), NaN outside the triangulation."""
    import matplotlib.tri as mtri

    value = np.asarray(values, dtype=np.float64).reshape(-1)
    if value.shape[0] != triangulation.x.shape[0]:
        raise MapError(f"{triangulation.x.shape[0]} probe positions but {value.shape[0]} values")
    gx, gy = np.meshgrid(np.asarray(x_mm, np.float64), np.asarray(y_mm, np.float64))
    out = mtri.LinearTriInterpolator(triangulation, value)(gx, gy)
    return np.ma.filled(out.astype(np.float64), np.nan)


def interpolated_map(
    points_xy_mm: npt.ArrayLike,
    values: npt.ArrayLike,
    *,
    step_mm: float = 0.5,
    triangulation: Any = None,
) -> GridMap:
    """Piecewise-linear interpolation of probe values (N,) at ``points_xy_mm`` (N, 2) over
    their Delaunay triangulation (``triangulate``; pass one to reuse it), on a grid of
    ``step_mm`` over their bounding box; NaN outside the probes' convex hull.

    Needs at least three probes not on one line.
    """
    points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
    value = np.asarray(values, dtype=np.float64).reshape(-1)
    if points.shape[0] != value.shape[0]:
        raise MapError(f"{points.shape[0]} probe positions but {value.shape[0]} values")
    tri = triangulation if triangulation is not None else triangulate(points)
    x, y = _grid_axes(points.min(axis=0), points.max(axis=0), step_mm)
    return GridMap(x, y, interpolate_on(tri, value, x, y))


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


# -- boundaries from any classified probes, and their error against the truth -------------------
#
# Frame and units: the stage frame, mm; areas in mm². A *domain* is the polygon the boundary is
# sought in (the ROI, or the probes' convex hull when none is given). A class *region* is the
# part of the domain where that class is the estimate: P(class) >= 0.5 for one class against
# the rest, or where it is the most probable class (argmax) when several are compared. The
# *boundary* is the border of the region inside the domain (the domain's own edge is not part
# of it). The same definitions serve estimates and the ground truth, so the errors compare
# like with like.

ProbabilityRow = Mapping[str, float] | None
"""One probe's classification: ``{class: probability}``, or ``None`` when it was not
classified (no contact, no model); unclassified probes are left out of maps."""


OUTVOTE_RADIUS_MM = 0.6
"""How close (mm) a second probe must be to outvote a lone reading (``outvoted_probes``):
a re-probe beside it, closer than the paper's 1 mm raster step and the active search's
0.7 mm trace width, so neither of those alone ever outvotes a probe."""
OUTVOTES = 2
"""Re-probes within ``OUTVOTE_RADIUS_MM`` that must contradict a lone reading to outvote
it (one on either side: a true reading near a boundary keeps one on its side)."""


def delaunay_neighbours(points_xy_mm: npt.ArrayLike) -> list[set[int]]:
    """Each probe's neighbours in the Delaunay triangulation of ``points_xy_mm`` (N, 2) mm;
    empty sets when fewer than three probes span an area."""
    from scipy.spatial import Delaunay, QhullError

    points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
    neighbours: list[set[int]] = [set() for _ in range(points.shape[0])]
    if points.shape[0] < 3 or np.linalg.matrix_rank(points - points.mean(axis=0), tol=1e-6) < 2:
        return neighbours
    try:
        triangles = Delaunay(points).simplices
    except QhullError:
        return neighbours
    for a, b in np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]):
        neighbours[int(a)].add(int(b))
        neighbours[int(b)].add(int(a))
    return neighbours


def lone_probes(points_xy_mm: npt.ArrayLike, sides: Sequence[object]) -> list[int]:
    """Probes (indices) whose side (``sides[i]``: e.g. whether P(class) >= 0.5, or the
    most probable class) differs from that of every one of their Delaunay neighbours, at
    least two of them: readings that nothing around them confirms."""
    neighbours = delaunay_neighbours(points_xy_mm)
    return [
        i
        for i, around in enumerate(neighbours)
        if len(around) >= 2 and all(sides[j] != sides[i] for j in around)
    ]


def outvoted_probes(
    points_xy_mm: npt.ArrayLike,
    sides: Sequence[object],
    *,
    radius_mm: float = OUTVOTE_RADIUS_MM,
    votes: int = OUTVOTES,
) -> list[int]:
    """Lone readings (``lone_probes``) that ``votes`` probes within ``radius_mm``
    contradict: a reading every neighbour disagrees with, probed again beside it (on
    both sides) with the neighbours' answer, is taken for a misreading. The maps leave
    such probes out (they stay in the session); a lone reading that nobody probed again,
    or that a re-probe confirmed, stays."""
    points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
    out = []
    for i in lone_probes(points, sides):
        gaps = np.hypot(*(points - points[i]).T)
        gaps[i] = np.inf
        if int((gaps <= radius_mm).sum()) >= votes:
            out.append(i)
    return out


@dataclass(frozen=True)
class EstimatedBoundary:
    """A boundary estimated from classified probes.

    ``domain`` is the polygon it was sought in (mm). ``regions`` maps each class to the
    shapely geometry (Polygon or MultiPolygon, mm) where it is the estimate, clipped to the
    domain; for a one-class boundary it holds that class only. ``lines`` are the boundary
    polylines (K, 2) mm inside the domain, longest first. ``fields`` are the interpolated
    probability grids per class (values everywhere on the domain's bounding box).
    ``outvoted`` are the indices (into the probes given) of the readings left out as
    misreadings (``outvoted_probes``).
    """

    domain: BaseGeometry
    regions: dict[str, BaseGeometry]
    lines: list[npt.NDArray[np.float64]]
    fields: dict[str, GridMap]
    outvoted: tuple[int, ...] = ()


@dataclass(frozen=True)
class BoundaryErrors:
    """How far an estimated boundary is from the true one.

    ``mean_mm``: the average symmetric boundary distance, mm: every point of both
    boundaries (sampled evenly along their length) is measured to the other boundary and
    the distances are averaged (arc-length weighted). ``hausdorff_mm``: the largest of those
    distances, mm. ``estimated_to_true_mm`` and ``true_to_estimated_mm`` are the two directed
    means, mm. ``symmetric_difference_mm2``: area of the domain where the estimated and the
    true region disagree, mm². ``estimated_length_mm`` and ``true_length_mm`` are the
    boundaries' lengths. When exactly one boundary is empty the distances are ``inf``;
    when both are, 0.
    """

    mean_mm: float
    hausdorff_mm: float
    estimated_to_true_mm: float
    true_to_estimated_mm: float
    symmetric_difference_mm2: float
    estimated_length_mm: float
    true_length_mm: float

    def as_dict(self) -> dict[str, float]:
        """The figures as a plain dict (JSON-ready; ``inf`` stays a float)."""
        return dict(self.__dict__)


def domain_polygon(
    roi_xy_mm: npt.ArrayLike | None = None, points_xy_mm: npt.ArrayLike | None = None
) -> Polygon:
    """The domain a boundary is sought in: the ROI polygon ((K, 2) mm) when given, else the
    convex hull of ``points_xy_mm`` ((N, 2) mm). ``MapError`` if it has no area."""
    if roi_xy_mm is not None:
        vertices = np.asarray(roi_xy_mm, dtype=np.float64).reshape(-1, 2)
        polygon = Polygon(vertices) if vertices.shape[0] >= 3 else Polygon()
        if not polygon.is_valid:
            polygon = shapely.make_valid(polygon)  # a polygon the caller drew badly
            polygon = max(
                (g for g in getattr(polygon, "geoms", [polygon]) if isinstance(g, Polygon)),
                key=lambda g: g.area,
                default=Polygon(),
            )
    else:
        points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
        hull = MultiPoint([tuple(p) for p in points]).convex_hull
        polygon = hull if isinstance(hull, Polygon) else Polygon()
    if polygon.is_empty or polygon.area <= 0:
        raise MapError("the boundary's domain (ROI or the probes' hull) has no area")
    return polygon


def probability_field(
    points_xy_mm: npt.ArrayLike,
    values: npt.ArrayLike,
    domain: BaseGeometry,
    *,
    step_mm: float = 0.25,
) -> GridMap:
    """Probe values (N,) at ``points_xy_mm`` (N, 2) interpolated onto a grid covering the
    bounding box of ``domain`` (plus one step), mm.

    Piecewise linear over the probes' Delaunay triangulation. Outside their convex hull
    each grid point takes the interpolated value at the nearest point of the hull's edge
    (the field is extended unchanged along the hull's normals, so no islands appear
    beyond it); when fewer than three probes span an area, the nearest probe's value. The
    field has a value everywhere (no NaN).
    """
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator
    from scipy.spatial import QhullError

    points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
    value = np.asarray(values, dtype=np.float64).reshape(-1)
    if points.shape[0] != value.shape[0]:
        raise MapError(f"{points.shape[0]} probe positions but {value.shape[0]} values")
    if points.shape[0] == 0:
        raise MapError("a probability field needs at least one classified probe")
    minx, miny, maxx, maxy = domain.bounds
    lo = np.array([minx, miny]) - step_mm
    hi = np.array([maxx, maxy]) + step_mm
    x, y = _grid_axes(lo, hi + step_mm, step_mm)
    gx, gy = np.meshgrid(x, y)
    nearest = NearestNDInterpolator(points, value)(gx, gy)
    field = np.asarray(nearest, dtype=np.float64)
    spread = points - points.mean(axis=0)
    if points.shape[0] >= 3 and np.linalg.matrix_rank(spread, tol=1e-6) == 2:
        try:
            interpolate = LinearNDInterpolator(points, value)
        except QhullError:
            return GridMap(x, y, field)  # degenerate triangulation: the nearest-probe field
        linear = np.asarray(interpolate(gx, gy), dtype=np.float64)
        outside = ~np.isfinite(linear)
        hull = MultiPoint([tuple(p) for p in points]).convex_hull
        if outside.any() and isinstance(hull, Polygon):
            ring = hull.exterior
            query = shapely.points(gx[outside], gy[outside])
            on_edge = shapely.get_coordinates(
                shapely.line_interpolate_point(ring, shapely.line_locate_point(ring, query))
            )
            centre = np.array([hull.centroid.x, hull.centroid.y])
            inward = on_edge + 1e-7 * (centre - on_edge)  # just inside the triangulation
            linear[outside] = np.asarray(interpolate(inward), dtype=np.float64).reshape(-1)
        field = np.where(np.isfinite(linear), linear, field)
    return GridMap(x, y, field)


def region_from_grid(grid: GridMap, domain: BaseGeometry, level: float = 0.5) -> BaseGeometry:
    """Where ``grid`` is at or above ``level`` (linear between grid points), clipped to
    ``domain``: a shapely (Multi)Polygon in mm, possibly empty. NaN cells count as below."""
    import contourpy

    if grid.x_mm.size < 2 or grid.y_mm.size < 2:
        return Polygon()
    z = np.ma.masked_invalid(grid.values)
    finite = grid.values[np.isfinite(grid.values)]
    if finite.size == 0 or float(finite.max()) < level:
        return Polygon()
    generator = contourpy.contour_generator(
        grid.x_mm, grid.y_mm, z, fill_type=contourpy.FillType.OuterOffset
    )
    filled = generator.filled(level, float(finite.max()) + 1.0)
    points_list, offsets_list = filled[0], filled[1]  # FillType.OuterOffset: 2 lists
    polygons = []
    for points, offsets in zip(points_list or [], offsets_list or []):
        if points is None or offsets is None:
            continue
        points = np.asarray(points, dtype=np.float64)
        offsets = np.asarray(offsets, dtype=np.int64)
        rings = [points[offsets[i] : offsets[i + 1]] for i in range(len(offsets) - 1)]
        rings = [r for r in rings if r.shape[0] >= 4]
        if not rings:
            continue
        polygon = Polygon(rings[0], rings[1:])
        if not polygon.is_valid:
            polygon = shapely.make_valid(polygon)
        polygons.append(polygon)
    if not polygons:
        return Polygon()
    region = shapely.intersection(shapely.unary_union(polygons), domain)
    return _areal(region)


def _areal(geometry: BaseGeometry) -> BaseGeometry:
    """Only the polygonal parts of ``geometry`` (intersections can leave lines and points)."""
    if isinstance(geometry, (Polygon, MultiPolygon)):
        return geometry
    parts = [g for g in getattr(geometry, "geoms", []) if isinstance(g, (Polygon, MultiPolygon))]
    return shapely.unary_union(parts) if parts else Polygon()


def region_border(region: BaseGeometry, domain: BaseGeometry) -> list[npt.NDArray[np.float64]]:
    """The border of ``region`` inside ``domain`` (the domain's own edge left out):
    polylines (K, 2) mm, longest first."""
    if region.is_empty:
        return []
    edge = domain.boundary.buffer(1e-7)
    inside = shapely.difference(region.boundary, edge)
    return _polylines(inside)


def _polylines(geometry: BaseGeometry) -> list[npt.NDArray[np.float64]]:
    merged = shapely.line_merge(geometry) if not geometry.is_empty else geometry
    lines = [
        np.asarray(g.coords, dtype=np.float64)
        for g in getattr(merged, "geoms", [merged])
        if isinstance(g, LineString) and not g.is_empty and g.length > 0
    ]
    return sorted(lines, key=lambda a: -float(np.linalg.norm(np.diff(a, axis=0), axis=1).sum()))


def estimate_boundary(
    points_xy_mm: npt.ArrayLike,
    probabilities: Sequence[ProbabilityRow],
    *,
    class_name: str | None = None,
    roi_xy_mm: npt.ArrayLike | None = None,
    step_mm: float = 0.25,
    level: float = 0.5,
) -> EstimatedBoundary:
    """The boundary implied by classified probes at ``points_xy_mm`` (N, 2) mm.

    ``probabilities[i]`` is probe i's ``{class: p}`` (``None``: unclassified, left out).
    With ``class_name`` the boundary is the ``level`` (0.5) line of P(class_name) on a grid
    of ``step_mm``; without it, the borders between the argmax regions of all the classes
    seen (the level 0 of P(c) − max over k≠c of P(k) for each class c; for two classes the
    same as P = 0.5). Probabilities are interpolated linearly over the probes' Delaunay
    triangulation (nearest probe outside their hull); see ``probability_field``. The
    boundary is sought in the ROI polygon ((K, 2) mm) or, without one, in the probes' hull.
    A class missing from a probe's row counts as probability 0 there. A lone reading
    that a probe beside it contradicts (``outvoted_probes``: the side of ``level``, or
    the most probable class) is left out, and listed in ``outvoted``.
    """
    points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
    if points.shape[0] != len(probabilities):
        raise MapError(f"{points.shape[0]} probe positions but {len(probabilities)} rows")
    keep = [i for i, row in enumerate(probabilities) if row]
    if not keep:
        raise MapError("no classified probes: nothing to find a boundary from")
    rows = [probabilities[i] or {} for i in keep]
    classes = sorted({c for row in rows for c in row})
    if class_name is not None:
        sides: list[object] = [float(row.get(class_name, 0.0)) >= level for row in rows]
    else:
        sides = [max(classes, key=lambda c, row=row: float(row.get(c, 0.0))) for row in rows]
    outvoted = outvoted_probes(points[keep], sides)
    if outvoted:
        dropped = set(outvoted)
        outvoted = [keep[i] for i in outvoted]
        rows = [row for k, row in enumerate(rows) if k not in dropped]
        keep = [i for k, i in enumerate(keep) if k not in dropped]
    points = points[keep]
    domain = domain_polygon(roi_xy_mm, points if roi_xy_mm is None else None)
    if class_name is not None:
        value = np.array([float(row.get(class_name, 0.0)) for row in rows])
        field = probability_field(points, value, domain, step_mm=step_mm)
        region = region_from_grid(field, domain, level)
        return EstimatedBoundary(
            domain,
            {class_name: region},
            region_border(region, domain),
            {class_name: field},
            tuple(outvoted),
        )
    if len(classes) < 2:
        raise MapError(f"only one class ({', '.join(classes)}) among the probes: no borders")
    table = np.array([[float(row.get(c, 0.0)) for c in classes] for row in rows])
    fields = {
        c: probability_field(points, table[:, k], domain, step_mm=step_mm)
        for k, c in enumerate(classes)
    }
    stack = np.stack([fields[c].values for c in classes])  # (C, H, W)
    regions: dict[str, BaseGeometry] = {}
    lines: list[npt.NDArray[np.float64]] = []
    found: BaseGeometry = LineString()
    template = fields[classes[0]]
    for k, c in enumerate(classes):
        others = np.delete(stack, k, axis=0).max(axis=0)
        margin = GridMap(template.x_mm, template.y_mm, stack[k] - others)
        regions[c] = region_from_grid(margin, domain, 0.0)
        for line in region_border(regions[c], domain):
            fresh = shapely.difference(LineString(line), found.buffer(step_mm * 1e-3))
            new = _polylines(fresh)
            lines.extend(new)
            if new:
                found = shapely.unary_union([found, *[LineString(n) for n in new]])
    lines.sort(key=lambda a: -float(np.linalg.norm(np.diff(a, axis=0), axis=1).sum()))
    return EstimatedBoundary(domain, regions, lines, fields, tuple(outvoted))


def _sample_lines(
    lines: Sequence[npt.ArrayLike], spacing_mm: float
) -> tuple[npt.NDArray[np.float64], float]:
    """Points every ``spacing_mm`` (at most) along each polyline, and the total length."""
    samples = []
    total = 0.0
    for line in lines:
        coords = np.asarray(line, dtype=np.float64).reshape(-1, 2)
        if coords.shape[0] < 2:
            continue
        geometry = LineString(coords)
        length = float(geometry.length)
        if length <= 0:
            continue
        total += length
        count = max(2, math.ceil(length / spacing_mm) + 1)
        at = shapely.line_interpolate_point(geometry, np.linspace(0.0, length, count))
        samples.append(shapely.get_coordinates(at))
    if not samples:
        return np.zeros((0, 2)), 0.0
    return np.concatenate(samples), total


def boundary_errors(
    estimated_lines: Sequence[npt.ArrayLike],
    true_lines: Sequence[npt.ArrayLike],
    *,
    estimated_region: BaseGeometry | None = None,
    true_region: BaseGeometry | None = None,
    spacing_mm: float = 0.05,
) -> BoundaryErrors:
    """Mean and Hausdorff boundary distance (mm) between two sets of polylines ((K, 2)
    mm), and the symmetric-difference area (mm²) of their regions when both are given
    (else NaN). Distances are measured from points every ``spacing_mm`` along each
    boundary to the other boundary's polylines (exact point-to-segment distances)."""
    if not spacing_mm > 0:
        raise MapError(f"the sampling spacing must be a positive number of mm, got {spacing_mm}")
    e_points, e_length = _sample_lines(estimated_lines, spacing_mm)
    t_points, t_length = _sample_lines(true_lines, spacing_mm)
    area = math.nan
    if estimated_region is not None and true_region is not None:
        area = float(shapely.symmetric_difference(estimated_region, true_region).area)
    if e_points.shape[0] == 0 or t_points.shape[0] == 0:
        both_empty = e_points.shape[0] == 0 and t_points.shape[0] == 0
        distance = 0.0 if both_empty else math.inf
        return BoundaryErrors(distance, distance, distance, distance, area, e_length, t_length)
    e_geometry = MultiLineString([np.asarray(line).reshape(-1, 2) for line in estimated_lines])
    t_geometry = MultiLineString([np.asarray(line).reshape(-1, 2) for line in true_lines])
    shapely.prepare(e_geometry)
    shapely.prepare(t_geometry)
    e_to_t = shapely.distance(shapely.points(e_points), t_geometry)
    t_to_e = shapely.distance(shapely.points(t_points), e_geometry)
    everything = np.concatenate([e_to_t, t_to_e])
    return BoundaryErrors(
        mean_mm=float(everything.mean()),
        hausdorff_mm=float(everything.max()),
        estimated_to_true_mm=float(e_to_t.mean()),
        true_to_estimated_mm=float(t_to_e.mean()),
        symmetric_difference_mm2=area,
        estimated_length_mm=e_length,
        true_length_mm=t_length,
    )


def region_errors(
    estimated_region: BaseGeometry,
    true_region: BaseGeometry,
    domain: BaseGeometry,
    *,
    spacing_mm: float = 0.05,
) -> BoundaryErrors:
    """``boundary_errors`` between two regions (shapely geometries, mm) compared inside
    ``domain``: both are clipped to it and their borders inside it are the boundaries."""
    estimated = _areal(shapely.intersection(estimated_region, domain))
    truth = _areal(shapely.intersection(true_region, domain))
    return boundary_errors(
        region_border(estimated, domain),
        region_border(truth, domain),
        estimated_region=estimated,
        true_region=truth,
        spacing_mm=spacing_mm,
    )
