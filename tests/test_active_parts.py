"""The parts of the active search, each on its own: the surrogate, the settings, the
candidate grid and initial design, the search state, brackets and bisection, the
tracer's stations and path, and the lone-reading checks."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Callable, Generator
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon, box

from analysis.active.brackets import bisect_or_explore, bracket_edges, nearest_inside, straddle
from analysis.active.config import (
    TRACE_EDGE_MARGIN_MM,
    TRACE_MAX_COARSENING,
    TRACE_REACH_MM,
    parse_config,
    trace_width_mm,
)
from analysis.active.design import candidate_grid, initial_design
from analysis.active.lone_readings import LoneReadingChecks, beside
from analysis.active.state import SearchState, boundary_uncertainty_mm, refit
from analysis.active.station import clip_to, predict_next, station
from analysis.active.surrogate import (
    SURROGATES,
    GaussianProcessSurrogate,
    make_surrogate,
    matern52,
    register_surrogate,
)
from analysis.active.trace import (
    TraceState,
    edge_station,
    joins,
    trace,
    trace_start,
    trace_step_mm,
)
from analysis.maps import OUTVOTE_RADIUS_MM
from analysis.planning import PlanError

ROOT = Path(__file__).resolve().parents[1]
Result = TypeVar("Result")
SQUARE = [(90.0, 90.0), (110.0, 90.0), (110.0, 110.0), (90.0, 110.0)]
BIG = [(80.0, 80.0), (120.0, 80.0), (120.0, 120.0), (80.0, 120.0)]


def params(**overrides):
    """Saved plan params as the builder writes them (the required ones filled in)."""
    base = {"roi_xy_mm": SQUARE, "class_name": "inner", "budget": 60}
    base.update(overrides)
    return base


def new_state(**overrides) -> SearchState:
    config = parse_config(params(**overrides))
    grid = candidate_grid(config)
    return SearchState.start(config, grid, np.zeros(grid.points.shape[0]))


def probe_at(state: SearchState, x: float, y: float, p: float | None) -> int:
    """Record a probe at the candidate nearest (x, y) reading P(inner) = p."""
    index = int(np.argmin(np.hypot(*(state.candidates - (x, y)).T)))
    probabilities = None if p is None else {"inner": p, "outer": 1.0 - p}
    state.record(index, {"probabilities": probabilities})
    return len(state.points) - 1


def drive(
    state: SearchState, moves: Generator[int, None, Result], inside: Callable[[float, float], bool]
) -> Result:
    """Run a generator of candidate indices to its end, recording a step-like reading
    (P = 1 where ``inside(x, y)``) for each; the generator's return value."""
    try:
        index = next(moves)
        while True:
            x, y = state.candidates[index]
            probe_at(state, x, y, 1.0 if inside(x, y) else 0.0)
            index = moves.send(None)
    except StopIteration as stop:
        return stop.value


# -- the surrogate ------------------------------------------------------------------------------


def test_the_gp_interpolates_its_probes_and_grows_unsure_away_from_them():
    gp = GaussianProcessSurrogate()
    x = np.array([[100.0, 100.0], [103.0, 100.0], [100.0, 104.0], [96.0, 97.0]])
    y = np.array([0.9, 0.1, 0.8, 0.2])
    gp.fit(x, y)
    mean, std = gp.predict(x)
    assert np.abs(mean - y).max() < 0.1  # within about the noise (0.05) of each reading
    assert std.max() < 0.1
    away = x[:1] + np.array([[0.0, -6.0], [0.0, -12.0], [0.0, -40.0]])
    _, sd_away = gp.predict(away)
    assert std[0] < sd_away[0] < sd_away[1] < sd_away[2]  # less sure far from the probes
    mean_far, sd_far = gp.predict(np.array([[100.0, 200.0]]))
    assert abs(mean_far[0] - 0.5) < 1e-3 and sd_far[0] > 0.49  # the prior, far away


def test_the_gp_sd_grows_monotonically_with_distance_from_one_probe():
    gp = GaussianProcessSurrogate(length_scales_mm=(5.0,))
    gp.fit(np.array([[0.0, 0.0]]), np.array([1.0]))
    distance = np.array([0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0])
    _, sd = gp.predict(np.column_stack([distance, np.zeros_like(distance)]))
    assert np.all(np.diff(sd) > 0)
    kernel = matern52(distance, 5.0)
    assert kernel[0] == 1.0 and np.all(np.diff(kernel) < 0)


def test_surrogates_are_registered_by_name_and_refused_when_bad():
    with pytest.raises(ValueError, match="already registered"):
        register_surrogate("gp")(GaussianProcessSurrogate)
    with pytest.raises(PlanError, match=r"unknown surrogate 'nope'; known: .*gp"):
        make_surrogate("nope")
    with pytest.raises(PlanError, match="length_scales_mm must be positive"):
        make_surrogate("gp", {"length_scales_mm": [-1.0]})

    @register_surrogate("test_parts_empty")  # pyright: ignore[reportArgumentType]
    class NoMethods:
        pass

    try:
        with pytest.raises(PlanError, match="has no fit/predict"):
            make_surrogate("test_parts_empty")
    finally:
        SURROGATES.pop("test_parts_empty", None)


# -- the settings -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"budget": -5}, "budget must be an integer >= 1, got -5"),
        ({"budget": 2.5}, "budget must be an integer >= 1"),
        ({"acquisition": "greedy"}, "acquisition must be one of trace, bisect, straddle"),
        ({"level": 1.0}, "level must be between 0 and 1"),
        ({"kappa": -1.0}, "kappa must be >= 0"),
        ({"tolerance_mm": math.inf}, "tolerance_mm must be finite"),
        ({"grid_mm": 0.001}, "grid 0.001 mm is below the stage resolution"),
        ({"bracket_mm": 0.1}, "bracket 0.1 mm is below the candidate grid"),
        ({"class_name": ""}, "class_name must be a class of the model"),
        ({"surrogate_params": [1, 2]}, "surrogate_params must be a dict"),
        ({"workspace": {"x_mm": (0.0, 1.0), "bogus": 1}, "motion": {"warp": 9}}, "bad workspace"),
    ],
)
def test_bad_settings_are_refused_with_a_message_naming_them(overrides, message):
    with pytest.raises(PlanError, match=message):
        parse_config(params(**overrides))


def test_settings_are_normalised():
    with pytest.raises(PlanError, match="missing class_name, budget"):
        parse_config({"roi_xy_mm": SQUARE})
    config = parse_config(params(budget=5, initial_probes=9, grid_mm=0.501))
    assert config.initial_probes == 5  # never more than the budget
    assert config.grid_mm == round(0.501 * 320) / 320  # a whole number of stage steps
    assert config.min_spacing_mm == config.grid_mm and config.bracket_mm == 2 * config.grid_mm
    assert trace_width_mm(parse_config(params(trace_width_mm=0.2, grid_mm=0.5))) == 0.5


# -- the candidate grid and the initial design --------------------------------------------------


def test_candidates_lie_in_the_roi_and_the_workspace_on_the_stage_resolution():
    roi = [(-6.0, 20.0), (14.0, 20.0), (14.0, 26.0), (4.0, 26.0), (4.0, 34.0), (-6.0, 34.0)]
    grid = candidate_grid(parse_config(params(roi_xy_mm=roi)))
    points = grid.points
    assert points.shape[0] > 100
    assert points[:, 0].min() >= 0.0  # the workspace starts at x = 0
    assert all(Polygon(roi).buffer(1e-9).covers(Point(p)) for p in points)
    assert np.allclose(points * 320.0, np.round(points * 320.0), atol=1e-6)
    assert grid.region.equals(Polygon(roi).intersection(box(0.0, 0.0, 200.0, 200.0)))
    with pytest.raises(PlanError, match="the ROI lies outside the workspace"):
        candidate_grid(parse_config(params(roi_xy_mm=[(210, 10), (220, 10), (220, 20)])))


@pytest.mark.parametrize("count", [1, 6, 12])
def test_the_initial_design_spreads_the_requested_count_over_the_region(count):
    config = parse_config(params(roi_xy_mm=BIG, min_spacing_mm=1.0))
    grid = candidate_grid(config)
    design = initial_design(grid, count, config.min_spacing_mm, np.random.default_rng(3))
    assert len(design) == count == len(set(design))
    points = grid.points[design]  # on candidates, so in the ROI and the workspace
    assert all(grid.region.buffer(1e-9).covers(Point(p)) for p in points)
    if count > 1:
        gaps = np.hypot(*(points[:, None] - points[None]).transpose(2, 0, 1))
        gaps[np.diag_indices_from(gaps)] = np.inf
        assert gaps.min() >= config.min_spacing_mm - 1e-9
        # visited in nearest-neighbour order
        for k in range(1, count):
            rest = np.hypot(*(points[k:] - points[k - 1]).T)
            assert rest[0] == rest.min()
    if count == 12:
        hull = shapely.MultiPoint([tuple(p) for p in points]).convex_hull
        assert hull.area > 0.5 * grid.region.area  # a third on the edge: the hull covers it
        again = initial_design(grid, count, config.min_spacing_mm, np.random.default_rng(3))
        other = initial_design(grid, count, config.min_spacing_mm, np.random.default_rng(4))
        assert again == design and other != design


def test_the_initial_design_stops_when_the_region_is_full():
    config = parse_config(params(roi_xy_mm=[(100, 100), (101, 100), (101, 101), (100, 101)]))
    grid = candidate_grid(config)  # 3 x 3 candidates, 0.5 mm apart
    design = initial_design(grid, 20, 0.9, np.random.default_rng(0))
    assert 1 <= len(design) < 9  # spacing 0.9 mm leaves room for only a few


# -- the search state ---------------------------------------------------------------------------


def test_a_probe_is_recorded_where_it_was_and_retires_its_neighbours():
    state = new_state(min_spacing_mm=1.2)
    index = int(np.argmin(np.hypot(*(state.candidates - (100.0, 100.0)).T)))
    state.record(index, {"probabilities": {"inner": 0.7, "outer": 0.3}})
    assert state.points == [(100.0, 100.0)] and state.values == [0.7]
    gaps = np.hypot(*(state.candidates - (100.0, 100.0)).T)
    assert not state.available[gaps < 1.2 - 1e-6].any() and state.available[gaps > 1.2].all()
    state.record(0, {"probabilities": None, "x_mm": 95.3, "y_mm": 95.1})
    assert state.points[-1] == (95.3, 95.1) and state.values[-1] is None
    assert state.usable() == [0] and state.unclassified_xy_mm().tolist() == [[95.3, 95.1]]
    with pytest.raises(PlanError, match=r"no class 'inner' \(its classes: a, b\)"):
        state.record(1, {"probabilities": {"a": 0.5, "b": 0.5}})


def test_refit_maps_the_probes_and_the_uncertainty_falls_as_they_agree():
    state = new_state(initial_probes=3)
    surrogate = GaussianProcessSurrogate()
    probe_at(state, 100.0, 100.0, None)
    refit(state, surrogate)  # fewer than the initial design: the prior
    assert np.allclose(state.mean, 0.5)
    for x in np.arange(90.0, 110.5, 2.5):
        for y in np.arange(90.0, 110.5, 2.5):
            probe_at(state, x, y, 0.95 if x < 100.0 else 0.05)
    refit(state, surrogate)
    left = state.candidates[:, 0] < 97.0
    assert state.mean[left].min() > 0.7 and state.mean[state.candidates[:, 0] > 103.0].max() < 0.3
    assert 15.0 < state.level_length_mm < 25.0  # the level line runs across the square
    assert state.uncertainty_mm < 1.0
    empty = new_state(initial_probes=2)
    probe_at(empty, 95.0, 95.0, None)
    probe_at(empty, 105.0, 95.0, None)
    with pytest.raises(PlanError, match="needs a model"):
        refit(empty, GaussianProcessSurrogate())


def test_the_uncertainty_is_the_misplaced_area_over_the_boundary_length():
    state = new_state()
    grid = state.grid
    x = state.candidates[:, 0]
    mean = np.where(x < 100.0, 1.0, 0.0)
    sure, length = boundary_uncertainty_mm(grid, mean, np.full(x.size, 1e-6), 0.5, 0.5)
    assert sure < 1e-9 and abs(length - 20.0) < 0.5
    unsure, _ = boundary_uncertainty_mm(grid, mean, np.full(x.size, 10.0), 0.5, 0.5)
    assert abs(unsure - 0.5 * 20.0 * 20.0 / length) < 1.0  # about half the square misplaced


# -- brackets and bisection ---------------------------------------------------------------------


def test_a_bracket_joins_an_inside_and_an_outside_probe_and_is_split_at_its_crossing():
    state = new_state()
    probe_at(state, 95.0, 100.0, 0.9)
    probe_at(state, 105.0, 100.0, 0.3)
    probe_at(state, 100.0, 108.0, 0.9)
    lengths, crossings, inside, outside = bracket_edges(state)
    assert lengths.size == 2
    assert sorted(map(tuple, inside.tolist())) == [(95.0, 100.0), (100.0, 108.0)]
    assert outside.tolist() == [[105.0, 100.0]] * 2  # the one probe below the level
    bottom = int(np.argmin(crossings[:, 1]))
    expected = 95.0 + (0.5 - 0.9) / (0.3 - 0.9) * 10.0  # P linear along the edge
    assert abs(crossings[bottom, 0] - expected) < 1e-9 and crossings[bottom, 1] == 100.0
    split = nearest_inside(state, crossings[bottom], float(lengths[bottom]))
    assert split is not None
    assert np.hypot(*(state.candidates[split] - crossings[bottom])) <= 0.5 / math.sqrt(2) + 1e-9
    assert nearest_inside(state, crossings[bottom], 0.3) is None  # too short to split
    # the map is sure everywhere, so nothing to explore: bisect the widest bracket
    state.mean = np.zeros(state.candidates.shape[0])
    state.std = np.full(state.candidates.shape[0], 1e-3)
    widest = int(np.argmax(lengths))
    chosen = bisect_or_explore(state, [], 0.0)
    assert np.hypot(*(state.candidates[chosen] - crossings[widest])) < 0.5


def test_no_bracket_without_both_sides_and_straddle_goes_where_the_map_is_unsure():
    state = new_state()
    for x, y in ((95.0, 95.0), (105.0, 95.0), (100.0, 105.0)):
        probe_at(state, x, y, 0.9)
    assert bracket_edges(state)[0].size == 0
    state.mean = np.zeros(state.candidates.shape[0])
    state.std = np.full(state.candidates.shape[0], 0.01)
    target = int(np.argmin(np.hypot(*(state.candidates - (92.0, 108.0)).T)))
    state.mean[target], state.std[target] = 0.5, 0.3
    assert straddle(state) == target
    state.available[target] = False
    assert straddle(state) != target


# -- the tracer ---------------------------------------------------------------------------------


def test_the_next_station_is_predicted_one_step_along_the_boundary():
    angles = np.arange(5) * 2.5 / 8.0  # crossings 2.5 mm apart on a circle of radius 8
    circle = np.column_stack([100.0 + 8.0 * np.cos(angles), 100.0 + 8.0 * np.sin(angles)])
    outward = circle[-1] - 100.0
    target, normal = predict_next(circle, outward / 8.0, 1.0, 2.5, 0.7)
    assert abs(np.hypot(*(target - circle[-1])) - 2.5) < 0.1  # one step ahead ...
    assert abs(np.hypot(*(target - 100.0)) - 8.0) < 0.2  # ... on the circle
    assert np.angle(complex(*(target - 100.0))) > angles[-1]  # onwards, not back
    radial = (target - 100.0) / np.hypot(*(target - 100.0))
    assert float(normal @ radial) > 0.99  # still inside to outside
    line = np.array([[0.0, 0.0], [1.0, 1.0]])
    ahead, _ = predict_next(line, np.array([1.0, -1.0]) / math.sqrt(2), 1.0, math.sqrt(2), 0.7)
    assert np.allclose(ahead, (2.0, 2.0))
    one, _ = predict_next(line[:1], np.array([1.0, 0.0]), -1.0, 2.0, 0.7)
    assert np.allclose(one, (0.0, -2.0))  # the tangent, the way ``sign`` says


def test_a_station_brackets_the_boundary_within_the_trace_width():
    state = new_state(budget=200)
    inside = lambda x, y: x < 100.3  # noqa: E731
    width = trace_width_mm(state.config)
    spent = []
    for start in (99.9, 101.4):  # predicted well (inside), and badly (outside)
        found = drive(state, station(state, np.array([start, 95.0]), np.array([1.0, 0.0])), inside)
        assert found.crossing is not None and abs(found.crossing[0] - 100.3) <= width
        spent.append(found.probes)
    assert spent[0] == 2 and spent[1] > 2  # a good prediction costs two probes
    probed = state.points_xy_mm
    assert np.abs(probed[:, 1] - 95.0).max() < 0.5
    assert np.abs(probed[:, 0] - 100.0).max() <= TRACE_REACH_MM + 1.0
    again = drive(state, station(state, np.array([100.0, 95.0]), np.array([1.0, 0.0])), inside)
    assert again.crossing is not None and again.probes == 0  # reuses the probes there
    nothing = drive(state, station(state, np.array([95.0, 105.0]), np.array([1.0, 0.0])), inside)
    assert nothing.crossing is None  # all inside within reach: the class never flips


def test_a_trace_goes_round_a_disc_and_closes():
    state = new_state(budget=300)
    tracer = TraceState()
    inside = lambda x, y: math.hypot(x - 100.0, y - 100.0) < 6.0  # noqa: E731
    drive(state, trace(state, tracer, np.array([106.0, 100.0]), np.array([1.0, 0.0])), inside)
    ((path, closed),) = tracer.paths
    assert closed and len(path) == len(tracer.crossings) >= 2 * math.pi * 6.0 / 2.5
    radii = np.hypot(*(np.array(tracer.crossings) - 100.0).T)
    assert np.abs(radii - 6.0).max() <= trace_width_mm(state.config)
    assert len(tracer.station_probes) >= len(path) and sum(tracer.station_probes) == len(
        state.points
    )
    # a new start is not offered where the boundary is traced already
    assert trace_start(state, tracer) is None


def test_a_trace_that_reaches_the_edge_ends_with_a_station_on_the_edge():
    region = Polygon(SQUARE)
    inner = region.buffer(-TRACE_EDGE_MARGIN_MM)
    last, target = np.array([100.0, 91.5]), np.array([100.0, 88.5])
    across = edge_station(region, 1 / 320, last, target, np.array([1.0, 0.0]), inner, 2.5)
    assert across is not None
    point, along, on_rim = across
    assert on_rim and np.allclose(point, (100.0, 90.0)) and np.allclose(along, (1.0, 0.0))
    # the boundary runs along the edge: a station just inside it instead
    running = edge_station(region, 1 / 320, last, target, np.array([0.0, -1.0]), inner, 2.5)
    assert running is not None and not running[2]
    assert abs(running[0][1] - (90.0 + TRACE_EDGE_MARGIN_MM)) < 1e-9
    on_edge = edge_station(region, 1 / 320, np.array([100.0, 90.0]), target, along, inner, 2.5)
    assert on_edge is None  # the trace is at the edge already
    assert clip_to(region, np.array([120.0, 100.0]), target) is None
    clipped = clip_to(region, np.array([100.0, 100.0]), np.array([100.0, 80.0]))
    assert clipped is not None and np.allclose(clipped, (100.0, 90.0))


def test_a_trace_joins_where_it_meets_an_earlier_crossing():
    crossings = [(0.0, 0.0), (2.5, 0.0), (5.0, 0.0), (7.5, 0.0), (10.0, 0.0)]
    path = [0, 1, 2, 3, 4]
    assert not joins(crossings, path, np.array([12.5, 0.0]), 2.5)
    assert joins([*crossings, (1.0, 1.0)], [5, 3, 4], np.array([0.0, 1.0]), 2.5)
    assert not joins(crossings[:3], [0, 1, 2], np.array([7.5, 0.0]), 2.5)  # only its own


def test_a_short_budget_spaces_the_stations_out_at_most_three_times():
    config = parse_config(params(budget=200))
    assert trace_step_mm(config, 10, 50.0) == config.trace_step_mm
    short = trace_step_mm(config, 180, 50.0)
    assert config.trace_step_mm < short <= TRACE_MAX_COARSENING * config.trace_step_mm
    assert trace_step_mm(config, 199, 50.0) == TRACE_MAX_COARSENING * config.trace_step_mm


# -- lone readings ------------------------------------------------------------------------------


def lattice_state() -> tuple[SearchState, int]:
    """Probes on a jittered 4 mm lattice over the big square, all reading outside but the
    one at the centre: a lone reading. The state and the lone probe's index."""
    state = new_state(roi_xy_mm=BIG)
    rng = np.random.default_rng(0)
    lone = -1
    for x in np.arange(84.0, 117.0, 4.0):
        for y in np.arange(84.0, 117.0, 4.0):
            dx, dy = rng.uniform(-0.6, 0.6, 2)
            at_centre = x == 100.0 and y == 100.0
            index = probe_at(state, x + (0 if at_centre else dx), y + (0 if at_centre else dy), 0.0)
            if at_centre:
                state.values[index], lone = 1.0, index
    return state, lone


def test_a_lone_misreading_is_probed_twice_beside_it_and_then_outvoted():
    state, lone = lattice_state()
    checks = LoneReadingChecks()
    moves = checks.moves(state)
    drive(state, moves, lambda x, y: False)  # the re-probes side with the neighbours
    assert checks.confirmations == [len(state.points) - 2, len(state.points) - 1]
    first, second = state.points_xy_mm[-2:] - state.points_xy_mm[lone]
    assert np.hypot(*first) <= OUTVOTE_RADIUS_MM and np.hypot(*second) <= OUTVOTE_RADIUS_MM
    assert float(first @ second) < 0  # on either side of it
    assert state.outvoted() == [lone] and lone not in state.usable()
    assert list(checks.moves(state)) == []  # checked once only


def test_a_lone_reading_that_a_re_probe_confirms_stays():
    state, lone = lattice_state()
    checks = LoneReadingChecks()
    drive(state, checks.moves(state), lambda x, y: math.hypot(x - 100.0, y - 100.0) < 1.0)
    assert len(checks.confirmations) == 1  # it agreed: no second re-probe
    assert state.outvoted() == [] and lone in state.usable()


def test_a_lone_reading_with_nowhere_free_beside_it_stands():
    state, lone = lattice_state()
    here = state.points_xy_mm[lone]
    state.available[np.hypot(*(state.candidates - here).T) <= OUTVOTE_RADIUS_MM] = False
    assert beside(state, here, None) is None
    checks = LoneReadingChecks()
    assert list(checks.moves(state)) == [] and checks.checked == {lone}
    assert state.outvoted() == []


# -- the package --------------------------------------------------------------------------------


def test_the_package_registers_the_plan_kind_when_planning_loads_its_plugins():
    code = (
        "from analysis.planning import PLAN_CLASSES, build_plan\n"
        "plan = build_plan('active', roi_xy_mm=[(0, 0), (10, 0), (10, 10)], "
        "class_name='a', budget=5)\n"
        "print(type(plan).__module__, type(plan).__name__, PLAN_CLASSES['active'].__name__)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["analysis.active.plan", "ActivePlan", "ActivePlan"]
