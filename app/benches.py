"""Turn a bench configuration into a bench object the worker can drive."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from app.config import BenchConfig, SerialBenchConfig, SimBenchConfig
from hardware.interfaces import AudioInput, Camera, Motion
from hardware.sim.bench import SimBench
from hardware.sim.camera import SimCamera


@dataclass
class Bench:
    """The devices of one bench: motion always; microphones and camera when there are any."""

    motion: Motion
    audio: AudioInput | None
    kind: str
    scene: str | None = None
    camera: Camera | None = None
    stage_from_camera: Any = None
    """4x4 camera -> stage transform (mm) from the calibration, or ``None``."""

    @property
    def safe_z_mm(self) -> float:
        """Travel height between probes, mm."""
        return float(self.motion.safe_z_mm)

    def close(self) -> None:
        """Release the devices (the serial port, the camera and audio streams)."""
        for device in (self.camera, self.audio, self.motion):
            close = getattr(device, "close", None)
            if close is not None:
                close()


def build_bench(config: BenchConfig) -> Bench:
    """The bench for ``config``: the simulated twin or the firmware over serial."""
    if isinstance(config, SimBenchConfig):
        sim = SimBench(config.scene, seed=config.seed, realtime=config.realtime)
        camera = SimCamera(sim.scene, tool=sim.position, clock=sim.clock, seed=config.seed)
        return Bench(motion=sim, audio=sim.audio, kind="sim", scene=sim.scene.name, camera=camera)
    assert isinstance(config, SerialBenchConfig)
    from hardware.arduino.driver import SerialBench

    serial = SerialBench(config.port, baud=config.baud)
    # The microphones of the real bench arrive with the audio driver.
    return Bench(motion=serial, audio=None, kind="serial")
