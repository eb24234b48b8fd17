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
