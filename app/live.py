"""The live feed: camera frames and the tool position, as events for the console.

A thread reads the newest camera frame at the camera's rate, turns it into a cropped,
voxel-decimated cloud in the stage frame (``analysis.geometry``) and publishes it with
the tool's position. It only reads: it never commands the bench. A camera that goes
away ends the feed with a ``DeviceLost`` event; the rest of the application goes on.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from analysis.geometry import CloudProjector, voxel_decimate
from app.bus import CloudFrame, DeviceLost, EventBus, ToolMoved
from hardware.errors import DeviceDisconnectedError
from hardware.interfaces import Camera

log = logging.getLogger(__name__)


class LiveFeed:
    """Publish ``CloudFrame`` and ``ToolMoved`` events at up to ``fps``.

    ``stage_from_camera`` is the calibrated 4x4 pose (mm); ``crop_box_mm`` the stage-frame
    box to keep (default: the stage's travel); ``voxel_mm`` the decimation for
    streaming. ``tool`` returns the tool position (``Motion.position``) or is ``None``.
    """

    def __init__(
        self,
        camera: Camera,
        stage_from_camera: npt.NDArray[np.floating],
        bus: EventBus,
        *,
        tool: Any = None,
        crop_box_mm: tuple[Sequence[float], Sequence[float]] | None = None,
        voxel_mm: float = 1.5,
        fps: float = 15.0,
    ) -> None:
        self.camera = camera
        self.bus = bus
        self.tool = tool
        self.voxel_mm = voxel_mm
        self.period_s = 1.0 / fps
        self._crop_box_mm = crop_box_mm
        self.projector = CloudProjector(
            camera.intrinsics, stage_from_camera, crop_box_mm=crop_box_mm
        )
        self.frames = 0
        self.last_error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-feed", daemon=True)

    def set_pose(self, stage_from_camera: npt.NDArray[np.floating]) -> None:
        """Use a new calibrated pose (4x4, mm) from the next frame on."""
        self.projector = CloudProjector(
            self.camera.intrinsics, stage_from_camera, crop_box_mm=self._crop_box_mm
        )

    def start(self) -> LiveFeed:
        """Start the thread; returns ``self``."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and wait for it."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def step(self) -> CloudFrame:
        """Read one frame and publish its cloud (and the tool position); the thread's body."""
        frame = self.camera.read_latest(max_age_s=1.0)
        started = time.perf_counter()
        cloud = voxel_decimate(self.projector.points(frame.depth_mm, frame.color), self.voxel_mm)
        event = CloudFrame(
            time_s=frame.time_s,
            job_id=0,
            frame_number=frame.frame_number,
            points_mm=cloud.points_mm,
            colors=cloud.colors,
            render_ms=(time.perf_counter() - started) * 1e3,
        )
        self.bus.publish(event)
        if self.tool is not None:
            p = self.tool()
            self.bus.publish(ToolMoved(frame.time_s, 0, p.x_mm, p.y_mm, p.z_mm))
        self.frames += 1
        return event

    def _run(self) -> None:
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self.step()
            except DeviceDisconnectedError as error:
                self.last_error = str(error)
                log.error("live feed stopped: %s", error)
                self.bus.publish(DeviceLost(time.monotonic(), 0, "camera", str(error)))
                return
            except TimeoutError as error:  # a late frame: try again at the next tick
                self.last_error = str(error)
            except Exception as error:  # keep the console alive; say what happened
                self.last_error = repr(error)
                log.exception("live feed frame failed")
            self._stop.wait(max(0.0, self.period_s - (time.monotonic() - started)))
