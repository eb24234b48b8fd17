"""Turn a bench configuration into a bench object the worker can drive."""

from __future__ import annotations

from app.config import BenchConfig, SerialBenchConfig, SimBenchConfig
from hardware.errors import DeviceMissingError
from hardware.sim.bench import SimBench


def build_bench(config: BenchConfig) -> SimBench:
    """The bench for ``config``.

    The serial bench needs the firmware driver (``hardware.arduino``); until it is
    installed this raises ``DeviceMissingError`` saying so, rather than pretending.
    """
    if isinstance(config, SimBenchConfig):
        return SimBench(config.scene, seed=config.seed, realtime=config.realtime)
    assert isinstance(config, SerialBenchConfig)
    raise DeviceMissingError(
        f"the serial bench on {config.port} needs the Arduino driver, which this version "
        "of delineate does not include yet; use the simulated bench (--bench sim)"
    )
