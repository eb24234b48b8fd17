"""Probe plans: geometry, order, validation, timing, saving and the step protocol."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from analysis.planning import (
    PLAN_BUILDERS,
    MotionModel,
    Plan,
    PlanError,
    Workspace,
    build_plan,
    polyline,
    raster,
    register_plan,
    spokes,
)

SQUARE = [(90.0, 90.0), (110.0, 90.0), (110.0, 110.0), (90.0, 110.0)]


def circle_like(center=(100.0, 100.0), radius=20.0, k=64) -> list[tuple[float, float]]:
    """A regular k-gon; with k a multiple of 8 it has vertices on all 8 spoke directions."""
    angles = 2 * math.pi * np.arange(k) / k
    return [(center[0] + radius * math.cos(a), center[1] + radius * math.sin(a)) for a in angles]


def steps_between(targets: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(targets, axis=0), axis=1)


# -- raster -------------------------------------------------------------------------------------


def test_raster_default_is_the_papers_10_by_10_at_1_mm_centred_on_the_centre():
    plan = raster((100.0, 80.0))
    assert plan.kind == "raster"
    assert plan.probe_count == 100
    assert plan.targets.shape == (100, 2)
    np.testing.assert_allclose(plan.targets.mean(axis=0), (100.0, 80.0), atol=1e-12)
    np.testing.assert_allclose(np.unique(plan.targets[:, 0]), 95.5 + np.arange(10))
    np.testing.assert_allclose(np.unique(plan.targets[:, 1]), 75.5 + np.arange(10))
    assert len({tuple(t) for t in plan.targets}) == 100
    assert plan.params == {"center_xy_mm": [100.0, 80.0], "n": 10, "m": 10, "step_mm": 1.0}


def test_raster_is_boustrophedon_so_every_move_is_one_step():
    plan = raster((100.0, 100.0))
    np.testing.assert_allclose(steps_between(plan.targets), 1.0)
    assert plan.travel_mm() == pytest.approx(99.0)
    # first row runs toward +X at the lowest Y, the second comes back
    assert plan.targets[0].tolist() == [95.5, 95.5]
    assert plan.targets[9].tolist() == [104.5, 95.5]
    assert plan.targets[10].tolist() == [104.5, 96.5]


def test_raster_n_columns_along_x_and_m_rows_along_y():
    plan = raster((50.0, 50.0), n=4, m=2, step_mm=2.5)
    assert plan.probe_count == 8
    assert np.ptp(plan.targets[:, 0]) == pytest.approx(7.5)
    assert np.ptp(plan.targets[:, 1]) == pytest.approx(2.5)
    np.testing.assert_allclose(steps_between(plan.targets), 2.5)


def test_raster_outside_the_workspace_names_the_first_bad_target():
    with pytest.raises(PlanError, match=r"raster: target 6 at \(200\.50, 95\.50\) mm") as err:
        raster((199.0, 100.0))
    assert "outside the workspace X 0..200 mm" in str(err.value)
    with pytest.raises(PlanError, match=r"target 0 at .* outside the workspace Y 0\.\.200 mm"):
        raster((100.0, 2.0))


def test_raster_step_below_the_stage_resolution_is_refused():
    with pytest.raises(PlanError, match=r"raster: step 0\.001 mm is below the stage resolution"):
        raster((100.0, 100.0), step_mm=0.001)
    assert raster((100.0, 100.0), step_mm=1 / 320).probe_count == 100


@pytest.mark.parametrize("kwargs", [{"n": 0}, {"m": -1}, {"n": 2.5}, {"n": True}])
def test_raster_needs_whole_positive_counts(kwargs):
    with pytest.raises(PlanError, match=r"raster: [nm] must be an integer >= 1"):
        raster((100.0, 100.0), **kwargs)


def test_raster_respects_a_custom_workspace():
    small = Workspace(x_mm=(0.0, 50.0), y_mm=(0.0, 50.0))
    with pytest.raises(PlanError, match=r"X 0\.\.50 mm"):
        raster((100.0, 25.0), workspace=small)


# -- spokes -------------------------------------------------------------------------------------


def spoke_geometry(plan: Plan):
    center = np.array(plan.params["center_xy_mm"])
    spoke = np.array(plan.params["spoke_of_target"])
    radius = np.array(plan.params["radius_of_target_mm"])
    angles = np.radians(plan.params["spoke_angles_deg"])
    return center, spoke, radius, angles


@pytest.mark.parametrize("roi", [SQUARE, circle_like()], ids=["square", "circle"])
def test_spoke_targets_lie_on_their_rays_at_the_recorded_radii(roi):
    plan = spokes(roi, n_spokes=8, step_mm=1.0, margin_mm=2.0)
    center, spoke, radius, angles = spoke_geometry(plan)
    np.testing.assert_allclose(center, (100.0, 100.0), atol=1e-9)
    np.testing.assert_allclose(plan.targets[0], center)
    assert spoke[0] == -1 and radius[0] == 0.0
    assert (spoke[1:] >= 0).all()
    np.testing.assert_allclose(np.degrees(angles), 45.0 * np.arange(8))
    for k, angle in enumerate(angles):
        rel = plan.targets[spoke == k] - center
        direction = np.array([math.cos(angle), math.sin(angle)])
        across = rel @ np.array([-direction[1], direction[0]])
        np.testing.assert_allclose(across, 0.0, atol=1e-9)
        np.testing.assert_allclose(rel @ direction, radius[spoke == k], atol=1e-9)
        assert sorted(radius[spoke == k]) == pytest.approx(1.0 + np.arange((spoke == k).sum()))


@pytest.mark.parametrize(
    ("roi", "edge_of"),
    [
        (SQUARE, lambda a: 10.0 / max(abs(math.cos(a)), abs(math.sin(a)))),
        (circle_like(), lambda a: 20.0),
    ],
    ids=["square", "circle"],
)
def test_each_spoke_ends_at_the_edge_plus_margin_within_one_step(roi, edge_of):
    step, margin = 1.0, 2.0
    plan = spokes(roi, step_mm=step, margin_mm=margin)
    _, spoke, radius, angles = spoke_geometry(plan)
    for k, angle in enumerate(angles):
        reach = edge_of(angle) + margin
        outermost = radius[spoke == k].max()
        assert reach - step < outermost <= reach + 1e-9
        assert plan.params["spoke_edge_mm"][k] == pytest.approx(edge_of(angle))


def test_spokes_alternate_outward_and_inward_so_travel_is_short():
    plan = spokes(circle_like(), n_spokes=8)
    _, spoke, radius, _ = spoke_geometry(plan)
    for k in range(8):
        r = radius[spoke == k]
        assert (np.diff(r) > 0).all() if k % 2 == 0 else (np.diff(r) < 0).all()
    assert list(spoke[1:]) == sorted(spoke[1:])  # spokes in angular order
    always_outward = np.lexsort((radius, spoke))
    outward_travel = steps_between(plan.targets[always_outward]).sum()
    assert plan.travel_mm() < 0.8 * outward_travel


def test_spokes_record_their_arguments_and_per_target_bookkeeping():
    plan = spokes(SQUARE, n_spokes=6, step_mm=0.5, margin_mm=1.0)
    p = plan.params
    assert (p["n_spokes"], p["step_mm"], p["margin_mm"]) == (6, 0.5, 1.0)
    assert p["roi_xy_mm"] == [list(v) for v in SQUARE]
    assert p["center_kind"] == "centroid"
    assert len(p["spoke_of_target"]) == len(p["radius_of_target_mm"]) == plan.probe_count
    assert len(p["spoke_angles_deg"]) == len(p["spoke_edge_mm"]) == 6


def test_spokes_bow_tie_is_self_intersecting():
    with pytest.raises(PlanError, match="spokes: ROI polygon is self-intersecting"):
        spokes([(90.0, 90.0), (110.0, 110.0), (110.0, 90.0), (90.0, 110.0)])


def test_spokes_collinear_roi_has_zero_area():
    with pytest.raises(PlanError, match=r"spokes: ROI polygon has zero area \(collinear"):
        spokes([(90.0, 90.0), (100.0, 100.0), (110.0, 110.0)])


def test_spokes_two_vertex_roi_is_refused():
    with pytest.raises(PlanError, match="spokes: ROI polygon needs at least 3 vertices, got 2"):
        spokes([(90.0, 90.0), (110.0, 110.0)])


def test_spokes_l_shaped_roi_uses_a_point_inside_when_the_centroid_is_outside():
    l_shape = [(50, 50), (70, 50), (70, 55), (55, 55), (55, 70), (50, 70)]
    plan = spokes(l_shape)
    cx, cy = plan.targets[0]
    assert plan.params["center_kind"] == "representative_point"
    assert 50 < cx < 70 and 50 < cy < 70 and (cx < 55 or cy < 55)  # inside the L
    # along +X the ray leaves the L at x = 70 in the bottom arm, at x = 55 in the left arm
    leaves_at = 70.0 if cy < 55 else 55.0
    assert plan.params["spoke_edge_mm"][0] == pytest.approx(leaves_at - cx)
    spoke, radius = np.array(plan.params["spoke_of_target"]), plan.params["radius_of_target_mm"]
    outermost = max(r for r, s in zip(radius, spoke) if s == 0)
    assert outermost == pytest.approx(math.floor(leaves_at - cx + 2.0), abs=1e-9)


def test_spokes_c_shaped_roi_works():
    c_shape = [(40, 40), (60, 40), (60, 45), (45, 45), (45, 55), (60, 55), (60, 60), (40, 60)]
    plan = spokes(c_shape, n_spokes=12, step_mm=0.5)
    assert plan.params["center_kind"] == "representative_point"
    cx, cy = plan.targets[0]
    in_bar = 40 < cx < 45 and 40 < cy < 60
    in_arm = 40 < cx < 60 and (40 < cy < 45 or 55 < cy < 60)
    assert in_bar or in_arm
    spoke = np.array(plan.params["spoke_of_target"])
    radius = np.array(plan.params["radius_of_target_mm"])
    assert set(spoke[1:]) == set(range(12))
    for k, edge in enumerate(plan.params["spoke_edge_mm"]):
        assert edge + 2.0 - 0.5 < radius[spoke == k].max() <= edge + 2.0 + 1e-9


def test_spokes_use_the_farthest_crossing_of_a_non_convex_roi():
    # a 40 x 20 block with a slot cut down from the top at x 25..27: the +X ray from the
    # centroid leaves at x = 25, re-enters at 27 and leaves for good at x = 40
    slotted = [(60, 90), (100, 90), (100, 110), (87, 110), (87, 95), (85, 95), (85, 110), (60, 110)]
    plan = spokes(slotted, margin_mm=2.0)
    assert plan.params["center_kind"] == "centroid"
    cx = plan.params["center_xy_mm"][0]
    assert cx < 85
    assert plan.params["spoke_edge_mm"][0] == pytest.approx(100 - cx)
    spoke = np.array(plan.params["spoke_of_target"])
    assert plan.targets[spoke == 0][:, 0].max() > 100.0


def test_spokes_near_the_workspace_edge_name_the_target_outside():
    with pytest.raises(PlanError, match=r"spokes: target \d+ at \(-?\d+\.\d\d, .* outside"):
        spokes([(1.0, 50.0), (10.0, 50.0), (10.0, 60.0), (1.0, 60.0)], margin_mm=3.0)


# -- polyline -----------------------------------------------------------------------------------


def test_polyline_10_mm_line_at_1_mm_has_11_stations_including_both_ends():
    plan = polyline([(100.0, 100.0), (110.0, 100.0)], spacing_mm=1.0)
    assert plan.probe_count == 11
    np.testing.assert_allclose(plan.targets[:, 0], 100.0 + np.arange(11))
    np.testing.assert_allclose(plan.targets[:, 1], 100.0)


def test_polyline_does_not_add_the_end_when_it_is_off_the_spacing():
    plan = polyline([(100.0, 100.0), (110.5, 100.0)], spacing_mm=1.0)
    assert plan.probe_count == 11
    assert plan.targets[-1].tolist() == [110.0, 100.0]


def test_polyline_offset_gives_left_right_pairs_straddling_the_line():
    plan = polyline([(100.0, 100.0), (110.0, 100.0)], spacing_mm=1.0, offset_mm=2.0)
    assert plan.probe_count == 22
    left, right = plan.targets[0::2], plan.targets[1::2]
    np.testing.assert_allclose(left[:, 1], 102.0)  # left of travel toward +X is +Y
    np.testing.assert_allclose(right[:, 1], 98.0)
    line = np.column_stack([100.0 + np.arange(11), np.full(11, 100.0)])
    np.testing.assert_allclose((left + right) / 2, line)
    np.testing.assert_allclose(np.linalg.norm(left - right, axis=1), 4.0)
    assert plan.params["side_of_target"][:4] == [1, -1, 1, -1]
    assert plan.params["station_of_target"][:4] == [0, 0, 1, 1]


def test_polyline_offset_pairs_are_symmetric_on_a_diagonal_line():
    start, end = np.array([50.0, 50.0]), np.array([56.0, 58.0])  # length 10
    plan = polyline([start, end], spacing_mm=2.0, offset_mm=2.0)
    direction = (end - start) / 10.0
    left, right = plan.targets[0::2], plan.targets[1::2]
    mid = (left + right) / 2
    np.testing.assert_allclose(mid, start + np.outer(2.0 * np.arange(6), direction), atol=1e-9)
    for pair_point, sign in ((left, 1.0), (right, -1.0)):
        rel = pair_point - mid
        np.testing.assert_allclose(rel @ direction, 0.0, atol=1e-9)
        cross = direction[0] * rel[:, 1] - direction[1] * rel[:, 0]
        np.testing.assert_allclose(cross, sign * 2.0, atol=1e-9)


def test_polyline_l_shape_keeps_stations_at_equal_arc_length():
    plan = polyline([(100.0, 100.0), (105.0, 100.0), (105.0, 107.0)], spacing_mm=1.5)
    arc = 1.5 * np.arange(9)  # 12 mm long: 0, 1.5, ..., 12
    expected = np.where(
        (arc <= 5.0)[:, None],
        np.column_stack([100.0 + arc, np.full(9, 100.0)]),
        np.column_stack([np.full(9, 105.0), 100.0 + arc - 5.0]),
    )
    np.testing.assert_allclose(plan.targets, expected, atol=1e-9)
    assert plan.params["arc_length_of_target_mm"] == pytest.approx(arc.tolist())
    assert plan.params["length_mm"] == pytest.approx(12.0)


def test_polyline_offset_at_a_corner_stays_at_the_offset_distance():
    plan = polyline([(100.0, 100.0), (105.0, 100.0), (105.0, 105.0)], spacing_mm=5.0, offset_mm=2.0)
    corner_left, corner_right = plan.targets[2], plan.targets[3]
    np.testing.assert_allclose(np.linalg.norm(corner_left - [105.0, 100.0]), 2.0)
    np.testing.assert_allclose((corner_left + corner_right) / 2, [105.0, 100.0], atol=1e-9)
    assert corner_left[0] < 105.0 and corner_left[1] > 100.0  # inside the left turn


@pytest.mark.parametrize(
    "vertices",
    [[(100.0, 100.0)], [(100.0, 100.0), (100.0, 100.0)], []],
    ids=["one", "same", "none"],
)
def test_polyline_needs_two_distinct_vertices(vertices):
    with pytest.raises(PlanError, match="polyline: needs at least 2 distinct vertices"):
        polyline(vertices)


def test_polyline_consecutive_duplicate_vertices_are_a_zero_length_segment():
    with pytest.raises(PlanError, match=r"vertices 1 and 2 coincide at \(105\.00, 100\.00\) mm"):
        polyline([(100.0, 100.0), (105.0, 100.0), (105.0, 100.0), (105.0, 110.0)])


def test_polyline_spacing_below_resolution_and_negative_offset_are_refused():
    line = [(100.0, 100.0), (110.0, 100.0)]
    with pytest.raises(
        PlanError, match=r"polyline: spacing 0\.001 mm is below the stage resolution 0\.003125 mm"
    ):
        polyline(line, spacing_mm=0.001)
    with pytest.raises(PlanError, match=r"polyline: offset -1 mm is negative"):
        polyline(line, offset_mm=-1.0)


def test_polyline_offset_outside_the_workspace_is_refused():
    with pytest.raises(PlanError, match=r"polyline: target 1 at \(10\.00, -1\.00\) mm"):
        polyline([(10.0, 1.0), (20.0, 1.0)], offset_mm=2.0)


# -- timing -------------------------------------------------------------------------------------


def test_move_time_is_zero_for_no_move_and_trapezoidal_for_a_long_one():
    model = MotionModel()
    assert model.move_time_s((10.0, 10.0), (10.0, 10.0)) == 0.0
    assert model.move_time_s((0.0, 0.0), (100.0, 0.0)) == pytest.approx(100 / 25 + 25 / 200)


def test_move_time_is_triangular_for_a_short_move_and_set_by_the_slower_axis():
    model = MotionModel()
    # 1 mm is shorter than v²/a = 3.125 mm: the axis never reaches full speed
    assert model.move_time_s((0.0, 0.0), (1.0, 0.0)) == pytest.approx(2 * math.sqrt(1 / 200))
    assert model.move_time_s((0.0, 0.0), (1.0, 100.0)) == pytest.approx(4.125)
    assert model.move_time_s((0.0, 0.0), (-100.0, 1.0)) == pytest.approx(4.125)


def test_plan_duration_is_moves_plus_one_probe_cycle_per_target():
    model = MotionModel(probe_s=2.0)
    targets = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 1.0]])
    expected = 4.125 + 2 * math.sqrt(1 / 200) + 3 * 2.0
    assert model.plan_duration_s(targets) == pytest.approx(expected)
    assert model.plan_duration_s(targets[:1]) == pytest.approx(2.0)
    assert model.plan_duration_s(np.zeros((0, 2))) == 0.0


def test_estimated_duration_grows_with_probe_count_and_with_travel():
    small, large = raster((100.0, 100.0), n=5, m=5), raster((100.0, 100.0))
    assert large.estimated_duration_s() > small.estimated_duration_s()
    tight, wide = raster((100.0, 100.0), step_mm=1.0), raster((100.0, 100.0), step_mm=5.0)
    assert wide.estimated_duration_s() > tight.estimated_duration_s()
    model = MotionModel()
    assert tight.estimated_duration_s(model) == pytest.approx(
        100 * model.probe_s + 99 * model.move_time_s((0.0, 0.0), (1.0, 0.0))
    )


# -- saving and the step protocol ------------------------------------------------------------


@pytest.mark.parametrize(
    "plan",
    [
        raster((100.0, 100.0), n=3, m=4, step_mm=0.7),
        spokes(circle_like(radius=7.3), n_spokes=5, step_mm=0.9),
        polyline([(10.0, 10.0), (13.3, 17.1), (20.0, 11.0)], spacing_mm=0.37, offset_mm=0.5),
    ],
    ids=["raster", "spokes", "polyline"],
)
def test_to_dict_from_dict_round_trips_exactly_through_json(plan):
    saved = json.dumps(plan.to_dict())
    restored = Plan.from_dict(json.loads(saved))
    assert restored.kind == plan.kind
    assert restored.params == plan.params
    assert np.array_equal(restored.targets, plan.targets)
    assert restored == plan
    assert Plan.from_dict(plan.to_dict()) == plan


def test_to_dict_gives_targets_as_nested_lists_of_floats():
    d = raster((100.0, 100.0), n=2, m=1).to_dict()
    assert d["targets"] == [[99.5, 100.0], [100.5, 100.0]]
    assert all(type(v) is float for row in d["targets"] for v in row)


def test_from_dict_refuses_a_malformed_plan():
    with pytest.raises(PlanError, match="missing targets"):
        Plan.from_dict({"kind": "raster", "params": {}})
    with pytest.raises(PlanError, match=r"shape \(N, 2\)"):
        Plan.from_dict({"kind": "raster", "params": {}, "targets": [[1.0, 2.0, 3.0]]})


def test_plan_targets_are_a_read_only_copy():
    points = np.array([[1.0, 2.0], [3.0, 4.0]])
    plan = Plan(kind="custom", params={}, targets=points)
    points[0, 0] = 99.0
    assert plan.targets[0, 0] == 1.0
    with pytest.raises(ValueError):
        plan.targets[0, 0] = 5.0


def test_validate_names_the_first_target_outside_the_workspace():
    plan = Plan(kind="custom", params={}, targets=np.array([[1.0, 1.0], [205.0, 10.0], [-1, 0]]))
    with pytest.raises(PlanError) as err:
        plan.validate()
    assert str(err.value) == (
        "custom: target 1 at (205.00, 10.00) mm is outside the workspace X 0..200 mm"
    )
    plan.validate(Workspace(x_mm=(-10.0, 300.0)))


def test_steps_yield_every_target_in_order_and_accept_results():
    plan = raster((100.0, 100.0), n=3, m=2)
    gen = plan.steps()
    visited = [next(gen)]
    with pytest.raises(StopIteration):
        while True:
            visited.append(gen.send({"stiffness_n_per_mm": 1.0}))
    assert visited == [tuple(t) for t in plan.targets.tolist()]
    assert all(type(v) is float for target in visited for v in target)


def test_a_plain_loop_over_steps_also_visits_every_target():
    plan = polyline([(10.0, 10.0), (12.0, 10.0)])
    assert list(plan.steps()) == [(10.0, 10.0), (11.0, 10.0), (12.0, 10.0)]


# -- registry -----------------------------------------------------------------------------------


def test_build_plan_by_name_matches_the_builder():
    assert set(PLAN_BUILDERS) >= {"raster", "spokes", "polyline"}
    assert build_plan("raster", center_xy_mm=(100, 100)) == raster((100.0, 100.0))
    plan = build_plan("polyline", vertices_xy_mm=[(0, 0), (5, 0)], spacing_mm=2.5)
    assert plan.probe_count == 3


def test_build_plan_unknown_kind_lists_the_known_ones():
    with pytest.raises(PlanError, match=r"unknown plan kind 'zigzag'; known kinds: .*polyline"):
        build_plan("zigzag")


def test_build_plan_bad_arguments_are_a_plan_error():
    with pytest.raises(PlanError, match=r"raster: .*'centre'"):
        build_plan("raster", center_xy_mm=(100, 100), centre=(1, 1))


def test_register_plan_adds_a_kind_and_refuses_a_duplicate_name():
    original = PLAN_BUILDERS["raster"]
    with pytest.raises(ValueError, match="plan kind 'raster' is already registered"):
        register_plan("raster")(lambda: Plan(kind="raster"))
    assert PLAN_BUILDERS["raster"] is original
    try:

        @register_plan("single_point")
        def single_point(xy_mm=(100.0, 100.0)) -> Plan:
            return Plan(kind="single_point", params={}, targets=np.array([xy_mm], dtype=float))

        assert build_plan("single_point").targets.tolist() == [[100.0, 100.0]]
        with pytest.raises(ValueError, match="already registered"):
            register_plan("single_point")(single_point)
    finally:
        PLAN_BUILDERS.pop("single_point", None)
