"""Train from sessions, then classify every probe of a new scan with the model."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from app.recording.session import SessionReader

# One worker: its tests share the recorded sessions.
pytestmark = pytest.mark.xdist_group("train_cli")

EXE = str(Path(sys.executable).with_name("delineate"))


def run(*args: str) -> str:
    return subprocess.run(
        [EXE, *args], capture_output=True, text=True, check=True, timeout=600
    ).stdout


def classified_scan(sample: str, model: Path, session: Path) -> list[str]:
    """The arguments of a 2 x 2 raster on ``sample`` classified by ``model`` into ``session``."""
    return [
        "scan",
        "--sample",
        sample,
        "--n",
        "2",
        "--m",
        "2",
        "--model",
        str(model),
        "--session",
        str(session),
    ]


@pytest.fixture(scope="module")
def labelled_sessions(tmp_path_factory) -> list[str]:
    """Three small scans of the materials scene: one labelled by the user, two by the
    simulator's ground truth."""
    root = tmp_path_factory.mktemp("labelled")
    sessions = []
    for sample, label in (("pla5", ["--label", "pla5"]), ("tpu", []), ("porcine", [])):
        directory = root / sample
        run(
            "scan",
            "--sample",
            sample,
            "--n",
            "4",
            "--m",
            "4",
            "--step-mm",
            "2",
            "--session",
            str(directory),
            *label,
        )
        sessions.append(str(directory))
    return sessions


def test_train_from_sessions_then_scan_with_the_model(tmp_path, labelled_sessions):
    sessions = labelled_sessions
    model_path = tmp_path / "model.skops"
    metrics = json.loads(
        run(
            "train",
            "--sessions",
            *sessions,
            "--out",
            str(model_path),
            "--model",
            "svm",
            "--sensors",
            "all",
            "--json",
        )
    )
    assert metrics["classes"] == ["pla5", "porcine", "tpu"]
    assert metrics["accuracy"] >= 0.9 and model_path.exists()

    scan = tmp_path / "classified"
    run(*classified_scan("tpu", model_path, scan))
    reader = SessionReader(scan)
    probes = reader.probes()
    assert len(probes) == 4
    assert all(p["prediction"]["predicted"] == "tpu" for p in probes)
    assert all(abs(sum(p["prediction"]["probabilities"].values()) - 1) < 1e-6 for p in probes)
    assert [e["kind"] for e in reader.events()].count("prediction") == 4


def test_a_missing_model_is_refused_before_a_session_is_made(tmp_path):
    result = subprocess.run(
        [
            EXE,
            "scan",
            "--sample",
            "tpu",
            "--model",
            str(tmp_path / "none.skops"),
            "--session",
            str(tmp_path / "s"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 2 and "no model file" in result.stderr
    assert not (tmp_path / "s").exists()


def _session_with_jobs(directory: Path, bench: str, jobs: list[tuple[str, str | None, int]]):
    """A session on ``bench`` (``sim``: the materials scene) holding ``jobs``: (kind, label,
    number of probes at the TPU sample's centre, each with one made-up feature)."""
    from app.recording.session import Session
    from hardware.sim.bench import SimBench
    from tests.conftest import probe_at

    sim = SimBench("materials", seed=0)
    sim.home()
    x, y = sim.scene.sample("tpu").center_xy_mm
    trace = probe_at(sim, x, y)
    session = Session.create(directory, {"bench": bench, "scene": "materials"})
    try:
        for kind, label, count in jobs:
            job = session.add_job(kind, {"plan": {}, "label": label})
            for index in range(count):
                session.record_probe(job, index, trace, None, {"stiffness_n_per_mm": 7.9})
    finally:
        session.close()


def test_a_jobs_own_label_wins_over_the_simulators_ground_truth(tmp_path):
    from app.experiments.training import labelled_rows

    _session_with_jobs(tmp_path / "s", "sim", [("scan", "mystery", 2), ("scan", None, 3)])
    rows, labels = labelled_rows([tmp_path / "s"])
    assert labels == ["mystery"] * 2 + ["tpu"] * 3  # the user's word, then the truth
    assert rows[0] == {"stiffness_n_per_mm": 7.9}


def test_a_real_bench_session_trains_from_its_labelled_jobs_only(tmp_path):
    import pytest

    from app.experiments.training import labelled_rows
    from app.recording.session import SessionError

    # a console session: the operator homed first (a job without probes), then labelled
    _session_with_jobs(tmp_path / "ok", "serial", [("home", None, 0), ("scan", "tpu", 3)])
    _rows, labels = labelled_rows([tmp_path / "ok"])
    assert labels == ["tpu"] * 3
    _session_with_jobs(tmp_path / "bad", "serial", [("scan", "tpu", 1), ("scan", None, 2)])
    with pytest.raises(SessionError, match=r"job 2 has no label .* scan --label"):
        labelled_rows([tmp_path / "bad"])


PLUGIN = """
import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin

from analysis.models import register_classifier


class SoftCentroid(ClassifierMixin, BaseEstimator):
    \"\"\"Nearest class centroid, with a softmax of minus the distances as probabilities.\"\"\"

    def __init__(self, temperature=1.0):
        self.temperature = temperature

    def fit(self, x, y):
        self.classes_ = np.unique(y)
        self.centroids_ = np.array([x[y == c].mean(axis=0) for c in self.classes_])
        return self

    def predict_proba(self, x):
        d = np.linalg.norm(x[:, None, :] - self.centroids_[None], axis=2)
        e = np.exp(-(d - d.min(axis=1, keepdims=True)) / self.temperature)
        return e / e.sum(axis=1, keepdims=True)

    def predict(self, x):
        return self.classes_[np.argmax(self.predict_proba(x), axis=1)]


@register_classifier("softcentroid", trusted=("mylab_centroid.SoftCentroid",))
def soft_centroid(seed):
    return SoftCentroid()
"""


def test_a_plug_in_classifier_kind_trains_saves_loads_and_classifies_a_scan(
    tmp_path, labelled_sessions
):
    """A lab's own classifier, in its own module: no edit of the application."""
    (tmp_path / "mylab_centroid.py").write_text(PLUGIN)
    env = {
        **os.environ,
        "DELINEATE_PLUGINS": "mylab_centroid",
        "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }

    def delineate(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [EXE, *args], capture_output=True, text=True, check=check, timeout=600, env=env
        )

    model_path = tmp_path / "centroid.skops"
    train = delineate(
        "train",
        "--sessions",
        *labelled_sessions,
        "--out",
        str(model_path),
        "--model",
        "softcentroid",
        "--json",
    )
    metrics = json.loads(train.stdout)
    assert metrics["model"] == "softcentroid" and metrics["accuracy"] >= 0.9
    scan = tmp_path / "classified"
    delineate(*classified_scan("porcine", model_path, scan))
    reader = SessionReader(scan)
    predictions = [p["prediction"] for p in reader.probes()]
    reader.close()
    assert [p["predicted"] for p in predictions] == ["porcine"] * 4
    assert all(abs(sum(p["probabilities"].values()) - 1) < 1e-6 for p in predictions)

    # without the plug-in its files are refused (they would hold an unknown type) ...
    bare = {k: v for k, v in env.items() if k != "DELINEATE_PLUGINS"}
    refused = subprocess.run(
        [
            EXE,
            "scan",
            "--sample",
            "tpu",
            "--n",
            "1",
            "--m",
            "1",
            "--model",
            str(model_path),
            "--session",
            str(tmp_path / "refused"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=bare,
    )
    assert refused.returncode == 2
    assert "holds the type mylab_centroid.SoftCentroid" in refused.stderr
    # ... and an unknown kind is named with the known ones, before any session is read
    unknown = delineate(
        "train",
        "--sessions",
        "/nonexistent",
        "--out",
        str(tmp_path / "x.skops"),
        "--model",
        "forest",
        check=False,
    )
    assert unknown.returncode == 2
    assert "unknown model 'forest'; choose one of svm, mlp, softcentroid" in unknown.stderr
