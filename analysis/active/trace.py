"""The boundary tracer of the ``trace`` acquisition: where a trace starts, how it
follows the boundary station by station, where it ends, and the refinement pass.

A trace starts from a short bracket (``trace_start``), puts a station on its crossing,
then walks both ways along the boundary (``follow``), a station every step mm, until it
closes (``joins``), reaches the region's edge (``edge_station``) or loses the boundary.
``refine`` then puts a station halfway between each two neighbouring crossings. The
tracer's own record is a ``TraceState``; the probes are in the ``SearchState``. All
points are stage-frame mm.
"""

from __future__ import annotations

import itertools
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely

from analysis.active.brackets import bracket_edges, nearest_inside
from analysis.active.config import (
    TRACE_EDGE_MARGIN_MM,
    TRACE_EDGE_MIN_COS,
    TRACE_FIRST_STEP_MM,
    TRACE_LENGTH_MARGIN,
    TRACE_MAX_COARSENING,
    TRACE_PROBES_PER_STATION,
    TRACE_START_PROBES,
    TRACE_START_WIDTHS,
    Config,
    trace_width_mm,
)
from analysis.active.numerics import distances
from analysis.active.state import SearchState
from analysis.active.station import clip_to, predict_next, station


@dataclass
class TraceState:
    """What the tracer found and tried.

    ``crossings``: where the stations found the boundary, mm, in the order found;
    ``station_probes``: the probes each station spent (0: it reused earlier probes);
    ``paths``: each trace's crossings (indices into ``crossings``) in order along the
    boundary, and whether it closed; ``dead``: bracket crossings (2,) mm a trace started
    from or could not start from (not tried again); ``refined_from``: the probes made
    when the refinement pass began (``None``: not yet); ``spacing_mm``: the station
    spacing of the last trace, mm.
    """

    crossings: list[tuple[float, float]] = field(default_factory=list)
    station_probes: list[int] = field(default_factory=list)
    paths: list[tuple[list[int], bool]] = field(default_factory=list)
    dead: list[np.ndarray] = field(default_factory=list)
    refined_from: int | None = None
    spacing_mm: float = 0.0

    def add_crossing(self, point: np.ndarray) -> int:
        """Keep a crossing (2,) mm; its index in ``crossings``."""
        self.crossings.append((float(point[0]), float(point[1])))
        return len(self.crossings) - 1


def trace_step_mm(config: Config, probes_made: int, level_length_mm: float) -> float:
    """The spacing of the stations along the boundary, mm: ``trace_step_mm`` (at least
    twice the width), coarser when the budget left after ``probes_made`` probes cannot
    trace the boundary at that spacing (``TRACE_PROBES_PER_STATION`` probes a station;
    the boundary's length taken as ``TRACE_LENGTH_MARGIN`` times the surrogate's level
    line, ``level_length_mm``, which smooths it), at most ``TRACE_MAX_COARSENING`` times
    coarser."""
    base = max(config.trace_step_mm, 2.0 * trace_width_mm(config))
    remaining = config.budget - probes_made - TRACE_START_PROBES
    if remaining <= 0:
        return TRACE_MAX_COARSENING * base
    length = TRACE_LENGTH_MARGIN * level_length_mm
    needed = length * TRACE_PROBES_PER_STATION / remaining
    return min(max(base, needed), TRACE_MAX_COARSENING * base)


def current_step_mm(state: SearchState) -> float:
    """``trace_step_mm`` for the search as it stands."""
    return trace_step_mm(state.config, len(state.points), state.level_length_mm)


def trace_start(
    state: SearchState, tracer: TraceState
) -> int | tuple[np.ndarray, np.ndarray] | None:
    """Where to start a trace: the shortest bracket (see ``bracket_edges``) farther than
    a station spacing from every crossing traced (or tried) so far. If it is at most
    ``TRACE_START_WIDTHS`` trace widths long, its crossing (2,) mm and the boundary's
    normal there (2,) (unit, from inside to outside); if longer, the candidate that
    bisects it; ``None`` if there is no such bracket. Brackets that cannot be narrowed
    are added to ``tracer.dead``."""
    lengths, crossings, inside, outside = bracket_edges(state)
    if lengths.size == 0:
        return None
    known = [np.asarray(c) for c in tracer.crossings] + tracer.dead
    reach = current_step_mm(state)
    eligible = np.ones(lengths.size, dtype=bool)
    if known:
        gaps = distances(crossings, np.array(known)).min(axis=1)
        eligible &= gaps > reach
    unclassified = state.unclassified_xy_mm()
    if unclassified.shape[0]:
        near = distances(crossings, unclassified).min(axis=1)
        eligible &= near >= lengths / 2.0  # a probe there told nothing
    short = TRACE_START_WIDTHS * trace_width_mm(state.config)
    for edge in np.flatnonzero(eligible)[np.argsort(lengths[eligible], kind="stable")]:
        if lengths[edge] <= short + 1e-9:
            return crossings[edge], normal_at(
                state.candidates, state.mean, crossings[edge], inside[edge], outside[edge]
            )
        split = nearest_inside(state, crossings[edge], float(lengths[edge]))
        if split is not None:
            return split
        tracer.dead.append(crossings[edge].copy())  # cannot narrow it: leave it
    return None


def normal_at(
    candidates: np.ndarray,
    mean: np.ndarray,
    point: np.ndarray,
    inside: np.ndarray,
    outside: np.ndarray,
) -> np.ndarray:
    """The boundary's unit normal (2,) at ``point`` (mm), from inside to outside: down
    the surrogate's ``mean`` (M,) at the ``candidates`` (M, 2) mm (a plane fitted to it
    within 2 mm), or along the bracket from ``inside`` to ``outside`` when the
    surrogate is flat there or disagrees."""
    along = outside - inside
    along = along / max(float(np.hypot(*along)), 1e-12)
    offsets = candidates - point
    near = np.hypot(*offsets.T) <= 2.0
    if near.sum() >= 6:
        design = np.column_stack([offsets[near], np.ones(int(near.sum()))])
        coefficients = np.linalg.lstsq(design, mean[near], rcond=None)[0]
        gradient = coefficients[:2]
        size = float(np.hypot(*gradient))
        if size > 1e-9:
            normal = -gradient / size
            if float(normal @ along) >= 0.3:
                return normal
    return along


def _measure(
    state: SearchState,
    tracer: TraceState,
    point: np.ndarray,
    normal: np.ndarray,
    *,
    on_rim: bool = False,
) -> Generator[int, None, np.ndarray | None]:
    """A ``station`` whose probes are counted in ``tracer.station_probes``; its
    crossing (2,) mm or ``None``."""
    found = yield from station(state, point, normal, on_rim=on_rim)
    tracer.station_probes.append(found.probes)
    return found.crossing


def trace(
    state: SearchState, tracer: TraceState, point: np.ndarray, normal: np.ndarray
) -> Generator[int, None, None]:
    """Trace the boundary from a bracket's crossing ``point`` (2,) mm with ``normal``
    (unit, inside to outside): a station there, then stations along the boundary one
    way, then the other way from the first station (see ``follow``). Adds the trace to
    ``tracer.paths`` (unless the first station found nothing)."""
    step = current_step_mm(state)
    tracer.spacing_mm = step
    tracer.dead.append(np.asarray(point, dtype=np.float64).copy())  # tried: not again
    first = yield from _measure(state, tracer, point, normal)
    if first is None:
        return
    path = [tracer.add_crossing(first)]
    yield from follow(state, tracer, path, normal, 1.0, step)
    path.reverse()
    yield from follow(state, tracer, path, normal, -1.0, step)
    ends = np.array([tracer.crossings[path[0]], tracer.crossings[path[-1]]])
    closed = len(path) > 2 and float(np.hypot(*(ends[1] - ends[0]))) < 1.5 * step
    tracer.paths.append((path, closed))


def follow(
    state: SearchState,
    tracer: TraceState,
    path: list[int],
    normal: np.ndarray,
    sign: float,
    step: float,
) -> Generator[int, None, None]:
    """Stations every ``step`` mm along the boundary beyond the last crossing of
    ``path`` (indices into ``tracer.crossings``, in travel order; extended in place).

    Each next crossing is predicted from the last ones (``predict_next``) and found by
    a station there. It stops when the prediction comes back within half a step of a
    crossing found before (the trace has closed or met another), after a last
    station at the region's edge, or after two stations in a row found nothing (the
    next tries once more, twice as far ahead).
    """
    failures = 0
    region = state.grid.region
    resolution = state.config.workspace.resolution_mm
    width = trace_width_mm(state.config)
    inner = shapely.buffer(region, -TRACE_EDGE_MARGIN_MM)
    while True:
        points = np.array([tracer.crossings[i] for i in path])
        # short steps while there are too few crossings to see the boundary bend
        ahead = min(step, TRACE_FIRST_STEP_MM * 2.0 ** (len(path) - 1)) * (failures + 1)
        target, normal = predict_next(points, normal, sign, ahead, width)
        if joins(tracer.crossings, path, target, step):
            return
        last = points[-1]
        final = on_rim = False
        if not shapely.intersects_xy(inner, target[0], target[1]):
            edge = edge_station(region, resolution, last, target, normal, inner, step)
            if edge is None:
                return
            target, normal, on_rim = edge
            final = True
        found = yield from _measure(state, tracer, target, normal, on_rim=on_rim)
        if found is None:
            failures += 1
            if failures >= 2 or final:
                return
            continue
        failures = 0
        path.append(tracer.add_crossing(found))
        if final:
            return


def edge_station(
    region: Any,
    resolution_mm: float,
    last: np.ndarray,
    target: np.ndarray,
    normal: np.ndarray,
    inner: Any,
    step: float,
) -> tuple[np.ndarray, np.ndarray, bool] | None:
    """The last station of a trace whose next crossing (``target`` (2,), mm) lies past
    the edge of ``region`` (shapely polygon, mm): where the move from the ``last``
    crossing leaves the region, with the edge's direction as the station's line and its
    probes on the edge (the flag ``True``), so that the crossing is measured on the edge
    itself and the boundary estimate is pinned there rather than left to the sparse
    probes along the edge. When the boundary runs along the edge (the cosine between
    the edge and ``normal`` below ``TRACE_EDGE_MIN_COS``), a station just inside it
    across the boundary, on the edge of ``inner`` (the region shrunk by
    ``TRACE_EDGE_MARGIN_MM``; flag ``False``); ``None`` for none (``last`` is on the
    edge already, within half a stage step ``resolution_mm``, or the station just
    inside would be closer than 0.4 ``step`` mm to it)."""
    rim = region.exterior
    if float(rim.distance(shapely.Point(*last))) <= 0.5 * resolution_mm:
        return None  # the last crossing is on the edge already
    end = clip_to(region, last, target)
    if end is not None:
        at = float(rim.project(shapely.Point(*end)))
        ahead = np.asarray(rim.interpolate(min(at + 0.05, rim.length)).coords[0])
        behind = np.asarray(rim.interpolate(max(at - 0.05, 0.0)).coords[0])
        along = ahead - behind
        size = float(np.hypot(*along))
        if size > 1e-9:
            along = along / size
            cosine = float(along @ normal)
            if abs(cosine) >= TRACE_EDGE_MIN_COS:
                return end, along if cosine > 0 else -along, True
    end = clip_to(inner, last, target)
    if end is None or float(np.hypot(*(end - last))) < 0.4 * step:
        return None
    return end, normal, False


def joins(
    crossings: list[tuple[float, float]], path: list[int], target: np.ndarray, step: float
) -> bool:
    """Whether the move from the path's last crossing to ``target`` (2,) mm passes within
    half a ``step`` (mm) of a crossing other than the path's last three (``path``:
    indices into ``crossings``)."""
    recent = set(path[-3:])
    others = [c for i, c in enumerate(crossings) if i not in recent]
    if not others:
        return False
    start = np.asarray(crossings[path[-1]])
    move = target - start
    length2 = float(move @ move)
    points = np.array(others)
    if length2 <= 0:
        gap = np.hypot(*(points - start).T)
    else:
        t = np.clip((points - start) @ move / length2, 0.0, 1.0)
        gap = np.hypot(*(points - (start + t[:, None] * move)).T)
    return bool(gap.min() < 0.5 * step)


def refine(state: SearchState, tracer: TraceState) -> Generator[int, None, None]:
    """The refinement pass, once every part of the boundary is traced: a station
    halfway between each two neighbouring crossings of every trace (on the chord's
    midpoint, across the chord), in order along the traces from the gap nearest the
    last probe, so that the boundary between stations is measured rather than bridged
    by the chord. The gaps are chosen before the first probe."""
    tracer.refined_from = len(state.points)
    candidates = state.candidates
    width = trace_width_mm(state.config)
    gaps: list[tuple[float, np.ndarray, np.ndarray]] = []
    for path, closed in tracer.paths:
        order = path + path[:1] if closed else path
        for i, j in itertools.pairwise(order):
            a, b = np.asarray(tracer.crossings[i]), np.asarray(tracer.crossings[j])
            chord = b - a
            length = float(np.hypot(*chord))
            if length < 2.0 * width:
                continue
            middle = (a + b) / 2.0
            normal = np.array([-chord[1], chord[0]]) / length
            nearest = int(np.argmin(np.hypot(*(candidates - middle).T)))
            ahead = int(np.argmin(np.hypot(*(candidates - middle - normal).T)))
            if state.mean[ahead] > state.mean[nearest]:
                normal = -normal  # inside to outside: down the surrogate's mean
            gaps.append((length, middle, normal))
    if gaps and state.points:
        here = np.asarray(state.points[-1])
        first = int(np.argmin([np.hypot(*(g[1] - here)) for g in gaps]))
        gaps = gaps[first:] + gaps[:first]  # along the traces, from the nearest gap
    for _, middle, normal in gaps:
        found = yield from _measure(state, tracer, middle, normal)
        if found is not None:
            tracer.add_crossing(found)
