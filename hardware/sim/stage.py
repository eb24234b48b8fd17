"""The simulated XYZ stage: travel, step quantisation, homing state and a motion-time model.

Axes: X and Y are ZBX80 stages (SFU1605 ball screw, 5 mm lead, 1/8 microstepping:
320 steps/mm); Z is the lead-screw end effector (8 mm lead, 1/16: 400 steps/mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hardware.errors import OutOfWorkspaceError


@dataclass(frozen=True)
class AxisParams:
    """One axis: resolution, speed, acceleration and travel."""

    steps_per_mm: float
    max_rate_mm_s: float
    accel_mm_s2: float
    travel_mm: float


@dataclass(frozen=True)
class StageParams:
    """The three axes (stage frame, mm)."""

    x: AxisParams
    y: AxisParams
    z: AxisParams
    safe_z_mm: float

    @classmethod
    def from_travel(cls, travel_mm: tuple[float, float, float], safe_z_mm: float) -> StageParams:
        """Default ZBX80 X/Y and lead-screw Z parameters with the scene's travel."""
        return cls(
            x=AxisParams(320.0, 25.0, 200.0, travel_mm[0]),
            y=AxisParams(320.0, 25.0, 200.0, travel_mm[1]),
            z=AxisParams(400.0, 10.0, 200.0, travel_mm[2]),
            safe_z_mm=safe_z_mm,
        )

    def axes(self) -> tuple[AxisParams, AxisParams, AxisParams]:
        """(x, y, z)."""
        return (self.x, self.y, self.z)


def axis_move_time(distance_mm: float, axis: AxisParams, feed_mm_s: float | None = None) -> float:
    """Trapezoidal (or triangular) profile time for one axis, s."""
    distance = abs(distance_mm)
    if distance == 0:
        return 0.0
    v = min(axis.max_rate_mm_s, feed_mm_s or axis.max_rate_mm_s)
    a = axis.accel_mm_s2
    if distance >= v * v / a:
        return distance / v + v / a
    return 2.0 * math.sqrt(distance / a)


def move_time(start: np.ndarray, end: np.ndarray, params: StageParams) -> float:
    """Duration of a move between two stage points, s.

    Axes move together and the slowest one sets the time (a conservative model of
    a coordinated move).
    """
    return max(axis_move_time(float(e - s), axis) for s, e, axis in zip(start, end, params.axes()))


def quantize(position_mm: np.ndarray, params: StageParams) -> np.ndarray:
    """Round a position to the nearest whole step on each axis, mm."""
    steps = np.array([a.steps_per_mm for a in params.axes()])
    return np.round(np.asarray(position_mm) * steps) / steps


def check_in_travel(x_mm: float, y_mm: float, z_mm: float, params: StageParams) -> None:
    """Raise ``OutOfWorkspaceError`` naming the axis when a target leaves the travel."""
    for name, value, axis in zip("XYZ", (x_mm, y_mm, z_mm), params.axes()):
        if not math.isfinite(value):
            raise OutOfWorkspaceError(f"target {name}={value} mm is not a finite number")
        if value < 0.0 or value > axis.travel_mm:
            raise OutOfWorkspaceError(
                f"target {name}={value:.3f} mm is outside the {name} travel "
                f"[0, {axis.travel_mm:g}] mm; nothing was moved"
            )
