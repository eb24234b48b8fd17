"""Radial interpolation is exact at the probes and bounded between them."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.maps import (
    MapError,
    Spoke,
    boundary_error_mm,
    radial_map,
    spoke_crossings,
    triangulate,
)


def make_spokes():
    rng = np.random.default_rng(0)
    return [
        Spoke(angle, np.arange(0.0, 11.0, 1.0), np.clip(rng.uniform(0, 1, 11), 0, 1))
        for angle in (0, 90, 180, 270)
    ]


def test_exact_at_the_probe_points():
    spokes = make_spokes()
    for spoke in spokes:
        angle = np.radians(spoke.angle_deg)
        points = np.stack([spoke.radii_mm * np.cos(angle), spoke.radii_mm * np.sin(angle)], 1)
        values = radial_map((0.0, 0.0), spokes, points + 50.0 - 50.0)
        assert np.allclose(values[1:], spoke.values[1:])


def test_bounded_between_neighbours():
    spokes = make_spokes()
    grid = np.stack(np.meshgrid(np.linspace(-12, 12, 49), np.linspace(-12, 12, 49)), -1)
    values = radial_map((0.0, 0.0), spokes, grid.reshape(-1, 2))
    low = min(s.values.min() for s in spokes)
    high = max(s.values.max() for s in spokes)
    assert values.min() >= low - 1e-12 and values.max() <= high + 1e-12


def test_crossing_and_boundary_error():
    spoke = Spoke(0.0, np.array([0.0, 1.0, 2.0, 3.0]), np.array([1.0, 0.9, 0.3, 0.0]))
    (crossing,) = spoke_crossings([spoke])
    assert crossing == pytest.approx(1.0 + 0.4 / 0.6)
    circle = np.stack(
        [10 * np.cos(np.linspace(0, 2 * np.pi, 720)), 10 * np.sin(np.linspace(0, 2 * np.pi, 720))],
        1,
    )
    mean, worst = boundary_error_mm(np.array([[11.0, 0.0], [0.0, 9.5]]), circle)
    assert mean == pytest.approx(0.75, abs=0.01) and worst == pytest.approx(1.0, abs=0.01)


# -- boundaries from classified probes, and their errors ------------------------------------------

from shapely.geometry import Point as _Point  # noqa: E402
from shapely.geometry import box as _box  # noqa: E402

from analysis.maps import (  # noqa: E402
    boundary_errors,
    estimate_boundary,
    lone_probes,
    region_errors,
)


def _circle(radius, center=(0.0, 0.0), n=4000):
    t = np.linspace(0, 2 * np.pi, n)
    return np.stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)], 1)


def test_concentric_circles_are_their_radial_gap_apart():
    r, d = 10.0, 1.5
    errors = boundary_errors(
        [_circle(r)],
        [_circle(r + d)],
        estimated_region=_Point(0, 0).buffer(r, 512),
        true_region=_Point(0, 0).buffer(r + d, 512),
    )
    assert errors.mean_mm == pytest.approx(d, abs=1e-3)
    assert errors.hausdorff_mm == pytest.approx(d, abs=1e-3)
    assert errors.symmetric_difference_mm2 == pytest.approx(np.pi * ((r + d) ** 2 - r**2), rel=1e-3)
    assert errors.true_length_mm == pytest.approx(2 * np.pi * (r + d), rel=1e-4)


def test_a_shifted_circle_has_its_shift_as_hausdorff_distance():
    errors = boundary_errors([_circle(10.0, (2.0, 0.0))], [_circle(10.0)])
    assert errors.hausdorff_mm == pytest.approx(2.0, abs=1e-3)
    assert 0.5 < errors.mean_mm < 2.0  # the distance varies from 0 to 2 around the circle
    assert np.isnan(errors.symmetric_difference_mm2)  # no regions given


def test_regions_in_a_domain_ignore_the_domain_edge():
    domain = _box(0, 0, 20, 20)
    errors = region_errors(_box(0, 0, 10, 20), _box(-5, -5, 12, 25), domain)
    assert errors.mean_mm == pytest.approx(2.0) and errors.hausdorff_mm == pytest.approx(2.0)
    assert errors.symmetric_difference_mm2 == pytest.approx(40.0)
    assert errors.true_length_mm == pytest.approx(20.0, abs=1e-5)  # only x = 12 inside


def test_a_missing_boundary_is_infinitely_far_and_two_missing_ones_agree():
    domain = _box(0, 0, 20, 20)
    missing = region_errors(_box(30, 30, 40, 40), _box(0, 0, 10, 20), domain)
    assert missing.mean_mm == np.inf and missing.symmetric_difference_mm2 == pytest.approx(200.0)
    none = region_errors(_box(30, 30, 40, 40), _box(50, 50, 60, 60), domain)
    assert none.mean_mm == 0.0 and none.symmetric_difference_mm2 == 0.0


def _grid_probes(step=1.0, size=20.0):
    xs, ys = np.meshgrid(np.arange(0, size + step / 2, step), np.arange(0, size + step / 2, step))
    return np.stack([xs.ravel(), ys.ravel()], 1)


def test_the_half_level_of_two_classes_falls_between_the_probes():
    points = _grid_probes()
    rows = [{"a": 1.0, "b": 0.0} if x < 9.7 else {"a": 0.0, "b": 1.0} for x, _ in points]
    rows[0] = None  # an unclassified probe is left out
    square = [(0, 0), (20, 0), (20, 20), (0, 20)]
    boundary = estimate_boundary(points, rows, class_name="a", roi_xy_mm=square)
    (line,) = boundary.lines
    assert np.allclose(line[:, 0], 9.5)  # halfway between x = 9 (a) and x = 10 (b)
    assert boundary.regions["a"].area == pytest.approx(9.5 * 20)
    # without a class name two classes give the same border (argmax of two)
    both = estimate_boundary(points, rows, roi_xy_mm=square)
    assert len(both.lines) == 1 and np.allclose(both.lines[0][:, 0], 9.5)
    truth = _box(0, 0, 10, 20)
    errors = region_errors(boundary.regions["a"], truth, boundary.domain)
    assert errors.mean_mm == pytest.approx(
        0.5
    ) and errors.symmetric_difference_mm2 == pytest.approx(10)


def test_three_classes_give_the_borders_between_their_argmax_regions_once_each():
    points = _grid_probes()
    rows = [
        {"a": 0.8, "b": 0.1, "c": 0.1}
        if x < 5.2
        else ({"a": 0.1, "b": 0.7, "c": 0.2} if x < 14.6 else {"a": 0.0, "b": 0.3, "c": 0.7})
        for x, _ in points
    ]
    boundary = estimate_boundary(points, rows, roi_xy_mm=[(0, 0), (20, 0), (20, 20), (0, 20)])
    xs = sorted(float(np.mean(line[:, 0])) for line in boundary.lines)
    # each border is where the winner's margin over the runner-up, linear between the
    # probes at x = 5 | 6 and 14 | 15, is zero
    assert xs == pytest.approx([5 + 0.7 / 1.3, 14 + 0.5 / 0.9], abs=1e-6)
    assert all(np.ptp(line[:, 0]) < 1e-6 for line in boundary.lines)  # straight, along Y
    areas = {c: round(g.area, 6) for c, g in boundary.regions.items()}
    assert areas["a"] == pytest.approx(20 * (5 + 0.7 / 1.3))
    assert sum(areas.values()) == pytest.approx(400.0)


def test_a_disc_from_a_raster_is_found_within_half_a_step():
    points = _grid_probes(step=1.0, size=40.0)
    inside = np.hypot(points[:, 0] - 20, points[:, 1] - 20) < 12.0
    rows = [{"tpu": 0.9 if i else 0.05} for i in inside]
    boundary = estimate_boundary(points, rows, class_name="tpu")  # domain: the probes' hull
    errors = region_errors(
        boundary.regions["tpu"], _Point(20, 20).buffer(12.0, 256), boundary.domain
    )
    assert errors.mean_mm < 0.5 and errors.hausdorff_mm < 1.0


def test_a_boundary_needs_classified_probes():
    with pytest.raises(MapError, match="no classified probes"):
        estimate_boundary(np.zeros((2, 2)), [None, None], class_name="a")
    with pytest.raises(MapError, match="only one class"):
        estimate_boundary(_grid_probes(), [{"a": 1.0}] * 441)


def test_a_sliver_triangulation_is_refused_as_a_map_error_not_a_crash():
    # the first twelve probes of a six-spoke scan: one whole spoke on a line, the next
    # spoke's first four beside it; Qhull triangulates them, matplotlib's point location
    # refuses the slivers ("Triangulation is invalid")
    spoke = [(100.0 + k, 100.0) for k in range(8)]
    beside = [(103.5, 106.0625), (103.0, 105.196875), (102.5, 104.33125), (102.0, 103.465625)]
    with pytest.raises(MapError, match="degenerate"):
        triangulate(spoke + beside)
    # one probe more and it is an area again
    triangulate([*spoke, *beside, (101.5, 102.596875)])


def test_a_lone_misreading_probed_again_beside_it_is_outvoted_and_leaves_no_island():
    """A raster probe far from the disc read as TPU: on its own it makes an island (a
    raster does not probe twice); so it does with one re-probe beside it that reads
    like its neighbours; two such re-probes, one on either side, outvote it; a re-probe
    that agrees with it keeps it (a real feature)."""
    points = _grid_probes(step=1.0, size=40.0)
    inside = np.hypot(points[:, 0] - 20, points[:, 1] - 20) < 8.0
    rows = [{"tpu": 0.9 if i else 0.05} for i in inside]
    wrong = int(np.flatnonzero((points[:, 0] == 33.0) & (points[:, 1] == 30.0))[0])
    rows[wrong] = {"tpu": 0.95}
    truth = _Point(20, 20).buffer(8.0, 256)
    alone = estimate_boundary(points, rows, class_name="tpu")
    assert alone.outvoted == () and alone.regions["tpu"].geom_type == "MultiPolygon"
    once = estimate_boundary(
        np.vstack([points, [[33.5, 30.0]]]), [*rows, {"tpu": 0.1}], class_name="tpu"
    )
    assert once.outvoted == () and once.regions["tpu"].geom_type == "MultiPolygon"
    again = np.vstack([points, [[33.5, 30.0], [32.5, 30.0]]])
    denied = estimate_boundary(again, [*rows, {"tpu": 0.1}, {"tpu": 0.2}], class_name="tpu")
    assert denied.outvoted == (wrong,) and denied.regions["tpu"].geom_type == "Polygon"
    errors = region_errors(denied.regions["tpu"], truth, denied.domain)
    assert errors.hausdorff_mm < 1.0
    confirmed = estimate_boundary(again, [*rows, {"tpu": 0.8}, {"tpu": 0.1}], class_name="tpu")
    assert confirmed.outvoted == () and confirmed.regions["tpu"].geom_type == "MultiPolygon"
    # the same with several classes (the most probable one) and no class named
    many = [{"tpu": r["tpu"], "pla": 1.0 - r["tpu"]} for r in [*rows, {"tpu": 0.1}, {"tpu": 0.2}]]
    assert estimate_boundary(again, many).outvoted == (wrong,)
    # the disc's own edge probes have neighbours on their side: nothing there is lone
    assert lone_probes(points, [bool(i) for i in inside]) == []
