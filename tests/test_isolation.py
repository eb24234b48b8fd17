"""The suite's isolation, which lets its tests run in parallel: consoles on ports of their
own, simavr harnesses side by side, and nothing written into the repository tree."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from app.console.server import start_console
from app.recording.session import default_sessions_dir
from hardware.arduino.driver import SerialBench
from hardware.sim.scene import load_scene
from tests.test_firmware_sim import fast_homing, start_mega

REPOSITORY = Path(__file__).resolve().parents[1]


def test_two_consoles_started_by_two_tests_get_two_ports():
    first = start_console(load_scene("materials"), port=0)
    try:
        second = start_console(load_scene("materials"), port=0)
        try:
            ports = {first.server.get_port(), second.server.get_port()}
            assert len(ports) == 2 and 8080 not in ports
        finally:
            second.stop()
    finally:
        first.stop()


def test_two_simavr_harnesses_run_side_by_side(firmware_build):
    """Two Megas on two ptys: the one the driver homes moves, the other stays put."""
    built = firmware_build / "bench-sim"
    one, two = start_mega(built), start_mega(built)
    try:
        assert one.port != two.port
        before = two.where()
        bench = SerialBench(one.port, connect_timeout_s=10.0)
        try:
            fast_homing(bench)
            bench.home()
            assert bench.homed
        finally:
            bench.close()
        assert one.where() != before and two.where() == before
        assert two.cpu()["RESETS"] == "0"
    finally:
        for mega in (one, two):
            mega.process.kill()
            mega.process.wait()


def test_the_data_home_numba_cache_and_firmware_build_are_outside_the_repository(
    firmware_build,
):
    import numba.core.config

    for path in (
        default_sessions_dir(),
        Path(os.environ["NUMBA_CACHE_DIR"]),
        Path(numba.core.config.CACHE_DIR),
        firmware_build,
    ):
        assert not path.resolve().is_relative_to(REPOSITORY), path


COUNT_COMPILES = """
from numba.core import event

compiled = []


class Compiles(event.Listener):
    def on_start(self, ev):
        compiled.append(str(ev.data.get("dispatcher")))

    def on_end(self, ev):
        pass


event.register("numba:compile", Compiles())
from app.bench.kernels import compile_kernels

compile_kernels()
print(len(compiled))
"""


def test_under_tools_dev_no_test_compiles_a_numba_kernel():
    """``tools/dev setup`` compiles the product's numba kernels once per environment and
    the run starts from a copy of that cache: the first probe's MFCCs of a test (or of
    the console on a fresh install) never wait for the compiler."""
    if not os.environ.get("DELINEATE_TEST_SETUP"):
        pytest.skip("the kernels are compiled by tools/dev setup; run under tools/dev test")
    done = subprocess.run(
        [sys.executable, "-c", COUNT_COMPILES],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPOSITORY,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split()[-1] == "0", "numba compiled kernels the setup should have"
