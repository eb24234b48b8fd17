"""Probability maps from classified probes, the boundary they imply, and its error.

Radial interpolation (the paper's spokes): a point at polar (r, θ) about the spokes'
centre takes, on each of the two spokes around θ, the value linearly interpolated at
radius r along that spoke (held constant past its ends), then blends the two linearly
in angle. It reproduces every probe value exactly and stays between its neighbours.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Spoke:
    """The probes along one spoke: angle (deg), radii (mm, increasing), values."""

    angle_deg: float
    radii_mm: npt.NDArray[np.floating]
    values: npt.NDArray[np.floating]


def spokes_from_plan(
    spoke_of_target: Sequence[int],
    radius_of_target_mm: Sequence[float],
    angles_deg: Sequence[float],
    values: Sequence[float],
) -> list[Spoke]:
    """Group per-target values into spokes; the centre (spoke -1) joins every spoke at r=0."""
    spoke_index = np.asarray(spoke_of_target)
    radius = np.asarray(radius_of_target_mm, dtype=np.float64)
    value = np.asarray(values, dtype=np.float64)
    centre = value[spoke_index == -1]
    out = []
    for k, angle in enumerate(angles_deg):
        mask = spoke_index == k
        r, v = radius[mask], value[mask]
        if centre.size:
            r = np.concatenate([[0.0], r])
            v = np.concatenate([[centre.mean()], v])
        order = np.argsort(r)
        out.append(Spoke(float(angle), r[order], v[order]))
    return out


def radial_map(
    center_xy_mm: tuple[float, float],
    spokes: Sequence[Spoke],
    points_xy_mm: npt.NDArray[np.floating],
) -> npt.NDArray[np.floating]:
    """Radially interpolated values at ``points_xy_mm`` (N, 2); shape (N,)."""
    if len(spokes) < 2:
        raise ValueError("radial interpolation needs at least two spokes")
    order = np.argsort([s.angle_deg % 360 for s in spokes])
    spokes = [spokes[i] for i in order]
    angles = np.array([s.angle_deg % 360 for s in spokes])
    d = np.asarray(points_xy_mm, dtype=np.float64) - np.asarray(center_xy_mm)
    r = np.hypot(d[:, 0], d[:, 1])
    theta = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360
    along = np.stack([np.interp(r, s.radii_mm, s.values) for s in spokes])  # (S, N)
    upper = np.searchsorted(angles, theta, side="right") % len(spokes)
    lower = (upper - 1) % len(spokes)
    span = (angles[upper] - angles[lower]) % 360
    span = np.where(span == 0, 360.0, span)
    weight = ((theta - angles[lower]) % 360) / span
    columns = np.arange(d.shape[0])
    return (1 - weight) * along[lower, columns] + weight * along[upper, columns]


def spoke_crossings(spokes: Sequence[Spoke], level: float = 0.5) -> list[float | None]:
    """Radius (mm) where each spoke's value first crosses ``level`` going outward."""
    out: list[float | None] = []
    for spoke in spokes:
        above = spoke.values >= level
        crossing = None
        for i in range(len(spoke.values) - 1):
            if above[i] != above[i + 1]:
                v0, v1 = spoke.values[i], spoke.values[i + 1]
                t = (level - v0) / (v1 - v0)
                crossing = float(
                    spoke.radii_mm[i] + t * (spoke.radii_mm[i + 1] - spoke.radii_mm[i])
                )
                break
        out.append(crossing)
    return out


def boundary_error_mm(
    estimated_xy_mm: npt.NDArray[np.floating], true_xy_mm: npt.NDArray[np.floating]
) -> tuple[float, float]:
    """Mean and maximum distance (mm) from estimated boundary points to the true boundary
    (a densely sampled closed polyline, (M, 2))."""
    truth = np.asarray(true_xy_mm, dtype=np.float64)
    a = truth
    b = np.roll(truth, -1, axis=0)
    distances = []
    for p in np.asarray(estimated_xy_mm, dtype=np.float64):
        ab = b - a
        t = np.clip(((p - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-12), 0, 1)
        nearest = a + t[:, None] * ab
        distances.append(float(np.min(np.hypot(*(nearest - p).T))))
    if not distances:
        raise ValueError("no estimated boundary points to compare")
    return float(np.mean(distances)), float(np.max(distances))
