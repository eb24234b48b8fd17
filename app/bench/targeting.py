"""Calibration judged end to end: where the tip lands when the operator clicks the cloud.

A click on the console's cloud picks a pixel's deprojected point: the depth the camera
measured there (with its noise, its disparity steps and its wobble), through the
intrinsics its factory calibration reports, through the estimated ``stage_from_camera``.
The plan's target is that point's (x, y); the stage goes there (to its step) and the tip
lands on whatever really lies under it. The targeting error is the XY distance, in the
stage frame, between where the tip lands and what the clicked pixel really showed.

Only the simulator knows what a pixel really shows (``SimCamera.true_stage_points``), so
this runs on the simulated bench; on a real bench the same figure is measured by probing
marks of known position (docs/HARDWARE.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from analysis.geometry import deproject, transform_points
from hardware.interfaces import RgbdFrame
from hardware.sim.scene import Scene

FRAMES = 12
"""Frames the clicks are taken from, spread in time over the camera's depth modes."""
PIXEL_STRIDE = 4
"""Every fourth pixel along rows and columns is clicked (19 200 of a 640×480 frame)."""


class TruthCamera(Protocol):
    """A camera whose truth is known: the simulated one."""

    fps: float

    def render(
        self, frame_number: int, tool_tip_mm: tuple[float, float, float] | None
    ) -> RgbdFrame: ...

    def true_stage_points(self) -> npt.NDArray[np.float64]: ...


@dataclass(frozen=True)
class TargetingErrors:
    """XY targeting errors, mm, of clicks on the cloud: median, 95th percentile and
    largest, over the samples' footprints and over the whole travel in view."""

    sample_p50_mm: float
    sample_p95_mm: float
    sample_max_mm: float
    travel_p50_mm: float
    travel_p95_mm: float
    travel_max_mm: float
    sample_clicks: int
    travel_clicks: int
    frames: int

    def as_dict(self) -> dict[str, float]:
        """The figures as ``targeting_*`` keys (what ``calibrate --json`` prints)."""
        return {
            "targeting_sample_p50_mm": self.sample_p50_mm,
            "targeting_sample_p95_mm": self.sample_p95_mm,
            "targeting_sample_max_mm": self.sample_max_mm,
            "targeting_travel_p50_mm": self.travel_p50_mm,
            "targeting_travel_p95_mm": self.travel_p95_mm,
            "targeting_travel_max_mm": self.travel_max_mm,
            "targeting_sample_clicks": float(self.sample_clicks),
            "targeting_travel_clicks": float(self.travel_clicks),
        }


def click_frames(
    fps: float, hold_s: float, frames: int = FRAMES, start_s: float = 0.0
) -> list[int]:
    """Frame numbers ``frames`` clicks are taken from: one every ``hold_s`` (the time a
    depth mode holds), so that they meet the camera's modes as often as a session does."""
    spacing = max(hold_s, 1.0 / fps)
    return [int(round((start_s + i * spacing) * fps)) for i in range(frames)]


def targeting_errors(
    camera: TruthCamera,
    stage_from_camera: npt.ArrayLike,
    scene: Scene,
    frame_numbers: list[int],
    *,
    stride: int = PIXEL_STRIDE,
) -> TargetingErrors:
    """The targeting errors of ``stage_from_camera`` (4x4, mm) on ``camera``'s frames
    ``frame_numbers``: every ``stride``-th pixel with a depth is a click. A click counts
    for the travel when what it shows lies inside the stage's XY travel, and for the
    samples when it lies on one of ``scene``'s samples' footprints."""
    from shapely import contains_xy
    from shapely.geometry import Polygon
    from shapely.ops import unary_union

    truth = camera.true_stage_points()
    pose = np.asarray(stage_from_camera, dtype=np.float64)
    travel_x, travel_y = scene.stage.travel_mm[0], scene.stage.travel_mm[1]
    footprints = unary_union([Polygon(s.footprint_xy_mm) for s in scene.samples])
    sample_errors: list[npt.NDArray[np.float64]] = []
    travel_errors: list[npt.NDArray[np.float64]] = []
    for number in frame_numbers:
        frame = camera.render(number, None)
        k = frame.intrinsics
        points, pixels = deproject(frame.depth_mm, k.fx, k.fy, k.ppx, k.ppy, stride=stride)
        clicked = transform_points(pose, points)
        seen = truth[pixels]
        real = np.isfinite(seen[:, 0])
        clicked, seen = clicked[real], seen[real]
        error = np.hypot(clicked[:, 0] - seen[:, 0], clicked[:, 1] - seen[:, 1])
        in_travel = (
            (seen[:, 0] >= 0)
            & (seen[:, 0] <= travel_x)
            & (seen[:, 1] >= 0)
            & (seen[:, 1] <= travel_y)
        )
        on_sample = contains_xy(footprints, seen[:, 0], seen[:, 1]) & in_travel
        travel_errors.append(error[in_travel])
        sample_errors.append(error[on_sample])
    on_samples = np.concatenate(sample_errors) if sample_errors else np.zeros(0)
    in_travel = np.concatenate(travel_errors) if travel_errors else np.zeros(0)

    def quantile(values: npt.NDArray[np.float64], q: float) -> float:
        return float(np.quantile(values, q)) if values.size else math.nan

    return TargetingErrors(
        sample_p50_mm=quantile(on_samples, 0.5),
        sample_p95_mm=quantile(on_samples, 0.95),
        sample_max_mm=float(on_samples.max()) if on_samples.size else math.nan,
        travel_p50_mm=quantile(in_travel, 0.5),
        travel_p95_mm=quantile(in_travel, 0.95),
        travel_max_mm=float(in_travel.max()) if in_travel.size else math.nan,
        sample_clicks=int(on_samples.size),
        travel_clicks=int(in_travel.size),
        frames=len(frame_numbers),
    )


def simulated_targeting(
    camera: Any, motion: Any, stage_from_camera: npt.ArrayLike
) -> dict[str, float]:
    """The targeting errors (``TargetingErrors.as_dict``) of a new calibration on a
    simulated bench: clicks on frames one depth-mode hold apart from now on. Empty where
    the truth is unknown (a real camera or stage)."""
    scene = getattr(motion, "scene", None)
    clock = getattr(motion, "clock", None)
    if camera is None or scene is None or clock is None:
        return {}
    if not hasattr(camera, "true_stage_points"):
        return {}
    hold_s = float(getattr(getattr(camera, "noise", None), "disparity_jump_hold_s", 1.0))
    frames = click_frames(camera.fps, hold_s, start_s=clock.now())
    return targeting_errors(camera, stage_from_camera, scene, frames).as_dict()
