"""One station of the boundary tracer, and the geometry that places the next one.

``station`` finds where the boundary crosses a line (through a predicted crossing,
along the boundary's normal) to within the trace width, probing a few candidates (or
reusing earlier probes, ``pick``). ``predict_next`` predicts the next crossing from the
last ones; ``clip_to`` cuts a move at the region's edge. Stage frame, mm.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely

from analysis.active.config import (
    TRACE_FIT_POINTS,
    TRACE_MAX_STEPS,
    TRACE_PLAIN_STEPS,
    TRACE_PRIOR_RADIUS_MM,
    TRACE_REACH_MM,
    TRACE_SNAP,
    trace_width_mm,
)
from analysis.active.state import SearchState


@dataclass(frozen=True)
class Station:
    """What a station found: the ``crossing`` (2,) mm (``None`` if it found none),
    whether its last probe read inside, and the ``probes`` it made (0: it reused earlier
    probes only)."""

    crossing: np.ndarray | None
    last_inside: bool
    probes: int


def pick(
    state: SearchState,
    wanted: np.ndarray,
    normal: np.ndarray,
    tangent: np.ndarray,
    used: list[int],
    *,
    rim_only: bool = False,
) -> tuple[str, int] | None:
    """The point to probe for ``wanted`` (2,) mm: ``("probe", i)`` to reuse earlier
    classified probe i (not among ``used``), or ``("candidate", j)`` to probe free
    candidate j; whichever is closest within ``TRACE_SNAP`` trace widths (at least
    0.75 of the candidate grid), an offset along ``normal`` counting twice one along
    ``tangent`` (unit vectors (2,)); with ``rim_only`` only points on the region's
    edge. ``None`` if neither is near (off the region, or crowded by unclassified
    probes)."""
    config = state.config
    reach = max(TRACE_SNAP * trace_width_mm(config), 0.75 * config.grid_mm)
    best: tuple[float, str, int] | None = None
    for kind, points, ids in (
        ("probe", state.points_xy_mm, None),
        ("candidate", state.candidates, np.flatnonzero(state.available)),
    ):
        if ids is None:
            ids = np.array(
                [i for i in state.usable() if i not in used],
                dtype=np.int64,
            )
        if ids.size == 0:
            continue
        offsets = points[ids] - wanted
        near = np.hypot(*offsets.T) <= reach
        ids, offsets = ids[near], offsets[near]
        if rim_only and ids.size:
            rim = state.grid.region.exterior
            gaps = shapely.distance(rim, shapely.points(points[ids]))
            on = gaps <= 0.5 * config.workspace.resolution_mm
            ids, offsets = ids[on], offsets[on]
        if ids.size == 0:
            continue
        score = (offsets @ normal) ** 2 + 0.25 * (offsets @ tangent) ** 2
        if kind == "candidate":
            score = score + state.jitter[ids]
        k = int(np.argmin(score))
        if best is None or float(score[k]) < best[0]:
            best = (float(score[k]), kind, int(ids[k]))
    return None if best is None else (best[1], best[2])


def station(
    state: SearchState, point: np.ndarray, normal: np.ndarray, *, on_rim: bool = False
) -> Generator[int, None, Station]:
    """Find where the boundary crosses the line through ``point`` (2,) along ``normal``
    (unit (2,), inside to outside), both mm, to within the trace width w.

    A generator of candidate indices to probe; the caller records each probe in
    ``state`` before advancing it. The first probe is at ``point`` (the predicted
    crossing), the next one w further out if it was inside, w further in if it was
    outside; while the class has not flipped, further steps of w the same way (doubled
    after ``TRACE_PLAIN_STEPS``, at most ``TRACE_REACH_MM`` from ``point``), then
    bisection down to w. Steps are taken from where the last probe really was (the
    candidate grid moves it). Earlier probes close to a wanted point are reused. With
    ``on_rim`` (a station along the region's edge) only points on the edge are taken
    while there are any near. Returns the crossing (2,) mm, where P crosses the level
    linearly between the last probe on either side, and whether the last probe was
    inside; no crossing if a probe was unclassified, no candidate was near a wanted
    point, or the class never flipped.
    """
    config = state.config
    width = trace_width_mm(config)
    tangent = np.array([-normal[1], normal[0]])
    used: list[int] = []
    spent = 0

    def sample(offset: float) -> Generator[int, None, tuple[float, int] | None]:
        """Probe (or reuse) near ``point + offset * normal``: its real offset and
        index among the probes, ``None`` if there is none or it was unclassified."""
        nonlocal spent
        wanted = point + offset * normal
        choice = on_rim and pick(state, wanted, normal, tangent, used, rim_only=True)
        choice = choice or pick(state, wanted, normal, tangent, used)
        if choice is None:
            return None
        kind, index = choice
        if kind == "candidate":
            yield index
            spent += 1
            index = len(state.points) - 1
        used.append(index)
        if state.values[index] is None:
            return None
        return float((state.points_xy_mm[index] - point) @ normal), index

    def inside(index: int) -> bool:
        value = state.values[index]
        return value is not None and value >= config.level

    near = yield from sample(0.0)
    far: tuple[float, int] | None = None
    if near is not None:
        same = inside(near[1])
        way = 1.0 if same else -1.0  # outwards from the inside, inwards from outside
        jump = width
        for count in range(TRACE_MAX_STEPS):
            if count >= TRACE_PLAIN_STEPS:
                jump *= 2.0
            if abs(near[0] + way * jump) > TRACE_REACH_MM:
                break
            probe = yield from sample(near[0] + way * jump)
            if probe is None:
                break
            if inside(probe[1]) != same:
                far = probe
                break
            near = probe
        for _ in range(TRACE_MAX_STEPS):
            if far is None or abs(far[0] - near[0]) <= width * 1.05:
                break
            probe = yield from sample((far[0] + near[0]) / 2.0)
            if probe is None:
                break
            if inside(probe[1]) == same:
                near = probe
            else:
                far = probe
    if near is None or far is None:
        return Station(None, False, spent)
    a, b = state.points_xy_mm[near[1]], state.points_xy_mm[far[1]]
    va, vb = state.values[near[1]], state.values[far[1]]
    assert va is not None and vb is not None
    t = min(max((config.level - va) / (vb - va), 0.0), 1.0) if vb != va else 0.5
    return Station(a + t * (b - a), inside(used[-1]), spent)


def predict_next(
    points: np.ndarray, normal: np.ndarray, sign: float, ahead: float, width: float
) -> tuple[np.ndarray, np.ndarray]:
    """The next crossing ``ahead`` mm beyond the last of ``points`` ((K, 2) mm, in travel
    order) and the boundary's unit normal there (2,), oriented like ``normal``.

    From one crossing: along the tangent, ``sign`` times ``normal`` turned a quarter turn
    anticlockwise. From two: along the line through them. From more: the last
    ``TRACE_FIT_POINTS`` crossings, in a frame along their chord, are fitted with
    ``y = a + b x + k x²/2`` by least squares (each crossing is only known to within a
    trace ``width`` (mm), SD about 0.3 width; the curvature k has a prior SD of
    ``1/TRACE_PRIOR_RADIUS_MM``, so that three noisy points do not bend the path), and
    the prediction follows the circle of curvature k (at most a radian ahead) from the
    fitted last point along the fitted heading.
    """
    last = points[-1]
    if points.shape[0] == 1:
        direction = sign * np.array([-normal[1], normal[0]])
        return last + ahead * direction, normal
    recent = points[-TRACE_FIT_POINTS:]
    chord = recent[-1] - recent[0]
    along = chord / max(float(np.hypot(*chord)), 1e-12)
    left = np.array([-along[1], along[0]])
    offset, slope, curvature = 0.0, 0.0, 0.0
    if recent.shape[0] >= 3:
        x = (recent - last) @ along
        y = (recent - last) @ left
        design = np.column_stack([np.ones_like(x), x, x * x / 2.0])
        noise = 0.3 * width
        prior = np.diag([0.0, 0.0, (noise * TRACE_PRIOR_RADIUS_MM) ** 2])
        offset, slope, curvature = np.linalg.solve(design.T @ design + prior, design.T @ y)
        curvature = float(np.clip(curvature, -1.0 / ahead, 1.0 / ahead))
    start = last + offset * left
    heading = along + slope * left
    heading = heading / float(np.hypot(*heading))
    side = np.array([-heading[1], heading[0]])
    turn = curvature * ahead
    if abs(turn) < 1e-9:
        target, tangent = start + ahead * heading, heading
    else:
        target = start + (heading * math.sin(turn) + side * (1.0 - math.cos(turn))) / curvature
        tangent = heading * math.cos(turn) + side * math.sin(turn)
    across = np.array([tangent[1], -tangent[0]])
    return target, across if float(across @ normal) >= 0 else -across


def clip_to(region: Any, start: np.ndarray, end: np.ndarray) -> np.ndarray | None:
    """The last point (2,) of the segment from ``start`` towards ``end`` (mm) before it
    leaves ``region`` (a shapely polygon), or ``None`` if ``start`` is outside it."""
    from shapely.geometry import LineString, Point

    if not shapely.intersects_xy(region, start[0], start[1]):
        return None
    inside = shapely.intersection(LineString([tuple(start), tuple(end)]), region)
    if inside.is_empty:
        return None
    pieces = getattr(inside, "geoms", [inside])
    origin = Point(tuple(start))
    piece = min(pieces, key=lambda g: g.distance(origin))
    coordinates = shapely.get_coordinates(piece)
    far = coordinates[np.argmax(np.hypot(*(coordinates - start).T))]
    return np.asarray(far, dtype=np.float64)
