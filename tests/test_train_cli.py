"""Train from sessions, then classify every probe of a new scan with the model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from app.session import SessionReader

EXE = str(Path(sys.executable).with_name("delineate"))


def run(*args: str) -> str:
    return subprocess.run(
        [EXE, *args], capture_output=True, text=True, check=True, timeout=600
    ).stdout


def test_train_from_sessions_then_scan_with_the_model(tmp_path):
    sessions = []
    for sample, label in (("pla5", ["--label", "pla5"]), ("tpu", []), ("porcine", [])):
        directory = tmp_path / sample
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
    run(
        "scan",
        "--sample",
        "tpu",
        "--n",
        "2",
        "--m",
        "2",
        "--model",
        str(model_path),
        "--session",
        str(scan),
    )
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
    from app.session import Session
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
    from app.training import labelled_rows

    _session_with_jobs(tmp_path / "s", "sim", [("scan", "mystery", 2), ("scan", None, 3)])
    rows, labels = labelled_rows([tmp_path / "s"])
    assert labels == ["mystery"] * 2 + ["tpu"] * 3  # the user's word, then the truth
    assert rows[0] == {"stiffness_n_per_mm": 7.9}


def test_a_real_bench_session_trains_from_its_labelled_jobs_only(tmp_path):
    import pytest

    from app.session import SessionError
    from app.training import labelled_rows

    # a console session: the operator homed first (a job without probes), then labelled
    _session_with_jobs(tmp_path / "ok", "serial", [("home", None, 0), ("scan", "tpu", 3)])
    _rows, labels = labelled_rows([tmp_path / "ok"])
    assert labels == ["tpu"] * 3
    _session_with_jobs(tmp_path / "bad", "serial", [("scan", "tpu", 1), ("scan", None, 2)])
    with pytest.raises(SessionError, match=r"job 2 has no label .* scan --label"):
        labelled_rows([tmp_path / "bad"])
