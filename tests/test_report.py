"""The quick report runs the three experiments and writes every artifact."""

from __future__ import annotations

import json

import pytest

FIGURES = (
    "fig_pca.png",
    "fig_confusion_mlp.png",
    "fig_boundary.png",
    "fig_tissue.png",
    "fig_probe_tpu.png",  # the paper's Figure 3 for one simulated TPU probe
    "fig_sensitivity.png",
)


@pytest.mark.xdist_group("quick_report")  # with test_benchmarks_run.py: one report for both
def test_quick_report_writes_every_artifact(quick_report):
    figures, tmp_path = quick_report
    printed = (tmp_path / "printed.json").read_text()  # what `report --json` printed
    wall_s = figures["quick_s"]  # its speed goal is checked by bench_report.py
    for name in FIGURES:
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG", name
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert json.loads(printed) == metrics  # --json prints metrics.json
    assert metrics["quick"] is True and metrics["runtime_s"] <= wall_s
    assert set(metrics["stiffness"]) == {"pla15", "pla5", "tpu", "porcine"}
    for name, row in metrics["stiffness"].items():
        assert abs(row["mean"] / row["paper_mean"] - 1) < 0.1, name
    assert set(metrics["classification"]) == {
        f"{kind}/{sensors}"
        for kind in ("svm", "mlp")
        for sensors in ("force", "mic_left", "mic_right", "audio", "all")
    }
    assert metrics["classification"]["mlp/all"]["paper"] == 1.0
    assert metrics["classification"]["svm/all"]["paper"] == 0.92
    assert metrics["classification"]["mlp/force"]["paper"] == 0.8833
    for row in metrics["classification"].values():
        assert 0 <= row["accuracy"] <= 1 and 0 <= row["cv_mean"] <= 1
    boundary = metrics["boundary_search"]
    assert boundary["crossings_found"] == boundary["spokes"]
    assert boundary["mean_error_mm"] < 3.0  # the true TPU edge is 14 mm from the centre
    # the polyline's probes are classified as the tissue they really pressed on
    assert metrics["tissue"]["agreement_with_truth"] >= 0.9 and metrics["tissue"]["probes"] >= 20
    manifest = json.loads((tmp_path / ".delineate-manifest.json").read_text())
    assert manifest["written_by"] == "report"  # what --force may replace, and nothing else
    assert set(manifest["files"]) == {"report.md", "metrics.json", *FIGURES}
    report = (tmp_path / "report.md").read_text()
    for figure in FIGURES:
        assert f"({figure})" in report
    assert "30.3875 ± 0.2283" in report  # the paper's Table I beside the simulated values
    assert "| mlp/force |" in report and "88.33 %" in report
    assert "Boundary error against the true TPU edge: mean" in report and " mm, max " in report
    # the paper's findings, each named with whether it is reproduced and why
    assert metrics["noise"] == "evidence"
    claims = [f["claim"] for f in metrics["findings"]]
    assert len(claims) == 12 and len(set(claims)) == 12
    for finding in metrics["findings"]:
        assert finding["verdict"] in ("reproduced", "not reproduced", "not testable"), finding
        assert finding["reproduced"] == (finding["verdict"] == "reproduced") and finding["reason"]
        assert f"| {finding['claim']} |" in report
    verdicts = {f["claim"].split(" (")[0]: f["verdict"] for f in metrics["findings"]}
    assert verdicts["The materials' stiffness"] == "not testable"  # Table I is an input
    # a quick report says its verdicts are a smoke run's, not the report's
    assert "**A smoke run**" in report and "Mode: quick (a smoke run)" in report
    # the boundary's direction and the camera's depth wander are measured, not assumed
    assert (
        metrics["boundary_search"]["signed_offset_mm"]
        == pytest.approx(metrics["boundary_search"]["signed_offset_mm"])
        and abs(metrics["boundary_search"]["signed_offset_mm"]) < 3.0
    )
    assert 0.3 < metrics["depth_wander_mm"] < 3.0
    # beyond the paper: accuracy against the measured SNR and the contact speed
    sensitivity = metrics["sensitivity"]
    snr = [row["snr_db"] for row in sensitivity["by_snr"]]
    assert snr == sorted(snr, reverse=True)  # more noise, lower SNR
    assert [row["speed_mm_s"] for row in sensitivity["by_speed"]] == [1.0, 4.0]
    slow, fast = sensitivity["by_speed"]
    # the default feed at the profile's noise is the 0 dB row, measured once
    at_profile = next(r for r in sensitivity["by_snr"] if r["offset_db"] == 0.0)
    assert {k: v for k, v in at_profile.items() if k != "offset_db"} == {
        k: v for k, v in slow.items() if k != "speed_mm_s"
    }
    assert fast["snr_db"] > slow["snr_db"]  # a faster contact is louder
    assert "## 4. Beyond the paper" in report
    # trained as a lab would: on other prints, in other sessions, never on the mapped one
    training = metrics["training"]
    assert training["probes"] >= 4 * 9 and 0 not in training["prints"]
    assert "Trained as a lab would: on other prints" in report
    for row in metrics["classification"].values():
        assert 0 <= row["accuracy_se"] <= 0.5
    # over the print-to-print spread's range: force alone holds on the PLA pair
    (spread,) = sensitivity["by_print"]
    assert spread["print_cv"] == 0.10 and 0.9 <= spread["force"] <= 1.0
    assert "| print-to-print spread |" in report and "| 10 % |" in report
    assert metrics["tissue"]["sensors"] in ("force", "audio", "all")
