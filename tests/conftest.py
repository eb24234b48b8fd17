"""Shared fixtures: per-run isolation, the firmware build, simulated benches and a
paper-style raster.

Tests run in parallel (pytest-xdist, one worker per core). Nothing a test writes goes
into the repository tree: the numba cache, the data, config and cache homes and the
firmware build live in this run's temporary folder (see docs/TESTING.md).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from app.bench.compute_threads import limit_compute_threads

limit_compute_threads()  # before numpy loads: the suite's processes as the product's

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from filelock import FileLock  # noqa: E402

from hardware.interfaces import ProbeSettings, ProbeTrace  # noqa: E402
from hardware.sim.bench import SimBench  # noqa: E402

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"


def pytest_configure(config: pytest.Config) -> None:
    """Point the numba cache (a copy of the environment's), the data home, the config
    home and the cache home of this run (and of every xdist worker and subprocess it
    starts, which inherit the environment) at a folder of its own."""
    if hasattr(config, "workerinput"):
        return  # a worker: the controller has set the environment it inherited
    run = Path(tempfile.mkdtemp(prefix="delineate-tests-"))
    # The run's own numba cache, seeded from the one `tools/dev setup` compiled (if any),
    # so that no test compiles librosa's kernels (20 s of a core, cold) and none writes
    # to a cache another run reads.
    seed = os.environ.get("NUMBA_CACHE_DIR")
    if seed and Path(seed).is_dir():
        shutil.copytree(seed, run / "numba-cache")
    os.environ["NUMBA_CACHE_DIR"] = str(run / "numba-cache")
    os.environ["XDG_DATA_HOME"] = str(run / "data-home")
    os.environ["XDG_CONFIG_HOME"] = str(run / "config-home")  # the access file
    os.environ["XDG_CACHE_HOME"] = str(run / "cache-home")  # serve's cached classifiers
    os.environ["DELINEATE_TEST_RUN_DIR"] = str(run)


def pytest_unconfigure(config: pytest.Config) -> None:
    if not hasattr(config, "workerinput") and "DELINEATE_TEST_RUN_DIR" in os.environ:
        shutil.rmtree(os.environ.pop("DELINEATE_TEST_RUN_DIR"), ignore_errors=True)


def run_dir() -> Path:
    """The folder shared by every worker of this run (made in ``pytest_configure``)."""
    return Path(os.environ["DELINEATE_TEST_RUN_DIR"])


@pytest.fixture(scope="session")
def firmware_build() -> Path:
    """The firmware, its host unit tests and the simavr harness, built once per run into
    the run's folder (the first worker to get here builds; the others wait on the lock).

    Returns the build folder: ``bench.elf``, ``bench.hex``, ``bench-sim``, ``host-test``.
    """
    build = run_dir() / "firmware-build"
    with FileLock(str(run_dir() / "firmware-build.lock")):
        done = build / ".built"
        if not done.exists():
            made = subprocess.run(
                [
                    "make",
                    "-s",
                    "-C",
                    str(FIRMWARE),
                    f"BUILD={build}",
                    "harness",
                    f"{build}/host-test",
                ],
                capture_output=True,
                text=True,
            )
            if made.returncode != 0:
                pytest.fail(f"the firmware did not build:\n{made.stdout}\n{made.stderr}")
            done.touch()
    return build


def raster_points(center_xy: tuple[float, float], n: int = 10, step_mm: float = 1.0) -> np.ndarray:
    """An n x n grid of (x, y) mm centred on ``center_xy`` (the paper: 10 x 10 at 1 mm)."""
    offsets = (np.arange(n) - (n - 1) / 2) * step_mm
    gx, gy = np.meshgrid(offsets, offsets)
    return np.stack([gx.ravel(), gy.ravel()], axis=1) + np.asarray(center_xy)


def ideal_camera(bench: SimBench, seed: int) -> Any:
    """A simulated camera on ``bench`` with the ideal camera noise: its true pose is then
    its calibration, for tests of geometry (the evidence camera's biases are
    ``test_calibration.py``'s and ``test_sim_noise.py``'s)."""
    from hardware.sim.camera import SimCamera
    from hardware.sim.noise import noise_profile

    return SimCamera(
        bench.scene,
        tool=bench.position,
        clock=bench.clock,
        seed=seed,
        noise=noise_profile("ideal").camera,
    )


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


@pytest.fixture(scope="session")
def concentric_model_path() -> Path:
    """A classifier of the concentric stack's materials (``train_scene_model`` with 8
    whole contacts per material), trained once per run and saved as a ``.skops`` file
    that every worker loads; the tests that use it are about what it drives, not about
    training (``test_sim_model.py`` tests that)."""
    from analysis.models import save
    from app.classifiers.scene_model import train_scene_model

    path = run_dir() / "concentric-svm.skops"
    with FileLock(str(run_dir() / "concentric-svm.lock")):
        if not path.exists():
            save(train_scene_model("concentric", per_material=8), path)
    return path


@pytest.fixture(scope="session")
def concentric_model(concentric_model_path: Path):
    """The run's concentric classifier (``analysis.models.Model``), loaded."""
    from analysis.models import load

    return load(concentric_model_path)


@pytest.fixture(scope="session")
def quick_report() -> tuple[dict, Path]:
    """``bench_report.py --quick --out DIR`` run once per run: its JSON figures and the
    quick report's folder (``delineate report --quick --json``: the figures, metrics,
    report.md and ``printed.json``, what the command printed). The benchmark's smoke
    test and the report's own test read the same run."""
    import json
    import sys

    out = run_dir() / "quick-report"
    figures_file = out / "figures.json"
    with FileLock(str(run_dir() / "quick-report.lock")):
        if not figures_file.exists():
            done = subprocess.run(
                [
                    sys.executable,
                    str(Path(__file__).parent / "benchmarks" / "bench_report.py"),
                    "--quick",
                    "--out",
                    str(out),
                ],
                capture_output=True,
                text=True,
                timeout=900,
                cwd=Path(__file__).resolve().parents[1],
            )
            if done.returncode != 0:
                pytest.fail(f"bench_report.py --quick failed:\n{done.stdout}\n{done.stderr}")
            lines = done.stdout.strip().splitlines()
            assert len(lines) == 1, lines
            figures_file.write_text(lines[0])
    return json.loads(figures_file.read_text()), out / "quick"


# -- the firmware under simavr (tests/test_firmware_sim.py, tests/test_firmware_faults.py)


@pytest.fixture(scope="session")
def built(firmware_build: Path) -> Path:
    """The simavr harness; ``bench.elf`` lies beside it."""
    return firmware_build / "bench-sim"


@pytest.fixture
def mega(built: Path) -> Iterator[Any]:
    """The firmware running under simavr (``tests.test_firmware_sim.Mega``)."""
    from tests.test_firmware_sim import start_mega

    m = start_mega(built)
    yield m
    m.process.kill()
    m.process.wait()


SIMULATED_SILENCE_S = 12.0
"""How long the driver of a simavr bench waits on a silent link, s (see ``bench``)."""


@pytest.fixture
def bench(mega: Any) -> Iterator[Any]:
    """The serial driver on ``mega``, connected and homed (fast homing rates), with a
    3 s host heartbeat: on a loaded 2-core VM the test's own process can stall for a
    second while simavr runs on, which would trip the firmware's 500 ms heartbeat in
    tests about something else (the heartbeat tests set 500 ms again). For the same
    reason the driver waits ``SIMULATED_SILENCE_S`` of a silent link, not its 3 s: a
    hung firmware's watchdog fires after 1.024 s of simulated time, which simavr on a
    loaded machine has taken more than 3 s of wall time to reach."""
    from hardware.arduino.driver import SerialBench
    from tests.test_firmware_sim import fast_homing

    b = SerialBench(mega.port, connect_timeout_s=10.0, status_silence_s=SIMULATED_SILENCE_S)
    b._command("SET", "heartbeat_ms", 3000.0, timeout_s=2.0)
    fast_homing(b)
    b.home()
    yield b
    b.close()
