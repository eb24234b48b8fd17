"""Small numerical helpers shared by the parts of the active search.

Points are (N, 2) arrays of stage-frame coordinates, mm; times are s.
"""

from __future__ import annotations

import numpy as np

from analysis.planning import MotionModel


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise Euclidean distances (A, B) between (A, 2) and (B, 2) points."""
    squared = (a * a).sum(axis=1)[:, None] + (b * b).sum(axis=1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(squared, 0.0))


def normal_cdf(z: np.ndarray) -> np.ndarray:
    """The standard normal CDF Phi of ``z``, elementwise (float64, same shape)."""
    from scipy.special import ndtr

    return np.asarray(ndtr(z), dtype=np.float64)


def move_times_s(start: np.ndarray, ends: np.ndarray, motion: MotionModel) -> np.ndarray:
    """Stage move time (s) from ``start`` (2,) to each of ``ends`` (M, 2), mm: each axis's
    trapezoidal profile, the slower axis sets the time (as ``MotionModel.move_time_s``)."""
    d = np.abs(ends - start[None, :])
    rate, accel = motion.xy_rate_mm_s, motion.xy_accel_mm_s2
    full = d / rate + rate / accel
    short = 2.0 * np.sqrt(d / accel)
    return np.where(d >= rate * rate / accel, full, short).max(axis=1)


def radical_inverse(n: int, base: int) -> float:
    """The van der Corput radical inverse of ``n`` in ``base`` (one Halton coordinate)."""
    value, scale = 0.0, 1.0 / base
    while n:
        n, digit = divmod(n, base)
        value += digit * scale
        scale /= base
    return value
