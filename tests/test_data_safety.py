"""Files and data as a hostile user, a full disk or a damaged archive would have them.

Nothing delineate writes may replace a session or a file it did not make; a full disk
mid-scan ends the job, not the worker, and keeps what was committed; a read-only or
damaged session gives one clear line, never a traceback.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from app.bench.outputs import OutputError, check_output, write_atomically
from app.recording.session import SessionReader

pytestmark = pytest.mark.xdist_group("data_safety")

EXE = str(Path(sys.executable).with_name("delineate"))
ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [EXE, *args], capture_output=True, text=True, timeout=600, env=env, cwd=ROOT
    )


def refused(done: subprocess.CompletedProcess[str], *phrases: str) -> str:
    """Assert a command failed with one clear line on stderr (no traceback); return it."""
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    assert "Traceback" not in done.stderr + done.stdout, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("delineate: error:")]
    assert len(lines) == 1, done.stderr
    for phrase in phrases:
        assert phrase in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """Two small recorded sessions (3 x 3 rasters on TPU and on PLA 5 %), in one folder,
    kept pristine: copy them to use them."""
    runs = tmp_path_factory.mktemp("recorded")
    for sample in ("tpu", "pla5"):
        where = str(runs / sample)
        done = run("scan", "--sample", sample, "--n", "3", "--m", "3", "--session", where)
        assert done.returncode == 0, done.stderr
    return runs


@pytest.fixture
def session(recorded: Path, tmp_path: Path) -> Path:
    """A copy of the TPU session (the PLA one beside it: ``session.parent / "pla5"``)."""
    shutil.copytree(recorded, tmp_path / "runs")
    return tmp_path / "runs" / "tpu"


def both(session: Path) -> list[str]:
    """``--sessions`` of the two recorded sessions, for ``train``."""
    return ["--sessions", str(session), str(session.parent / "pla5")]


def probe_count(session: Path) -> int:
    reader = SessionReader(session)
    try:
        return len(reader.probes())
    finally:
        reader.close()


# -- nothing overwrites a session or a stranger's file -----------------------------------


def test_train_refuses_to_write_its_model_over_the_session_database(session):
    before = (session / "session.sqlite").read_bytes()
    out = session / "session.sqlite"
    line = refused(run("train", *both(session), "--out", str(out)), "inside the session")
    assert str(session) in line
    assert (session / "session.sqlite").read_bytes() == before
    assert probe_count(session) == 9


@pytest.mark.parametrize(
    "command",
    [
        ["export", "{s}", "--to", "csv", "--out", "{s}/session.sqlite"],
        ["export", "{s}", "--to", "csv", "--out", "{s}/csv"],
        ["calibrate", "--out", "{s}/calibration.json"],
        ["report", "--quick", "--out", "{s}/report"],
    ],
    ids=["export-db", "export-in-session", "calibrate", "report"],
)
def test_no_output_may_land_inside_a_session(session, command):
    before = sorted(p.name for p in session.iterdir())
    refused(run(*(part.format(s=session) for part in command)), "inside the session")
    assert sorted(p.name for p in session.iterdir()) == before
    assert probe_count(session) == 9


def test_a_file_that_is_not_a_model_is_never_replaced_and_a_model_only_with_force(
    session, tmp_path
):
    stranger = tmp_path / "notes.skops"
    stranger.write_text("my thesis")
    refused(run("train", *both(session), "--out", str(stranger)), "not a model")
    assert stranger.read_text() == "my thesis"
    model = tmp_path / "model.skops"
    assert run("train", *both(session), "--out", str(model)).returncode == 0
    first = model.read_bytes()
    refused(run("train", *both(session), "--out", str(model)), "--force")
    assert model.read_bytes() == first
    again = run("train", *both(session), "--out", str(model), "--force")
    assert again.returncode == 0, again.stderr
    assert not list(tmp_path.glob(".model.skops.*"))  # no temporary left behind


def test_export_fills_a_new_folder_and_replaces_only_its_own_with_force(session, tmp_path):
    out = tmp_path / "csv"
    assert run("export", str(session), "--to", "csv", "--out", str(out)).returncode == 0
    assert (out / "features.csv").is_file()
    assert run("export", str(session), "--to", "parquet", "--out", str(out)).returncode == 0
    assert sorted(p.name for p in out.iterdir()) == [
        ".delineate-manifest.json",
        "features.csv",
        "features.parquet",
    ]
    refused(run("export", str(session), "--to", "csv", "--out", str(out)), "--force")
    assert run("export", str(session), "--to", "csv", "--out", str(out), "--force").returncode == 0
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("x")
    refused(
        run("export", str(session), "--to", "csv", "--out", str(mine)),
        "holds what export did not write (thesis.tex)",
    )
    assert (mine / "thesis.tex").read_text() == "x"


def test_an_atomic_write_that_fails_leaves_the_old_file(tmp_path):
    target = tmp_path / "model.skops"
    target.write_text("old")
    with pytest.raises(RuntimeError), write_atomically(target) as temporary:
        temporary.write_text("half of the n")
        raise RuntimeError("the machine died")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["model.skops"]
    with write_atomically(target) as temporary:
        temporary.write_text("new")
    assert target.read_text() == "new"


def test_check_output_refuses_a_folder_for_a_file_and_a_file_for_a_folder(tmp_path):
    (tmp_path / "folder").mkdir()
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="is a folder"):
        check_output(tmp_path / "folder", what="model", is_own=lambda p: True, force=True)
    with pytest.raises(OutputError, match="not a folder"):
        check_output(
            tmp_path / "file", what="report", is_own=lambda p: True, force=True, directory=True
        )


# -- damaged and read-only sessions ---------------------------------------------------------


def corrupt(session: Path) -> None:
    """Overwrite the middle of the database (its table pages) with garbage."""
    db = session / "session.sqlite"
    data = bytearray(db.read_bytes())
    for i in range(4096, min(len(data), 4096 * 6)):
        data[i] = (data[i] * 7 + 13) % 256
    db.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "command",
    [
        ["sessions", "{s}"],
        ["export", "{s}", "--to", "csv", "--out", "{t}/out"],
        ["train", "--sessions", "{s}", "--out", "{t}/model.skops"],
        ["scan", "--resume", "{s}"],
    ],
    ids=["sessions", "export", "train", "resume"],
)
def test_a_corrupt_session_is_one_line_naming_it(session, tmp_path, command):
    corrupt(session)
    done = run(*(part.format(s=session, t=tmp_path) for part in command))
    line = refused(done, "corrupt")
    assert str(session) in line or session.name in line


def test_a_row_that_is_not_json_is_named(session, tmp_path):
    import sqlite3

    db = sqlite3.connect(session / "session.sqlite")
    with db:
        db.execute("UPDATE probes SET features='{\"stiff' WHERE id=(SELECT min(id) FROM probes)")
    db.close()
    first = SessionReader(session)
    probe_id = first._db.execute("SELECT min(id) FROM probes").fetchone()[0]
    first.close()
    line = refused(
        run("export", str(session), "--to", "csv", "--out", str(tmp_path / "out")), "corrupt"
    )
    assert f"the features of probe {probe_id}" in line


def _mount_namespace() -> list[str] | None:
    """A command prefix that runs in a mount namespace of its own (root, or an
    unprivileged user namespace), or ``None`` where the machine allows neither."""
    for prefix in (["unshare", "--mount"], ["unshare", "--mount", "--map-root-user"]):
        try:
            ok = subprocess.run([*prefix, "true"], capture_output=True, timeout=30).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            return prefix
    return None


def in_namespace(script: str, timeout_s: float = 600.0) -> subprocess.CompletedProcess[str]:
    prefix = _mount_namespace()
    if prefix is None:
        pytest.skip("no mount namespace here (needs root or unprivileged user namespaces)")
    return subprocess.run(
        [*prefix, "sh", "-euc", script], capture_output=True, text=True, timeout=timeout_s, cwd=ROOT
    )


def test_a_read_only_session_can_be_listed_exported_and_trained_on(session, tmp_path):
    """On a read-only file system (a bind mount, as an archive or a share would be), not
    mode bits: root ignores those."""
    out = tmp_path / "out"
    done = in_namespace(
        textwrap.dedent(
            f"""
            mount --bind {session.parent} {session.parent}
            mount -o remount,bind,ro {session.parent}
            ! touch {session}/probe-write 2>/dev/null
            {EXE} sessions {session}
            {EXE} export {session} --to csv --out {out}
            {EXE} train {" ".join(both(session))} --out {tmp_path}/model.skops --json
            """
        )
    )
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    assert (out / "features.csv").read_text().count("\n") == 10  # header + 9 probes
    assert json.loads(done.stdout.strip().splitlines()[-1])["n_train"] > 0


def test_a_full_disk_mid_scan_fails_the_job_keeps_the_probes_and_the_worker(tmp_path):
    """A scan on a small tmpfs that a filler fills after the first probe is committed."""
    script = tmp_path / "fill.py"
    script.write_text(
        textwrap.dedent(
            """
            import json, sys
            from pathlib import Path
            from analysis.planning import raster
            from app.recording.bus import EventBus, ProbeCompleted
            from app.recording.jobs import Job, JobSpec, SessionWriter, Worker
            from app.recording.session import Session, SessionReader
            from hardware.interfaces import ProbeSettings
            from hardware.sim.bench import SimBench

            disk = Path(sys.argv[1])
            session = Session.create(disk / "session", meta={"bench": "sim"})
            bench = SimBench("materials", seed=0)
            bus = EventBus()
            SessionWriter(session, bus)
            filled = []

            def fill(event):
                if filled:
                    return
                filled.append(True)
                with open(disk / "filler", "wb") as handle:
                    try:
                        while True:
                            handle.write(b"x" * (1 << 20))
                            handle.flush()
                    except OSError:
                        pass

            bus.subscribe(fill, kinds=(ProbeCompleted,))
            worker = Worker(bench, bench.audio, bus)
            center = bench.scene.sample("tpu").center_xy_mm
            plan = raster(center, 3, 3, 1.0)
            spec = JobSpec(plan=plan.to_dict(), probe=ProbeSettings())
            job_id = session.add_job("scan", spec.to_dict())
            job = worker.submit(Job(id=job_id, spec=spec))
            state = job.wait(300)
            home = worker.submit(Job(id=job_id + 1, spec=JobSpec(plan={}, kind="home")))
            home_state = home.wait(60)
            (disk / "filler").unlink()
            kept = len(SessionReader(disk / "session").probes(job_id))
            print(json.dumps({"state": state.value, "message": job.message,
                              "worker_alive": worker._thread.is_alive(),
                              "home": home_state.value if home_state else None, "kept": kept}))
            """
        )
    )
    disk = tmp_path / "disk"
    disk.mkdir()
    done = in_namespace(
        f"mount -t tmpfs -o size=220m tmpfs {disk}\ncd {ROOT} && {sys.executable} {script} {disk}"
    )
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["state"] == "failed"
    assert "the disk is full" in result["message"] and "--resume" in result["message"]
    assert result["worker_alive"]
    assert result["kept"] >= 1  # the probe committed before the disk filled is there


# -- every subcommand, broken input, no traceback ---------------------------------------------


@pytest.mark.parametrize(
    "command",
    [
        ["scenes", "--nothing"],
        ["probe", "--scene", "{t}/binary.toml"],
        ["probe", "--x", "nan"],
        ["scan", "--resume", "{t}/nowhere"],
        ["sessions", "{t}/file.txt"],
        ["export", "{t}/nowhere", "--to", "csv", "--out", "{t}/x"],
        ["train", "--sessions", "{t}/nowhere", "--out", "{t}/m.skops"],
        ["report", "--out", "{t}/file.txt"],
        ["serve", "--model", "{t}/evil.skops", "--port", "0"],
        ["review", "{t}/nowhere"],
        ["calibrate", "--out", "{t}/file.txt"],
        ["devices", "--nothing"],
        ["probe", "--bench-file", "{t}/binary.toml"],
        ["serve", "--calibration", "{t}/binary.toml", "--port", "0"],
    ],
)
def test_every_subcommand_with_broken_input_says_one_line_and_no_traceback(tmp_path, command):
    (tmp_path / "binary.toml").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "file.txt").write_text("not mine")
    (tmp_path / "evil.skops").write_bytes(b"PK\x03\x04garbage")
    done = run(*(part.format(t=tmp_path) for part in command))
    assert done.returncode != 0
    assert "Traceback" not in done.stdout + done.stderr, done.stderr
    assert done.stderr.strip(), "a failure must say what went wrong"


def test_a_failed_export_leaves_no_folder_behind(tmp_path):
    for to in ("csv", "mcap"):
        out = tmp_path / f"out-{to}"
        done = run("export", str(tmp_path / "nowhere"), "--to", to, "--out", str(out))
        refused(done, "holds no session")
        assert not out.exists(), to


def test_debug_shows_the_traceback(tmp_path):
    env = {**os.environ, "DELINEATE_DEBUG": "1"}
    done = run("sessions", str(tmp_path / "nowhere"), env=env)
    assert done.returncode != 0 and "Traceback" in done.stderr


# -- input files: every number finite, every size bounded, every error naming the file ------

SCENE = ROOT / "hardware" / "sim" / "scenes" / "materials.toml"


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("center_xy_mm = [55.0, 55.0]", "center_xy_mm = [nan, 55.0]", "must be a finite number"),
        ("travel_mm = [200.0, 200.0, 80.0]", "travel_mm = [1e12, 200.0, 80.0]", "<= 2000"),
        ("[camera]", "[camera]\nwidth = 100000", "width: must be <= 1920"),
        ("center_xy_mm = [55.0, 55.0]", "center_xy_mm = [inf, 55.0]", "must be a finite number"),
    ],
    ids=["nan-centre", "huge-travel", "huge-camera", "inf-centre"],
)
def test_a_scene_with_an_impossible_number_is_refused_by_name(tmp_path, old, new, message):
    from hardware.errors import SceneError
    from hardware.sim.scene import load_scene

    text = SCENE.read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(SceneError, match=message) as caught:
        load_scene(path)
    assert "bad.toml" in str(caught.value)


def test_a_binary_scene_or_bench_file_is_refused_naming_the_file(tmp_path):
    from app.bench.config import ConfigError, load_config
    from hardware.errors import SceneError
    from hardware.sim.scene import load_scene

    path = tmp_path / "scene.toml"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(SceneError, match=r"scene.toml: not a text file"):
        load_scene(path)
    with pytest.raises(ConfigError, match=r"scene.toml: not a text file"):
        load_config(path)


def test_a_bench_file_with_an_impossible_port_is_refused(tmp_path):
    from app.bench.config import ConfigError, load_config

    path = tmp_path / "bench.toml"
    path.write_text("[console]\nport = 99999\n")
    with pytest.raises(ConfigError, match=r"console.port: must be a TCP port, 1-65535"):
        load_config(path)
    path.write_text("[probe]\nfeed_mm_s = nan\n")
    with pytest.raises(ConfigError, match=r"probe.feed_mm_s: must be a finite number"):
        load_config(path)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("width", "wide", "width must be a whole number"),
        ("height", 100000, "height must be 16-1920"),
        ("fx", float("nan"), "fx is out of range"),
        ("coeffs", [0, 0, 0], "coeffs must be 5 finite numbers"),
    ],
)
def test_a_calibration_with_mistyped_intrinsics_is_refused(tmp_path, field, value, message):
    import numpy as np

    from app.bench.calibration import Calibration, CalibrationError, load_calibration
    from hardware.interfaces import CameraIntrinsics

    good = Calibration(
        stage_from_camera=np.eye(4),
        camera_serial="SIM",
        intrinsics=CameraIntrinsics(640, 480, 612.0, 611.0, 319.5, 239.5),
        created="",
        statistics={},
        correspondences=[],
    )
    path = good.save(tmp_path / "calibration.json")
    assert load_calibration(path).intrinsics.width == 640
    data = json.loads(path.read_text())
    data["intrinsics"][field] = value
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=message):
        load_calibration(path)


def test_report_force_never_takes_what_the_report_did_not_write(tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    for name in ("report.md", "metrics.json", "fig_pca.png"):
        (out / name).write_text("an earlier report's")
    (out / "notes.txt").write_text("the operator's notes")
    session = out / "session1"
    session.mkdir()
    (session / "session.sqlite").write_bytes(b"16 probes")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    done = run("report", "--quick", "--out", str(out), "--force")
    refused(done, "holds what report did not write (notes.txt, session1/)", "move those away")
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert (session / "session.sqlite").read_bytes() == b"16 probes"


def test_a_file_named_like_the_reports_own_but_not_in_its_manifest_is_kept(tmp_path):
    """The report's manifest, not its file patterns, says what --force may replace: a
    figure the operator saved as fig_mine.png beside an earlier report is refused by
    name; so is an export folder's wav that export never wrote."""
    out = tmp_path / "report"
    out.mkdir()
    for name in ("report.md", "metrics.json", "fig_pca.png"):
        (out / name).write_text("an earlier report's")
    (out / ".delineate-manifest.json").write_text(
        json.dumps({"written_by": "report", "files": ["report.md", "metrics.json", "fig_pca.png"]})
    )
    (out / "fig_mine.png").write_text("the operator's own figure")
    refused(run("report", "--quick", "--out", str(out), "--force"), "(fig_mine.png)")
    assert (out / "fig_mine.png").read_text() == "the operator's own figure"


def test_export_keeps_a_manifest_and_refuses_a_file_it_did_not_list(tmp_path, session):
    out = tmp_path / "out"
    assert run("export", str(session), "--to", "csv", "--out", str(out)).returncode == 0
    manifest = json.loads((out / ".delineate-manifest.json").read_text())
    assert manifest["files"] == ["features.csv"]
    (out / "interview.wav").write_text("not the export's")
    done = run("export", str(session), "--to", "wav", "--out", str(out), "--force")
    refused(done, "holds what export did not write (interview.wav)")
    assert (out / "interview.wav").read_text() == "not the export's"


def test_one_commands_folder_is_not_anothers(tmp_path, session):
    """An export into a report's folder is refused (the manifest is the report's), so a
    later report --force there can never take an export's files with it; and an export
    into an older export folder (no manifest) keeps its earlier files its own."""
    out = tmp_path / "report"
    out.mkdir()
    for name in ("report.md", "metrics.json"):
        (out / name).write_text("an earlier report's")
    (out / ".delineate-manifest.json").write_text(
        json.dumps({"written_by": "report", "files": ["report.md", "metrics.json"]})
    )
    refused(
        run("export", str(session), "--to", "csv", "--out", str(out)),
        "holds what export did not write",
    )
    assert sorted(p.name for p in out.iterdir()) == [
        ".delineate-manifest.json",
        "metrics.json",
        "report.md",
    ]
    older = tmp_path / "older"
    older.mkdir()
    (older / "left.wav").write_text("an older export's")
    assert run("export", str(session), "--to", "csv", "--out", str(older)).returncode == 0
    manifest = json.loads((older / ".delineate-manifest.json").read_text())
    assert set(manifest["files"]) == {"left.wav", "features.csv"}
    assert run("export", str(session), "--to", "parquet", "--out", str(older)).returncode == 0


def test_export_names_what_it_did_not_write_in_its_folder(tmp_path, recorded):
    out = tmp_path / "out"
    out.mkdir()
    (out / "features.csv").write_text("an earlier export's")
    (out / "thesis.docx").write_text("not the export's")
    done = run("export", str(recorded), "--to", "csv", "--out", str(out), "--force")
    refused(done, "holds what export did not write (thesis.docx)")
    assert (out / "thesis.docx").read_text() == "not the export's"
    assert (out / "features.csv").read_text() == "an earlier export's"
