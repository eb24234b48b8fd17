"""Boundary brackets and the ``bisect``/``straddle`` choices of the next probe.

A *bracket* is an edge of the usable probes' Delaunay triangulation whose ends read on
either side of the level; its *crossing* is where the probability, linear along the
edge, crosses the level (where ``analysis.maps.estimate_boundary`` puts the boundary).
``bisect_or_explore`` splits the widest bracket or explores the widest plausible gap,
both scored in mm less the travel cost; ``straddle`` maximises the straddle score.
Points are stage-frame mm.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from analysis.active.numerics import distances, move_times_s, normal_cdf
from analysis.active.state import SearchState

Brackets = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""Bracket lengths (E,) mm, crossings (E, 2) mm, inside ends (E, 2) mm, outside ends
(E, 2) mm."""


def bracket_edges(state: SearchState) -> Brackets:
    """The brackets of the usable probes: each one's length (E,) mm, its ``level``
    crossing (E, 2) mm, its end at or above the level and its end below it ((E, 2) mm
    each). Empty (E = 0) with fewer than three usable probes or all on one line."""
    from scipy.spatial import Delaunay, QhullError

    known = state.usable()
    empty = (np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)))
    if len(known) < 3:
        return empty
    points = state.points_xy_mm[known]
    values = np.array([state.values[i] for i in known], dtype=np.float64)
    try:
        triangles = Delaunay(points).simplices
    except QhullError:
        return empty  # all on one line so far
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    level = state.config.level
    above = values >= level
    edges = edges[above[edges[:, 0]] != above[edges[:, 1]]]
    if edges.shape[0] == 0:
        return empty
    a, b = points[edges[:, 0]], points[edges[:, 1]]
    va, vb = values[edges[:, 0]], values[edges[:, 1]]
    t = np.clip((level - va) / (vb - va), 0.0, 1.0)
    a_above = (va >= level)[:, None]
    return (
        np.hypot(*(b - a).T),
        a + t[:, None] * (b - a),
        np.where(a_above, a, b),
        np.where(a_above, b, a),
    )


def nearest_inside(state: SearchState, crossing: np.ndarray, length: float) -> int | None:
    """The free candidate nearest a bracket's ``crossing`` (2,) mm if it lies strictly
    inside the bracket (closer than half its ``length``, mm), else ``None``."""
    free = np.flatnonzero(state.available)
    if not free.size:
        return None
    gaps = np.hypot(*(state.candidates[free] - crossing).T)
    nearest = int(np.argmin(gaps + state.jitter[free]))
    if gaps[nearest] < length / 2.0 - 1e-9:  # strictly inside the bracket
        return int(free[nearest])
    return None


def bisect_or_explore(
    state: SearchState, traced_xy_mm: Sequence[tuple[float, float]], traced_reach_mm: float
) -> int:
    """Bisection of the widest boundary bracket, or exploration of the widest gap
    where the boundary may pass, both scored in mm (how far the boundary could be
    from where the probes put it) less the travel cost.

    Exploration skips candidates within ``traced_reach_mm`` (mm) of the crossings a
    trace found (``traced_xy_mm``): those stretches are bracketed already. Falls back
    to ``straddle``. At least one candidate must be free.
    """
    config = state.config
    candidates = state.candidates
    free = np.flatnonzero(state.available)
    here = np.asarray(state.points[-1]) if state.points else None
    unclassified = state.unclassified_xy_mm()

    def travel(points: np.ndarray) -> np.ndarray:
        if here is None or config.travel_weight_per_s <= 0:
            return np.zeros(points.shape[0])
        return config.travel_weight_per_s * move_times_s(here, points, config.motion)

    best_index, best_score = None, -np.inf
    lengths, crossings, _, _ = bracket_edges(state)
    wide = np.flatnonzero(lengths > config.bracket_mm + 1e-9)
    if wide.size:
        score = lengths[wide] / 2.0 - travel(crossings[wide])
        for edge, value in zip(wide[np.argsort(-score, kind="stable")], np.sort(score)[::-1]):
            if unclassified.shape[0] and (
                np.hypot(*(unclassified - crossings[edge]).T).min() < lengths[edge] / 2.0
            ):
                continue  # a probe there told nothing (no contact): leave this bracket
            split = nearest_inside(state, crossings[edge], float(lengths[edge]))
            if split is not None:
                best_index, best_score = split, float(value)
                break
    plausible = free[np.abs(state.mean[free] - config.level) <= config.kappa * state.std[free]]
    if plausible.size and traced_xy_mm:
        # the traced stretches are bracketed already: explore only away from them
        away = distances(candidates[plausible], np.array(traced_xy_mm)).min(axis=1)
        plausible = plausible[away > traced_reach_mm]
    if plausible.size:
        probed = state.points_xy_mm
        gap = np.full(plausible.size, np.inf)
        for start in range(0, probed.shape[0], 256):
            chunk = probed[start : start + 256]
            d = np.hypot(
                candidates[plausible, None, 0] - chunk[None, :, 0],
                candidates[plausible, None, 1] - chunk[None, :, 1],
            ).min(axis=1)
            gap = np.minimum(gap, d)
        doubt = 2.0 * normal_cdf(
            -np.abs(state.mean[plausible] - config.level) / np.maximum(state.std[plausible], 1e-12)
        )  # 1 on the surrogate's level line, towards 0 where it is sure
        score = gap * doubt - travel(candidates[plausible]) + state.jitter[plausible]
        k = int(np.argmax(score))
        if best_index is None or score[k] > best_score:
            best_index = int(plausible[k])
    return best_index if best_index is not None else straddle(state)


def straddle(state: SearchState) -> int:
    """The available candidate with the best straddle score ``kappa*std - |mean -
    level|`` (probability units) net of the travel cost from the last probe."""
    config = state.config
    score = config.kappa * state.std - np.abs(state.mean - config.level) + state.jitter
    if state.points and config.travel_weight_per_s > 0:
        here = np.asarray(state.points[-1])
        score = score - config.travel_weight_per_s * move_times_s(
            here, state.candidates, config.motion
        )
    score = np.where(state.available, score, -np.inf)
    return int(np.argmax(score))
