"""Headless scans from the command line: kill -9 mid-job, resume, sessions, export."""

from __future__ import annotations

import csv
import json
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.recording.session import Session, SessionReader

# One worker: its tests share one recorded scan.
pytestmark = pytest.mark.xdist_group("scan_cli")

EXE = str(Path(sys.executable).with_name("delineate"))


def run(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run([EXE, *args], capture_output=True, text=True, check=check, timeout=600)


def committed(session_dir: Path) -> int:
    try:
        db = sqlite3.connect(f"file:{session_dir / 'session.sqlite'}?mode=ro", uri=True)
        try:
            return db.execute("SELECT count(*) FROM probes").fetchone()[0]
        finally:
            db.close()
    except sqlite3.Error:
        return 0


def test_a_scan_killed_mid_job_resumes_exactly_once(tmp_path):
    session_dir = tmp_path / "session"
    process = subprocess.Popen(
        [
            EXE,
            "scan",
            "--scene",
            "materials",
            "--sample",
            "pla5",
            "--n",
            "6",
            "--m",
            "6",
            "--session",
            str(session_dir),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 300
    while committed(session_dir) < 8 and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    kept = committed(session_dir)
    assert 8 <= kept < 36

    # the listing already tells the job is no longer running, and how to go on
    listing = run("sessions", str(session_dir))
    assert "job 1 interrupted" in listing.stdout
    assert f"delineate scan --resume {session_dir}" in listing.stdout
    (row,) = json.loads(run("sessions", str(session_dir), "--json").stdout)
    assert row["in_use"] is False and row["jobs"][0]["state"] == "interrupted"

    # every committed probe is intact; the job is interrupted once reopened
    session = Session.open(session_dir)
    assert session.interrupted_jobs == [1]
    session.close()
    reader = SessionReader(session_dir)
    for probe in reader.probes():
        assert reader.trace(probe["id"]).force_n.size > 100
    reader.close()

    result = json.loads(run("scan", "--resume", str(session_dir), "--json").stdout)
    assert result["exit_status"] == "completed"
    assert result["probes"] == 36
    reader = SessionReader(session_dir)
    indices = [p["index"] for p in reader.probes(1)]
    assert indices == list(range(36))  # no duplicate, no gap
    states = [h["state"] for h in reader.job(1)["history"]]
    assert states[-4:] == ["interrupted", "queued", "running", "completed"]


@pytest.fixture(scope="module")
def finished_session(tmp_path_factory) -> Path:
    session_dir = tmp_path_factory.mktemp("scan") / "session"
    out = run(
        "scan",
        "--scene",
        "concentric",
        "--plan",
        "spokes",
        "--vertices",
        "90",
        "90",
        "110",
        "90",
        "110",
        "110",
        "90",
        "110",
        "--spokes",
        "4",
        "--step-mm",
        "4",
        "--margin-mm",
        "4",
        "--label",
        "stack",
        "--session",
        str(session_dir),
        "--json",
    )
    result = json.loads(out.stdout)
    assert result["exit_status"] == "completed" and result["probes"] == result["planned"]
    assert result["session"] == str(session_dir)
    # the plan's size and estimated time up front, then the progress bar with its ETA
    assert re.search(r"spokes: \d+ probes, about (\d+ min )?\d+ s, \d+ mm of travel", out.stderr)
    assert "probes, ETA" in out.stderr
    assert f"{result['planned']}/{result['planned']} probes" in out.stderr
    assert "job 1: completed" in out.stderr
    return session_dir


def test_sessions_lists_the_scan(finished_session):
    rows = json.loads(run("sessions", str(finished_session.parent), "--json").stdout)
    (row,) = rows
    assert row["scene"] == "concentric" and row["probes"] > 5
    assert row["jobs"][0]["state"] == "completed"


def test_the_session_describes_its_bench_scene_calibration_and_model(finished_session):
    reader = SessionReader(finished_session)
    meta = reader.meta()
    reader.close()
    assert meta["bench"] == "sim" and meta["scene"] == "concentric" and meta["seed"] == 0
    assert "model" in meta and meta["label"] == "stack"
    assert meta["workspace_mm"]["x"][1] > 100 and meta["workspace_mm"]["resolution"] > 0
    pose = np.array(meta["stage_from_camera"])
    assert pose.shape == (4, 4) and np.allclose(pose[3], [0, 0, 0, 1])


def test_export_round_trips(finished_session, tmp_path):
    reader = SessionReader(finished_session)
    _names, rows = reader.feature_table()
    run("export", str(finished_session), "--to", "csv", "--out", str(tmp_path))
    with (tmp_path / "features.csv").open() as handle:
        table = list(csv.DictReader(handle))
    assert len(table) == len(rows)
    assert float(table[0]["stiffness_n_per_mm"]) == pytest.approx(rows[0]["stiffness_n_per_mm"])

    run("export", str(finished_session), "--to", "parquet", "--out", str(tmp_path))
    import pyarrow.parquet as pq

    parquet = pq.read_table(tmp_path / "features.parquet").to_pylist()
    assert [r["probe_id"] for r in parquet] == [r["probe_id"] for r in rows]

    run("export", str(finished_session), "--to", "wav", "--out", str(tmp_path / "wav"))
    from scipy.io import wavfile

    files = sorted((tmp_path / "wav").glob("*.wav"))
    assert len(files) == len(rows)
    rate, data = wavfile.read(files[0])
    clip = reader.clip(rows[0]["probe_id"])
    assert clip is not None and rate == int(clip.rate_hz)
    assert data.shape == clip.samples.shape and (data == clip.samples).all()

    # the simulated camera's keyframe, in the stage frame by the nominal pose
    run("export", str(finished_session), "--to", "ply", "--out", str(tmp_path / "ply"))
    import open3d as o3d

    (ply,) = sorted((tmp_path / "ply").glob("*.ply"))
    points = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
    assert len(points) > 10_000
    # the table and the samples (and the tool), through the nominal pose: the camera's
    # static errors and a disparity step put the uncalibrated table up to ~4 mm off
    assert -6.0 < np.median(points[:, 2]) < 15.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("scan", "--plan", "spokes"), "needs --vertices"),
        (("scan", "--plan", "spokes", "--vertices", "1", "1", "5", "5", "9", "9"), "zero area"),
        (("scan", "--center", "199", "100"), "outside the workspace"),
        (("scan", "--plan", "polyline", "--vertices", "10", "10", "10", "10"), "distinct"),
        (("scan", "--resume", "/nonexistent/session"), "holds no session"),
    ],
)
def test_bad_scans_are_refused_before_anything_moves(args, message, tmp_path):
    result = run(*args, "--session", str(tmp_path / "s"), check=False)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    assert not (tmp_path / "s").exists()


def test_plan_estimates_use_the_benchs_own_stage_speeds():
    from dataclasses import replace
    from types import SimpleNamespace

    from analysis.planning import raster
    from app.bench.build import build_bench
    from app.bench.config import SimBenchConfig
    from app.recording.scan import motion_model_of, plan_summary

    sim = build_bench(SimBenchConfig(scene="materials"))
    model = motion_model_of(sim)
    params = sim.motion.params  # pyright: ignore[reportAttributeAccessIssue]
    assert model.xy_rate_mm_s == params.x.max_rate_mm_s
    assert model.xy_accel_mm_s2 == params.x.accel_mm_s2
    # a real bench: the firmware's settings, the slower axis wins
    settings = {"rate_x": 30.0, "rate_y": 12.5, "accel_x": 500.0, "accel_y": 400.0}
    serial = SimpleNamespace(motion=SimpleNamespace(settings=settings))
    slow = motion_model_of(serial)  # pyright: ignore[reportArgumentType]
    assert (slow.xy_rate_mm_s, slow.xy_accel_mm_s2) == (12.5, 400.0)
    plan = raster((100.0, 100.0), 10, 10, 5.0)
    sim_stage = replace(slow, xy_rate_mm_s=model.xy_rate_mm_s, xy_accel_mm_s2=model.xy_accel_mm_s2)
    assert plan.estimated_duration_s(slow) > plan.estimated_duration_s(sim_stage)
    assert plan_summary(plan, slow).startswith("raster: 100 probes, about ")
    # a rate setting above the firmware's 10 000 steps/s counts as what the axis reaches
    fast = {**settings, "rate_x": 60.0, "rate_y": 60.0, "steps_x": 320.0, "steps_y": 400.0}
    capped = motion_model_of(SimpleNamespace(motion=SimpleNamespace(settings=fast)))  # pyright: ignore[reportArgumentType]
    assert capped.xy_rate_mm_s == 10_000 / 400.0
