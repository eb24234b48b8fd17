"""The quick report runs the three experiments and writes every artifact."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def test_quick_report_writes_every_artifact(tmp_path):
    exe = str(Path(sys.executable).with_name("delineate"))
    subprocess.run(
        [exe, "report", "--out", str(tmp_path), "--quick"],
        check=True,
        capture_output=True,
        text=True,
        timeout=600,
    )
    for name in ("fig_pca.png", "fig_confusion_mlp.png", "fig_boundary.png", "fig_tissue.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG", name
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["stiffness"]) == {"pla15", "pla5", "tpu", "porcine"}
    for name, row in metrics["stiffness"].items():
        assert abs(row["mean"] / row["paper_mean"] - 1) < 0.1, name
    assert metrics["classification"]["mlp/all"]["paper"] == 1.0
    boundary = metrics["boundary_search"]
    assert boundary["crossings_found"] == boundary["spokes"]
    assert boundary["mean_error_mm"] < 3.0  # the true TPU edge is 14 mm from the centre
    assert 0 <= metrics["tissue"]["agreement_with_truth"] <= 1
    report = (tmp_path / "report.md").read_text()
    for figure in ("fig_pca.png", "fig_boundary.png", "fig_tissue.png"):
        assert f"({figure})" in report
