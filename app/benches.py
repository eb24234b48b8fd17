"""Turn a bench configuration into a bench object the worker can drive."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from app.config import BenchConfig, SerialBenchConfig, SimBenchConfig
from hardware.interfaces import AudioInput, Camera, Motion
from hardware.sim.bench import SimBench
from hardware.sim.camera import SimCamera
from hardware.sim.clock import SimClock

log = logging.getLogger(__name__)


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
        clock = SimClock(realtime=config.realtime, speed=config.speed)
        sim = SimBench(config.scene, seed=config.seed, clock=clock)
        camera = SimCamera(sim.scene, tool=sim.position, clock=sim.clock, seed=config.seed)
        return Bench(motion=sim, audio=sim.audio, kind="sim", scene=sim.scene.name, camera=camera)
    assert isinstance(config, SerialBenchConfig)
    from hardware.arduino.driver import SerialBench

    serial = SerialBench(config.port, baud=config.baud)
    try:
        camera = _optional_device("camera", config.camera_serial, _open_camera)
        audio = _optional_device("microphones", config.audio_device, _open_microphones)
    except BaseException:
        serial.close()
        raise
    return Bench(motion=serial, audio=audio, kind="serial", camera=camera)


def _open_camera(serial: str | None) -> Camera:
    from hardware.realsense import RealSenseCamera

    return RealSenseCamera(serial=serial)


def _open_microphones(device: str | None) -> AudioInput:
    from hardware.audio import MicrophoneInput

    return MicrophoneInput(device)


def _optional_device(what: str, wanted: str | None, opener: Any) -> Any:
    """Open a device: one the config names must be there; an unnamed one may be missing
    (the bench runs force-only or without a cloud, and says so)."""
    from hardware.errors import DeviceMissingError

    try:
        return opener(wanted)
    except DeviceMissingError as error:
        if wanted is not None:
            raise
        log.warning("no %s: %s (continuing without)", what, error)
        return None
