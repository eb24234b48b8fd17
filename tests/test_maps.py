"""Radial interpolation is exact at the probes and bounded between them."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.maps import Spoke, boundary_error_mm, radial_map, spoke_crossings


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
