"""The simulated clock, the package layering, and the heavy optional libraries."""

from __future__ import annotations

import ast
import importlib
import time
from pathlib import Path

import pytest

from hardware.sim.bench import SimBench
from hardware.sim.clock import SimClock

ROOT = Path(__file__).resolve().parents[1]


def test_headless_clock_jumps_and_realtime_clock_waits():
    fast = SimClock()
    start = time.monotonic()
    fast.advance(100.0)
    assert fast.now() == pytest.approx(100.0)
    assert time.monotonic() - start < 0.5

    slow = SimClock(realtime=True)
    start = time.monotonic()
    slow.advance(0.3)
    assert time.monotonic() - start >= 0.29
    with pytest.raises(ValueError, match="negative"):
        slow.advance(-1.0)


def test_a_realtime_clock_changes_speed_without_a_jump():
    clock = SimClock(realtime=True, speed=1.0)
    clock.advance(1.0)  # one wall second at the bench's pace
    before = clock.now()
    clock.set_speed(1000.0)
    after = clock.now()
    # rebased: only the wall time between the two calls counts, 1000-fold (a clock that
    # kept its origin would jump by the whole second, 1000-fold: 1000 s)
    assert before <= after < before + 100.0
    clock.set_speed(0.001)
    slow = clock.now()
    assert after <= slow < after + 1.0
    with pytest.raises(ValueError, match="speed must be > 0"):
        clock.set_speed(0.0)


def test_a_headless_raster_takes_far_less_wall_time_than_simulated_time():
    bench = SimBench("materials", seed=0)
    bench.home()
    x, y = bench.scene.sample("pla5").center_xy_mm
    start_wall, start_sim = time.monotonic(), bench.clock.now()
    for i in range(5):
        bench.move_to(x + i, y, 13.0)
        bench.probe()
        bench.retract(13.0)
    wall = time.monotonic() - start_wall
    simulated = bench.clock.now() - start_sim
    assert simulated > 5 * wall


def _imports(package: str) -> set[str]:
    found: set[str] = set()
    for path in (ROOT / package).rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module.split(".")[0])
    return found


def test_dependencies_point_one_way():
    assert not {"app", "hardware"} & _imports("analysis")
    assert "app" not in _imports("hardware")


@pytest.mark.parametrize("module", ["pyrealsense2", "open3d", "sounddevice", "librosa", "viser"])
def test_the_heavy_libraries_import_with_the_installed_system_packages(module):
    importlib.import_module(module)
