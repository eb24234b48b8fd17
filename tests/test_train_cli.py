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
