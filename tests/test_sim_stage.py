"""The simulated stage: whole steps, the trapezoidal motion-time model, travel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.sim.bench import SimBench
from hardware.sim.stage import AxisParams, axis_move_time


def test_the_stage_has_the_papers_travel_and_the_axes_resolution():
    bench = SimBench("materials")
    params = bench.params
    assert (params.x.travel_mm, params.y.travel_mm) == (200.0, 200.0)
    assert params.z.travel_mm == 80.0
    assert (params.x.steps_per_mm, params.y.steps_per_mm, params.z.steps_per_mm) == (
        320.0,
        320.0,
        400.0,
    )


def test_positions_are_whole_steps(materials_bench):
    at = materials_bench.move_to(10.0013, 20.0021, 30.0017)
    assert at.x_mm * 320 == pytest.approx(round(at.x_mm * 320), abs=1e-9)
    assert at.y_mm * 320 == pytest.approx(round(at.y_mm * 320), abs=1e-9)
    assert at.z_mm * 400 == pytest.approx(round(at.z_mm * 400), abs=1e-9)
    # 1/320 mm on X is the resolution: the request is off by at most half a step
    assert abs(at.x_mm - 10.0013) <= 0.5 / 320 + 1e-12
    assert at.x_mm != 10.0013


def test_a_move_takes_the_trapezoid_time_of_its_slowest_axis(materials_bench):
    bench = materials_bench
    bench.move_to(10.0, 10.0, 40.0)
    start = bench.clock.now()
    bench.move_to(110.0, 12.0, 40.0)  # 100 mm on X at 25 mm/s, 200 mm/s²
    assert bench.clock.now() - start == pytest.approx(100 / 25 + 25 / 200, rel=1e-9)
    start = bench.clock.now()
    bench.move_to(110.0, 12.0, 20.0)  # 20 mm of Z at 10 mm/s
    assert bench.clock.now() - start == pytest.approx(20 / 10 + 10 / 200, rel=1e-9)


def test_a_short_move_never_reaches_full_speed():
    axis = AxisParams(steps_per_mm=320.0, max_rate_mm_s=25.0, accel_mm_s2=200.0, travel_mm=200.0)
    # 1 mm is shorter than the 3.125 mm an accelerate-then-brake to 25 mm/s needs
    assert axis_move_time(1.0, axis) == pytest.approx(2 * math.sqrt(1.0 / 200.0))
    assert axis_move_time(-1.0, axis) == axis_move_time(1.0, axis)
    assert axis_move_time(0.0, axis) == 0.0
    times = [axis_move_time(d, axis) for d in np.linspace(0.1, 50.0, 200)]
    assert np.all(np.diff(times) > 0)  # longer moves take longer
