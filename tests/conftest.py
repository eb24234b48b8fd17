"""Shared fixtures: simulated benches and a paper-style raster."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from hardware.interfaces import ProbeSettings, ProbeTrace
from hardware.sim.bench import SimBench


def raster_points(center_xy: tuple[float, float], n: int = 10, step_mm: float = 1.0) -> np.ndarray:
    """An n x n grid of (x, y) mm centred on ``center_xy`` (the paper: 10 x 10 at 1 mm)."""
    offsets = (np.arange(n) - (n - 1) / 2) * step_mm
    gx, gy = np.meshgrid(offsets, offsets)
    return np.stack([gx.ravel(), gy.ravel()], axis=1) + np.asarray(center_xy)


def probe_at(
    bench: SimBench, x: float, y: float, settings: ProbeSettings | None = None
) -> ProbeTrace:
    """Probe at (x, y) from a little above the local surface, then retract."""
    top = float(bench.truth.surface(np.array([[x, y]])).height_mm[0])
    bench.move_to(x, y, min(top + 3.0, bench.params.safe_z_mm))
    trace = bench.probe(settings)
    if bench.alarm() is None:
        bench.retract(min(top + 3.0, bench.params.safe_z_mm))
    return trace


@pytest.fixture
def materials_bench() -> Iterator[SimBench]:
    bench = SimBench("materials", seed=0)
    bench.home()
    yield bench


@pytest.fixture
def concentric_bench() -> Iterator[SimBench]:
    bench = SimBench("concentric", seed=0)
    bench.home()
    yield bench
