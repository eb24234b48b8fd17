"""The classifier a simulated scene trains for itself: where its class boundary falls."""

from __future__ import annotations

import numpy as np
import pytest

from app.classifiers.scene_model import _probe_row, edge_points, train_scene_model
from hardware.sim.bench import SimBench

# One worker: its tests share the trained models.
pytestmark = pytest.mark.xdist_group("sim_model")

TPU_EDGE_MM = 14.0  # the concentric scene's TPU disc, centred on (100, 100)


def _tpu_crossing_mm(model, bench: SimBench, angle_rad: float) -> float:
    """Where P(tpu) falls through 0.5 walking out from the disc's centre, mm from it."""
    radii = np.arange(12.6, 15.41, 0.2)
    direction = np.array([np.cos(angle_rad), np.sin(angle_rad)])
    p = []
    for r in radii:
        x, y = np.array([100.0, 100.0]) + r * direction
        row = _probe_row(bench, float(x), float(y))
        assert row is not None
        p.append(dict(zip(model.classes, model.predict_proba([row])[0]))["tpu"])
    p = np.array(p)
    first_out = int(np.argmax(p < 0.5))
    assert first_out > 0 and p[:first_out].min() >= 0.5, p.round(2)
    a, b = p[first_out - 1], p[first_out]
    return float(radii[first_out - 1] + 0.2 * (a - 0.5) / (a - b))


def test_edge_points_straddle_each_outline_and_carry_the_material_under_them():
    bench = SimBench("concentric", seed=3)
    points = edge_points(bench, 36, spread_mm=1.5, seed=0)
    r = np.hypot(*(np.array([(x, y) for x, y, _ in points]) - 100.0).T)
    near = [min(abs(r_i - edge) for edge in (14.0, 26.0, 40.0)) for r_i in r]
    assert max(near) <= 1.5 + 0.02  # the outline is a polygon inscribed in the circle
    inside = {m for (x, y, m), r_i in zip(points, r) if 12.5 < r_i < 14.0}
    outside = {m for (x, y, m), r_i in zip(points, r) if 14.0 < r_i < 15.5}
    assert inside == {"tpu"} and outside == {"pla5"}
    assert "table" not in {m for _, _, m in points}  # beyond the base: left out
    assert 36 * 2 <= len(points) <= 36 * 3


@pytest.fixture(scope="module")
def models():
    return {
        "whole contacts": train_scene_model("concentric", per_edge=0, sensors="all"),
        "with edges": train_scene_model("concentric"),
    }


@pytest.mark.parametrize("angle_deg", [110.0, 290.0])
def test_edge_probes_put_the_class_boundary_on_the_edge_not_inside_it(models, angle_deg):
    # Whole contacts only (all sensors, as the paper): the SVM never saw a partial
    # contact, so where it gives up on TPU is an accident of its margin (on the ideal
    # bench 0.25-0.45 mm inside the edge, under the evidence noise about 0.8 mm outside).
    # With edge probes: on the edge.
    bench = SimBench("concentric", seed=5)
    bench.home()
    angle = np.deg2rad(angle_deg)
    assert abs(_tpu_crossing_mm(models["whole contacts"], bench, angle) - TPU_EDGE_MM) > 0.2
    crossing = _tpu_crossing_mm(models["with edges"], bench, angle)
    assert crossing == pytest.approx(TPU_EDGE_MM, abs=0.15)


def _rows(rng, n, separating: str):
    """Feature rows of two classes that only the ``separating`` sensor tells apart."""
    from analysis.features import FORCE_FEATURES, mfcc_names

    labels = ["a", "b"] * (n // 2)
    rows = []
    for label in labels:
        shift = 5.0 if label == "b" else 0.0
        row = {}
        for name in FORCE_FEATURES:
            row[name] = rng.normal(shift if separating == "force" else 0.0, 1.0)
        for name in mfcc_names("left") + mfcc_names("right"):
            row[name] = rng.normal(shift if separating == "audio" else 0.0, 1.0)
        rows.append(row)
    return rows, labels


def test_the_sensor_set_is_the_one_that_cross_validates_best_the_simpler_on_a_tie():
    from app.classifiers.scene_model import choose_sensors

    rng = np.random.default_rng(4)
    rows, labels = _rows(rng, 60, "force")
    model, metrics = choose_sensors(rows, labels)
    assert model.sensors == "force" and metrics.cv_accuracy_mean > 0.9
    rows, labels = _rows(rng, 60, "audio")
    assert choose_sensors(rows, labels)[0].sensors in ("audio", "all")
    assert choose_sensors(rows, labels, choices=("audio", "all"))[0].sensors == "audio"


def test_a_flush_pla5_inlay_in_pla15_is_read_as_pla5_where_force_tells_them_apart():
    """The flush inlay scene (docs/scenes/flush.toml): stiffness alone separates the two
    plastics by 19 SDs, their sounds barely; the scene classifier must say PLA 5 % on
    the inlay and PLA 15 % on the block, not drown the force in 24 MFCCs."""
    from pathlib import Path

    from hardware.sim.scene import load_scene

    scene = load_scene(Path(__file__).parents[1] / "docs" / "scenes" / "flush.toml")
    model = train_scene_model(scene)
    assert model.sensors == "force"
    bench = SimBench(scene, seed=3)
    bench.home()
    spots = (((104.0, 97.0), "pla5"), ((98.0, 90.0), "pla5"), ((80.0, 80.0), "pla15"))
    for (x, y), material in spots:
        row = _probe_row(bench, x, y)
        assert row is not None
        p = dict(zip(model.classes, model.predict_proba([row])[0]))
        assert max(p, key=p.__getitem__) == material, (x, y, p)


def test_a_sensor_set_that_moves_from_one_session_to_the_next_loses_to_a_steadier_one():
    """Audio that separates the classes within each session but shifts between them (a
    remounted lead's hum): pooled 3-fold cross-validation prefers it, leaving one
    session out shows it does not carry over, and force is chosen."""
    from analysis.features import FORCE_FEATURES, mfcc_names
    from app.classifiers.scene_model import choose_sensors

    rng = np.random.default_rng(5)
    rows, labels, groups = [], [], []
    for session in range(3):
        for k in range(30):
            label = "ab"[k % 2]
            row = {n: rng.normal(1.0 if label == "b" else 0.0, 1.0) for n in FORCE_FEATURES}
            for n in mfcc_names("left") + mfcc_names("right"):
                row[n] = rng.normal((3.0 if label == "b" else 0.0) + 6.0 * session, 0.3)
            rows.append(row)
            labels.append(label)
            groups.append(session)
    pooled, _ = choose_sensors(rows, labels)
    assert pooled.sensors in ("audio", "all")
    by_session, _ = choose_sensors(rows, labels, groups=groups)
    assert by_session.sensors == "force"
