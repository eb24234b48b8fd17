"""Hand-eye registration camera -> stage from the tool's laser spot.

The pieces of the paper's calibration, each usable alone:

* :func:`find_laser_spot`: the green spot's subpixel centroid in an RGB image, refusing
  frames with no spot, several spots or a saturated one;
* :func:`depth_at`: a robust depth at a pixel from its neighbourhood, refusing holes;
* :func:`umeyama`: the least-squares similarity transform (scale, rotation, translation)
  between two point sets, never a reflection (Umeyama, TPAMI 1991);
* :func:`fit_similarity`: that fit with outlier rejection, residuals and a leave-one-out
  (target) error that is not the fit's own residual.

Frames: camera points are in the RealSense camera frame (x right, y down, z forward),
stage points in the stage frame; both in millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage


class RegistrationError(ValueError):
    """The data cannot give a calibration (the message says why and what to do)."""


# -- the laser spot ------------------------------------------------------------------------------


@dataclass(frozen=True)
class LaserSpot:
    """A detected spot: subpixel centre (u, v) in pixels, its area and peak."""

    u: float
    v: float
    area_px: int
    peak: float
    """Peak contrast of green excess over the surroundings, counts."""


def greenness(color: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
    """Green excess ``G - (R + B) / 2`` per pixel (H, W), counts; green PLA scores too,
    which is why detection looks for a compact, bright, isolated blob."""
    c = color.astype(np.float32)
    return (c[..., 1] - np.float32(0.5) * (c[..., 0] + c[..., 2])).astype(np.float32)


def find_laser_spot(
    color: npt.NDArray[np.uint8],
    *,
    min_contrast: float = 50.0,
    min_excess: float = 130.0,
    window_px: int = 15,
    max_area_px: int = 400,
    min_area_px: int = 3,
    saturation: int = 255,
    max_saturated_px: int = 2,
) -> LaserSpot:
    """The laser spot's subpixel centroid in an (H, W, 3) RGB image.

    The spot is what stands out in green excess above its surroundings: a white top-hat
    of ``window_px`` removes every green surface wider than the window (green PLA) and
    keeps small bright blobs, and a laser is greener than any pigment (green excess above
    ``min_excess``). Exactly one blob of ``min_area_px``..``max_area_px`` pixels above
    both thresholds must exist; its centroid is weighted by the contrast.
    Raises ``RegistrationError`` for no spot, several spots, an oversized blob, or a
    spot with more than ``max_saturated_px`` saturated pixels (a clipped top makes the
    centroid wander: lower the laser power or the exposure).
    """
    if color.ndim != 3 or color.shape[2] != 3:
        raise RegistrationError(f"expected an (H, W, 3) RGB image, got shape {color.shape}")
    excess = greenness(color)
    contrast = np.asarray(ndimage.white_tophat(excess, size=window_px), dtype=np.float32)
    mask = (contrast > min_contrast) & (excess > min_excess)
    labelled: Any = ndimage.label(mask)
    labels: npt.NDArray[np.int32] = labelled[0]
    count = int(labelled[1])
    if count == 0:
        raise RegistrationError(
            "no laser spot in the image: is the laser on and the spot in the camera's view?"
        )
    sizes = np.bincount(labels.ravel())[1:]
    blobs = [i + 1 for i, s in enumerate(sizes) if s >= min_area_px]
    if not blobs:
        raise RegistrationError(
            f"no laser spot: only specks of {sizes.max()} px (at least {min_area_px} needed)"
        )
    if len(blobs) > 1:
        raise RegistrationError(
            f"{len(blobs)} candidate laser spots in the image: remove reflections or other "
            "green light from the view"
        )
    label = blobs[0]
    area = int(sizes[label - 1])
    if area > max_area_px:
        raise RegistrationError(
            f"the green blob covers {area} px (at most {max_area_px}): that is not a laser "
            "spot (a small green object in view?)"
        )
    rows, cols = np.nonzero(labels == label)
    saturated = int(np.count_nonzero(color[rows, cols, 1] >= saturation))
    if saturated > max_saturated_px:
        raise RegistrationError(
            f"the laser spot is saturated ({saturated} px at {saturation}): lower the laser "
            "power or the color exposure"
        )
    # The top-hat has no background left, so its flanks around the blob weigh in too.
    region = np.asarray(ndimage.binary_dilation(labels == label, iterations=4), dtype=bool)
    rr, cc = np.nonzero(region)
    weight = np.clip(contrast[rr, cc], 0.0, None)
    total = float(weight.sum())
    return LaserSpot(
        u=float((cc * weight).sum() / total),
        v=float((rr * weight).sum() / total),
        area_px=area,
        peak=float(contrast[rows, cols].max()),
    )


def depth_at(
    depth_mm: npt.NDArray[np.floating],
    u: float,
    v: float,
    *,
    radius_px: int = 3,
    min_valid_fraction: float = 0.6,
) -> float:
    """Median depth (mm) of the valid pixels within ``radius_px`` of (u, v).

    Raises ``RegistrationError`` when the neighbourhood is outside the image or fewer
    than ``min_valid_fraction`` of its pixels have depth (a hole at the spot).
    """
    h, w = depth_mm.shape
    cu, cv = int(round(u)), int(round(v))
    if not (radius_px <= cu < w - radius_px and radius_px <= cv < h - radius_px):
        raise RegistrationError(f"pixel ({u:.1f}, {v:.1f}) is too close to the image edge")
    patch = np.asarray(
        depth_mm[cv - radius_px : cv + radius_px + 1, cu - radius_px : cu + radius_px + 1],
        dtype=np.float64,
    )
    yy, xx = np.mgrid[-radius_px : radius_px + 1, -radius_px : radius_px + 1]
    disc = patch[xx**2 + yy**2 <= radius_px**2]
    valid = disc[disc > 0]
    if valid.size < min_valid_fraction * disc.size:
        raise RegistrationError(
            f"a depth hole at the spot ({disc.size - valid.size} of {disc.size} pixels have "
            f"no depth around ({u:.1f}, {v:.1f}))"
        )
    return float(np.median(valid))


# -- the similarity fit --------------------------------------------------------------------------


@dataclass(frozen=True)
class Similarity:
    """``dst ≈ scale * rotation @ src + translation`` (mm)."""

    scale: float
    rotation: npt.NDArray[np.float64]
    translation: npt.NDArray[np.float64]

    @property
    def matrix(self) -> npt.NDArray[np.float64]:
        """The 4x4 homogeneous transform."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: npt.NDArray[np.floating]) -> npt.NDArray[np.float64]:
        """Transform (N, 3) points."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation


def _check_points(src: npt.NDArray[np.float64], dst: npt.NDArray[np.float64]) -> None:
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise RegistrationError(f"need two (N, 3) point sets, got {src.shape} and {dst.shape}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise RegistrationError("the points contain NaN or infinite values")
    if src.shape[0] < 3:
        raise RegistrationError(f"{src.shape[0]} points are too few (at least 3, better 10+)")
    for name, p in (("camera", src), ("stage", dst)):
        centred = p - p.mean(axis=0)
        singular = np.linalg.svd(centred, compute_uv=False)
        if singular[1] < 1e-6 * max(singular[0], 1e-12) or singular[1] < 1e-3:
            raise RegistrationError(
                f"the {name} points are collinear: a line leaves the rotation about it "
                "undetermined; spread the calibration points over an area"
            )


def umeyama(
    src: npt.NDArray[np.floating], dst: npt.NDArray[np.floating], *, with_scale: bool = True
) -> Similarity:
    """Least-squares similarity taking ``src`` (N, 3) onto ``dst`` (N, 3), no reflection."""
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    _check_points(a, b)
    mean_a, mean_b = a.mean(axis=0), b.mean(axis=0)
    ca, cb = a - mean_a, b - mean_b
    covariance = cb.T @ ca / a.shape[0]
    u, d, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0  # the closest rotation, not a reflection
    rotation = u @ sign @ vt
    variance_a = float((ca**2).sum() / a.shape[0])
    scale = float(np.trace(np.diag(d) @ sign) / variance_a) if with_scale else 1.0
    translation = mean_b - scale * rotation @ mean_a
    return Similarity(scale, rotation, translation)


@dataclass(frozen=True)
class FitReport:
    """A similarity fit with its honest error figures (mm)."""

    transform: Similarity
    residuals_mm: npt.NDArray[np.float64]
    """Euclidean fit residual of every point (N,), inliers and outliers alike."""
    inliers: npt.NDArray[np.bool_]
    loo_errors_mm: npt.NDArray[np.float64]
    """For each inlier: its error under the fit of all the other inliers."""

    @property
    def mean_error_mm(self) -> float:
        return float(self.residuals_mm[self.inliers].mean())

    @property
    def std_error_mm(self) -> float:
        return float(self.residuals_mm[self.inliers].std(ddof=1))

    @property
    def loo_error_mm(self) -> float:
        """Mean leave-one-out (target registration) error, mm."""
        return float(self.loo_errors_mm.mean())

    @property
    def n_points(self) -> int:
        return int(self.inliers.sum())

    @property
    def n_outliers(self) -> int:
        return int((~self.inliers).sum())


def fit_similarity(
    camera_mm: npt.NDArray[np.floating],
    stage_mm: npt.NDArray[np.floating],
    *,
    with_scale: bool = True,
    outlier_mads: float = 4.0,
    min_outlier_mm: float = 3.0,
    max_outlier_share: float = 0.2,
    max_mean_error_mm: float = 10.0,
) -> FitReport:
    """Fit ``stage ≈ s R camera + t`` with outlier rejection and leave-one-out errors.

    A point is an outlier when its residual exceeds both ``min_outlier_mm`` and the
    median plus ``outlier_mads`` scaled MADs; the fit is redone without outliers until
    none are left, but never drops more than ``max_outlier_share`` of the points (then
    ``RegistrationError``: the data, not a few points, are bad), and a fit whose mean
    residual exceeds ``max_mean_error_mm`` is refused too.
    """
    src = np.asarray(camera_mm, dtype=np.float64)
    dst = np.asarray(stage_mm, dtype=np.float64)
    _check_points(src, dst)
    inliers = np.ones(src.shape[0], dtype=bool)
    while True:
        transform = umeyama(src[inliers], dst[inliers], with_scale=with_scale)
        residuals = np.linalg.norm(transform.apply(src) - dst, axis=1)
        r = residuals[inliers]
        median = float(np.median(r))
        mad = 1.4826 * float(np.median(np.abs(r - median)))
        limit = max(min_outlier_mm, median + outlier_mads * mad)
        worst = int(np.argmax(np.where(inliers, residuals, -np.inf)))
        if residuals[worst] <= limit:
            break
        if (~inliers).sum() + 1 > max_outlier_share * src.shape[0]:
            raise RegistrationError(
                f"more than {max_outlier_share:.0%} of the points disagree with any fit "
                f"(residuals up to {residuals.max():.1f} mm): check the spot detection and "
                "that the camera did not move during calibration"
            )
        inliers[worst] = False
        if inliers.sum() < 4:
            raise RegistrationError("too few consistent points remain after outlier rejection")
    mean_error = float(residuals[inliers].mean())
    if mean_error > max_mean_error_mm:
        raise RegistrationError(
            f"the points do not fit any similarity transform (mean residual {mean_error:.1f} "
            f"mm): were the camera points matched to the right stage points?"
        )
    index = np.flatnonzero(inliers)
    loo = np.empty(index.size)
    for k, i in enumerate(index):
        others = index[index != i]
        held_out = umeyama(src[others], dst[others], with_scale=with_scale)
        loo[k] = float(np.linalg.norm(held_out.apply(src[i : i + 1])[0] - dst[i]))
    return FitReport(transform, residuals, inliers, loo)


def rotation_angle_deg(a: npt.NDArray[np.floating], b: npt.NDArray[np.floating]) -> float:
    """Angle of the rotation taking 3x3 rotation ``a`` to ``b``, degrees."""
    relative = np.asarray(b, dtype=np.float64) @ np.asarray(a, dtype=np.float64).T
    cosine = (np.trace(relative) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
