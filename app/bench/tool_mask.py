"""The end effector's own points: which points of a stage-frame cloud the tool is.

The camera sees the tool (shaft, load-cell housing, bracket) over the sample and its
points would cover the result. The tool does not rotate, so its volume is fixed in a
frame that moves with the tip: the tip at the origin, axes along the stage's (X, Y, Z
up), mm. ``ToolVolume`` is that volume, grown by a margin for the depth noise and the
tool's motion during the exposure; ``inside_tool`` tests a cloud against it at a tip
position, ``points_outside_tool`` keeps the rest, ``frame_without_tool`` takes the
tool's pixels out of an RGB-D frame's depth (for the keyframes a session keeps).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from hardware.interfaces import RgbdFrame

DEFAULT_MARGIN_MM = 3.0
"""Growth of the tool's volume on its sides and top, mm: about four times the D435i's
depth noise at the bench's working distance, plus a frame of motion at probe feeds."""

DEFAULT_TIP_MARGIN_MM = 1.0
"""Growth below the tip, mm: small, so the surface right under a lowered tool stays."""


class ToolGeometry(Protocol):
    """The end effector's shape (tip at the origin, +z up, stage axes), mm: the
    simulator's ``hardware.sim.camera.ToolShape`` and a bench file's ``ToolConfig``."""

    @property
    def shaft_radius_mm(self) -> float: ...

    @property
    def shaft_length_mm(self) -> float: ...

    @property
    def body_size_mm(self) -> tuple[float, float, float]: ...

    @property
    def arm_size_mm(self) -> tuple[float, float, float]: ...


@dataclass(frozen=True)
class ToolVolume:
    """The space the end effector takes, tool frame (tip at the origin, +z up, stage
    axes), mm: the shaft (a vertical cylinder from the tip up), the load-cell housing on
    top of it and the bracket running from the housing toward +y (axis-aligned boxes),
    each grown by ``margin_mm`` on its sides and top and by ``tip_margin_mm`` below the
    tip. The defaults are the simulated bench's tool (``ToolShape``)."""

    shaft_radius_mm: float = 2.5
    shaft_length_mm: float = 30.0
    body_size_mm: tuple[float, float, float] = (22.0, 22.0, 28.0)
    arm_size_mm: tuple[float, float, float] = (14.0, 60.0, 12.0)
    margin_mm: float = DEFAULT_MARGIN_MM
    tip_margin_mm: float = DEFAULT_TIP_MARGIN_MM

    def __post_init__(self) -> None:
        sizes = (self.shaft_radius_mm, self.shaft_length_mm, *self.body_size_mm, *self.arm_size_mm)
        if len(sizes) != 8 or not all(math.isfinite(v) and v > 0 for v in sizes):
            raise ValueError(
                "tool volume: the shaft and the box sizes must be positive numbers, "
                f"got {self.shaft_radius_mm}, {self.shaft_length_mm}, {self.body_size_mm}, "
                f"{self.arm_size_mm}"
            )
        for name in ("margin_mm", "tip_margin_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value <= 50):
                raise ValueError(f"tool volume: {name} must be in [0, 50] mm, got {value}")

    @classmethod
    def of(
        cls,
        shape: ToolGeometry,
        *,
        margin_mm: float = DEFAULT_MARGIN_MM,
        tip_margin_mm: float = DEFAULT_TIP_MARGIN_MM,
    ) -> ToolVolume:
        """The volume of ``shape`` grown by the margins (mm)."""
        body, arm = shape.body_size_mm, shape.arm_size_mm
        return cls(
            shaft_radius_mm=float(shape.shaft_radius_mm),
            shaft_length_mm=float(shape.shaft_length_mm),
            body_size_mm=(float(body[0]), float(body[1]), float(body[2])),
            arm_size_mm=(float(arm[0]), float(arm[1]), float(arm[2])),
            margin_mm=margin_mm,
            tip_margin_mm=tip_margin_mm,
        )

    def boxes_mm(self) -> npt.NDArray[np.float64]:
        """The housing and the bracket, grown, as (2, 2, 3) lower and upper corners,
        tool frame, mm (as ``ToolShape.mesh`` places them)."""
        m, length = self.margin_mm, self.shaft_length_mm
        bx, by, bz = self.body_size_mm
        ax, ay, az = self.arm_size_mm
        body = ((-bx / 2, -by / 2, length), (bx / 2, by / 2, length + bz))
        arm = ((-ax / 2, 0.0, length + bz - az), (ax / 2, ay, length + bz))
        boxes = np.array([body, arm], dtype=np.float64)
        boxes[:, 0] -= m
        boxes[:, 1] += m
        return boxes

    def bounds_mm(self) -> npt.NDArray[np.float64]:
        """The grown volume's bounding box, (2, 3) lower and upper corner, tool frame, mm."""
        boxes = self.boxes_mm()
        r = self.shaft_radius_mm + self.margin_mm
        low = np.minimum(boxes[:, 0].min(axis=0), (-r, -r, -self.tip_margin_mm))
        high = np.maximum(boxes[:, 1].max(axis=0), (r, r, self.shaft_length_mm + self.margin_mm))
        return np.stack([low, high])


def inside_tool(
    points_mm: npt.NDArray[np.floating],
    tool_tip_mm: npt.ArrayLike,
    volume: ToolVolume,
) -> npt.NDArray[np.bool_]:
    """Which of ``points_mm`` ((N, 3), stage frame, mm) lie inside ``volume`` with the
    tip at ``tool_tip_mm`` ((3,) stage frame, mm): a (N,) boolean mask.

    One pass over the cloud tests the volume's bounding box (the tool is small, so few
    points pass); only those are tested against the shaft and the boxes."""
    points = np.asarray(points_mm)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    tip = np.asarray(tool_tip_mm, dtype=np.float64).reshape(-1)
    if tip.shape != (3,) or not np.all(np.isfinite(tip)):
        raise ValueError(f"the tool tip must be a finite (3,) point, got {tool_tip_mm}")
    inside = np.zeros(points.shape[0], dtype=bool)
    if points.shape[0] == 0:
        return inside
    low, high = volume.bounds_mm() + tip
    dtype = points.dtype if points.dtype.kind == "f" else np.float64
    low, high = low.astype(dtype), high.astype(dtype)
    # z first: the table and the samples lie below a tool that is up
    z = points[:, 2]
    candidates = np.flatnonzero((z >= low[2]) & (z <= high[2]))
    if candidates.size == 0:
        return inside
    near = np.take(points, candidates, axis=0)
    box = (
        (near[:, 0] >= low[0])
        & (near[:, 0] <= high[0])
        & (near[:, 1] >= low[1])
        & (near[:, 1] <= high[1])
    )
    candidates = candidates[box]
    if candidates.size == 0:
        return inside
    rel = np.take(points, candidates, axis=0).astype(np.float64) - tip
    r = volume.shaft_radius_mm + volume.margin_mm
    hit = (
        (rel[:, 2] >= -volume.tip_margin_mm)
        & (rel[:, 2] <= volume.shaft_length_mm + volume.margin_mm)
        & (rel[:, 0] ** 2 + rel[:, 1] ** 2 <= r * r)
    )
    for lo, hi in volume.boxes_mm():
        hit |= np.all((rel >= lo) & (rel <= hi), axis=1)
    inside[candidates[hit]] = True
    return inside


def points_outside_tool(
    points_mm: npt.NDArray[np.floating],
    tool_tip_mm: npt.ArrayLike,
    volume: ToolVolume,
) -> npt.NDArray[np.floating]:
    """``points_mm`` ((N, 3), stage frame, mm) without those inside ``volume`` with the tip
    at ``tool_tip_mm`` ((3,) stage frame, mm): (M, 3), M <= N, in their order."""
    points = np.asarray(points_mm)
    return np.compress(~inside_tool(points, tool_tip_mm, volume), points, axis=0)


def frame_without_tool(
    frame: RgbdFrame,
    stage_from_camera: npt.NDArray[np.floating],
    tool_tip_mm: npt.ArrayLike,
    volume: ToolVolume,
) -> RgbdFrame:
    """``frame`` with no depth (0, a hole) at the pixels whose stage-frame points
    (``stage_from_camera``: the 4x4 camera -> stage pose, mm) lie inside ``volume`` with
    the tip at ``tool_tip_mm`` ((3,) stage frame, mm); the color image is kept. Every
    cloud made from the frame then leaves the tool out, as the live feed does."""
    from analysis.geometry import CloudProjector

    cloud = CloudProjector(frame.intrinsics, stage_from_camera).points(frame.depth_mm)
    inside = inside_tool(cloud.points_mm, tool_tip_mm, volume)
    if not inside.any():
        return frame
    depth = np.array(frame.depth_mm, dtype=np.float32, copy=True)
    depth.reshape(-1)[cloud.pixels[inside]] = 0.0
    return dataclasses.replace(frame, depth_mm=depth)
