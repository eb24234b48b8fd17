"""Material classifiers on small simulated sets: training, saving, refusing bad input."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.features import audio_window, probe_features
from analysis.models import ModelError, feature_names, load, save, train
from hardware.sim.bench import SimBench
from tests.conftest import probe_at, raster_points

# One worker: its tests share the trained models.
pytestmark = pytest.mark.xdist_group("models")

MATERIALS = ("pla15", "tpu", "porcine")


@pytest.fixture(scope="module")
def dataset():
    bench = SimBench("materials", seed=11)
    bench.home()
    rows, labels = [], []
    for name in MATERIALS:
        for x, y in raster_points(bench.scene.sample(name).center_xy_mm, n=4, step_mm=2.0):
            trace = probe_at(bench, x, y)
            t0, t1 = audio_window(trace)
            clip = bench.audio.clip(t0, t1)
            rows.append(probe_features(trace, clip))
            labels.append(name)
    return rows, labels


@pytest.mark.parametrize("kind", ["svm", "mlp"])
@pytest.mark.parametrize("sensors", ["force", "mic_left", "mic_right", "audio", "all"])
def test_models_separate_the_materials(dataset, kind, sensors):
    """Each sensor set alone tells these three materials apart on the simulator, on
    held-out probes and in stratified cross-validation."""
    rows, labels = dataset
    model, metrics = train(rows, labels, kind=kind, sensors=sensors, seed=0)
    assert metrics.classes == sorted(MATERIALS)
    assert metrics.accuracy >= 0.9
    assert metrics.cv_accuracy_mean >= 0.85 and 0 <= metrics.cv_accuracy_sd < 0.2
    assert all(recall >= 0.75 for recall in metrics.per_class_recall.values())
    assert np.array(metrics.confusion).sum() == metrics.n_test
    assert model.predict(rows[:1]) == [labels[0]]
    probabilities = model.predict_proba(rows)
    assert probabilities.shape == (len(rows), 3)
    assert np.allclose(probabilities.sum(axis=1), 1.0)


def test_save_load_round_trip(dataset, tmp_path):
    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="all")
    path = save(model, tmp_path / "model.skops")
    back = load(path)
    assert back.feature_names == model.feature_names and back.classes == model.classes
    assert back.sensors == "all" and "scikit-learn" in back.versions
    assert np.allclose(back.predict_proba(rows), model.predict_proba(rows))
    assert back.metrics["accuracy"] == model.metrics["accuracy"]


def test_mismatched_features_are_refused(dataset):
    rows, labels = dataset
    model, _ = train(rows, labels, kind="svm", sensors="all")
    force_only = [{k: v for k, v in r.items() if "mfcc" not in k} for r in rows]
    with pytest.raises(ModelError, match="needs features the data lacks: mic_left_mfcc_01"):
        model.predict(force_only)


def test_bad_training_input_is_refused(dataset):
    rows, labels = dataset
    with pytest.raises(ModelError, match="at least two classes"):
        train(rows[:12], labels[:12])
    with pytest.raises(ModelError, match="at least 4 probes"):
        train(rows[:18], labels[:18])  # 16 PLA, 2 TPU
    with pytest.raises(ModelError, match="unknown sensor set"):
        feature_names("thermal")
    with pytest.raises(ModelError, match="unknown model"):
        train(rows, labels, kind="forest")


def test_a_file_that_is_not_a_model_is_refused(tmp_path):
    bad = tmp_path / "model.skops"
    bad.write_bytes(b"not a zip at all")
    with pytest.raises(ModelError, match="not a skops model file"):
        load(bad)
    with pytest.raises(ModelError, match="no model file"):
        load(tmp_path / "missing.skops")
