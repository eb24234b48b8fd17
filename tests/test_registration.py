"""Laser-spot detection, robust depth and the similarity fit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from analysis.registration import (
    RegistrationError,
    depth_at,
    find_laser_spot,
    fit_similarity,
    rotation_angle_deg,
    umeyama,
)


def _random_pose(seed: int, scale: float = 1.0):
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(random_state=seed).as_matrix()
    return scale, rotation, rng.uniform(-300, 300, 3)


def _points(seed: int, n: int = 30) -> np.ndarray:
    return np.random.default_rng(seed).uniform([-60, -60, 280], [60, 60, 380], size=(n, 3))


def test_umeyama_recovers_a_similarity_exactly():
    scale, rotation, translation = _random_pose(1, scale=1.02)
    src = _points(2)
    dst = scale * src @ rotation.T + translation
    fit = umeyama(src, dst)
    assert fit.scale == pytest.approx(1.02, abs=1e-9)
    assert np.allclose(fit.rotation, rotation, atol=1e-9)
    assert np.allclose(fit.translation, translation, atol=1e-6)
    assert np.allclose(fit.apply(src), dst, atol=1e-6)


def test_umeyama_never_returns_a_reflection():
    src = _points(3)
    mirrored = src * np.array([1.0, 1.0, -1.0])  # only a reflection maps one onto the other
    fit = umeyama(src, mirrored)
    assert np.linalg.det(fit.rotation) == pytest.approx(1.0)


def test_collinear_or_too_few_points_are_refused():
    line = np.outer(np.linspace(0, 100, 10), [1.0, 2.0, 0.5])
    with pytest.raises(RegistrationError, match="collinear"):
        umeyama(line, line + 5)
    with pytest.raises(RegistrationError, match="too few"):
        umeyama(_points(4, n=2), _points(5, n=2))
    with pytest.raises(RegistrationError, match=r"\(N, 3\)"):
        umeyama(_points(4, n=5), _points(5, n=6))


def test_an_outlier_is_rejected_and_the_loo_error_is_not_the_residual():
    _, rotation, translation = _random_pose(6)
    rng = np.random.default_rng(7)
    src = _points(8, n=25)
    dst = src @ rotation.T + translation + rng.normal(0, 0.5, size=src.shape)
    dst[4] += [15.0, 0, 0]  # a spot found on a reflection
    report = fit_similarity(src, dst)
    assert not report.inliers[4] and report.n_outliers == 1
    assert rotation_angle_deg(rotation, report.transform.rotation) < 0.3
    assert 0.4 < report.mean_error_mm < 1.0
    assert report.loo_error_mm > report.mean_error_mm  # held-out points fit worse
    assert report.residuals_mm[4] > 10


def test_bad_data_everywhere_is_an_error_not_a_fit():
    rng = np.random.default_rng(9)
    src = _points(10, n=20)
    with pytest.raises(RegistrationError, match="do not fit"):
        fit_similarity(src, rng.uniform(0, 200, size=src.shape))


def _image_with_spots(centres, *, sigma=2.2, peak=0.9, background=(60, 64, 70)):
    image = np.empty((120, 160, 3), dtype=np.float64)
    image[:] = background
    vv, uu = np.mgrid[0:120, 0:160]
    for u, v in centres:
        weight = np.minimum(1.0, peak * np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma**2)))
        image = image * (1 - weight[..., None]) + np.array([40, 255, 70]) * weight[..., None]
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def test_the_spot_centroid_is_subpixel():
    for u, v in [(40.3, 50.7), (101.55, 80.2), (77.9, 33.35)]:
        spot = find_laser_spot(_image_with_spots([(u, v)]))
        assert abs(spot.u - u) < 0.1 and abs(spot.v - v) < 0.1


def test_green_material_is_not_a_spot_but_a_spot_on_it_is_found():
    image = _image_with_spots([(90.4, 60.6)], background=(36, 144, 63))  # green PLA, lit
    spot = find_laser_spot(image)
    assert abs(spot.u - 90.4) < 0.15 and abs(spot.v - 60.6) < 0.15
    with pytest.raises(RegistrationError, match="no laser spot"):
        find_laser_spot(_image_with_spots([], background=(36, 144, 63)))


def test_no_spot_two_spots_and_a_saturated_spot_are_refused():
    with pytest.raises(RegistrationError, match="no laser spot"):
        find_laser_spot(_image_with_spots([]))
    with pytest.raises(RegistrationError, match="2 candidate laser spots"):
        find_laser_spot(_image_with_spots([(40, 40), (120, 90)]))
    with pytest.raises(RegistrationError, match="saturated"):
        find_laser_spot(_image_with_spots([(60, 60)], sigma=3.0, peak=2.0))  # clipped top


def test_depth_at_the_spot_is_robust_and_refuses_holes():
    rng = np.random.default_rng(12)
    depth = np.full((100, 100), 340.0) + rng.normal(0, 0.5, (100, 100))
    depth[50, 50] = 900.0  # one wild pixel does not move the median
    assert depth_at(depth, 50.2, 49.8) == pytest.approx(340.0, abs=0.3)
    holed = depth.copy()
    holed[46:55, 46:55] = 0.0
    with pytest.raises(RegistrationError, match="depth hole"):
        depth_at(holed, 50, 50)
    with pytest.raises(RegistrationError, match="edge"):
        depth_at(depth, 1.0, 50.0)
