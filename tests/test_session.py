"""The session store: durable probes, recovery, reading back, refusing bad directories."""

from __future__ import annotations

import os
import sqlite3

import numpy as np
import pytest

import app.recording.session as session_module
from app.recording.session import Session, SessionError, SessionReader
from tests.conftest import probe_at


@pytest.fixture
def recorded(materials_bench, tmp_path):
    bench = materials_bench
    x, y = bench.scene.sample("tpu").center_xy_mm
    trace = probe_at(bench, x, y)
    clip = bench.audio.clip(float(trace.time_s[0]), float(trace.time_s[-1]))
    return trace, clip


def test_a_probe_round_trips_bit_for_bit(tmp_path, recorded):
    trace, clip = recorded
    session = Session.create(tmp_path / "s", {"scene": "materials"})
    job = session.add_job("scan", {"plan": {}})
    probe_id = session.record_probe(job, 0, trace, clip, {"stiffness_n_per_mm": 7.9})
    session.record_prediction(probe_id, {"tpu": 0.9, "pla5": 0.1}, "tpu")
    session.close()
    reader = SessionReader(tmp_path / "s")
    back = reader.trace(probe_id)
    assert np.array_equal(back.force_n, trace.force_n)
    assert np.array_equal(back.adc_counts, trace.adc_counts)
    assert back.stop_reason == trace.stop_reason and back.settings == trace.settings
    audio = reader.clip(probe_id)
    assert audio is not None and audio.samples.tobytes() == clip.samples.tobytes()
    (row,) = reader.probes()
    assert row["features"] == {"stiffness_n_per_mm": 7.9}
    assert row["prediction"]["predicted"] == "tpu"
    kinds = [e["kind"] for e in reader.events()]
    assert kinds == ["probe", "prediction"]
    assert reader.meta()["scene"] == "materials"


def test_reopening_marks_a_running_job_interrupted(tmp_path):
    session = Session.create(tmp_path / "s", {})
    job = session.add_job("scan", {"plan": {}})
    session.set_job_state(job, "running")
    session._db.close()  # the process died: no orderly close
    session._writer_lock.close()
    reopened = Session.open(tmp_path / "s")
    assert reopened.interrupted_jobs == [job]
    info = reopened.job(job)
    assert info["state"] == "interrupted"
    assert [h["state"] for h in info["history"]] == ["running", "interrupted"]
    reopened.close()


def test_a_session_has_one_writer_at_a_time(tmp_path):
    """A second process (here a second open) must not mark a live job interrupted."""
    session = Session.create(tmp_path / "s", {})
    job = session.add_job("scan", {"plan": {}})
    session.set_job_state(job, "running")
    assert session_module.session_in_use(tmp_path / "s")
    with pytest.raises(SessionError, match="open for writing by process"):
        Session.open(tmp_path / "s")
    assert session.job(job)["state"] == "running"  # untouched by the refused open
    reader = SessionReader(tmp_path / "s")  # reading alongside the writer is fine
    assert reader.job(job)["state"] == "running"
    reader.close()
    session.close()
    assert not session_module.session_in_use(tmp_path / "s")
    Session.open(tmp_path / "s").close()


def test_no_other_path_to_a_live_session_gives_a_second_writer(tmp_path):
    """A folder whose session.sqlite links to a session being written is the same
    session: it takes the same lock; a hard link (another name of the same file) is
    refused outright."""
    live = Session.create(tmp_path / "live", {})
    job = live.add_job("scan", {"plan": {}})
    live.set_job_state(job, "running")
    alias = tmp_path / "alias"
    alias.mkdir()
    (alias / "session.sqlite").symlink_to(tmp_path / "live" / "session.sqlite")
    assert session_module.session_in_use(alias)
    with pytest.raises(SessionError, match="open for writing by process"):
        Session.open(alias)
    hard = tmp_path / "hard"
    hard.mkdir()
    os.link(tmp_path / "live" / "session.sqlite", hard / "session.sqlite")
    with pytest.raises(SessionError, match="has 2 hard links: a session is written through one"):
        Session.open(hard)
    assert live.job(job)["state"] == "running"  # neither alias touched the live job
    live.close()


def test_jobs_queued_behind_a_crash_are_interrupted_too_oldest_first(tmp_path):
    session = Session.create(tmp_path / "s", {})
    done, running, queued_a, queued_b = (session.add_job("scan", {"plan": {}}) for _ in range(4))
    session.set_job_state(done, "completed")
    session.set_job_state(running, "running")
    session._db.close()
    session._writer_lock.close()  # the process died: the OS drops its lock
    reopened = Session.open(tmp_path / "s")
    assert reopened.interrupted_jobs == [running, queued_a, queued_b]
    assert reopened.job(done)["state"] == "completed"
    assert "before the job started" in reopened.job(queued_a)["message"]
    assert [h["state"] for h in reopened.job(queued_b)["history"]] == ["interrupted"]
    reopened.close()


def test_next_index_refuses_a_gap(tmp_path, recorded):
    trace, _clip = recorded
    session = Session.create(tmp_path / "s", {})
    job = session.add_job("scan", {"plan": {}})
    session.record_probe(job, 0, trace, None, {})
    assert session.next_index(job) == 1
    session.record_probe(job, 2, trace, None, {})
    with pytest.raises(SessionError, match="gap or duplicate"):
        session.next_index(job)
    with pytest.raises(sqlite3.IntegrityError):
        session.record_probe(job, 2, trace, None, {})  # never twice


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write to read-only directories")
def test_a_read_only_directory_is_refused(tmp_path):
    target = tmp_path / "ro"
    target.mkdir()
    target.chmod(0o500)
    with pytest.raises(SessionError, match="read-only"):
        Session.create(target, {})


def test_a_read_only_directory_is_refused_even_as_root(tmp_path, monkeypatch):
    target = tmp_path / "ro"
    target.mkdir()
    monkeypatch.setattr(session_module.os, "access", lambda path, mode: False)
    with pytest.raises(SessionError, match="read-only"):
        Session.create(target, {})


def test_a_full_disk_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(session_module, "MIN_FREE_BYTES", 1 << 62)
    with pytest.raises(SessionError, match="MB free"):
        Session.create(tmp_path / "s", {})


def test_a_corrupt_session_file_gives_a_clear_error(tmp_path):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "session.sqlite").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(SessionError, match="corrupt or not a session"):
        SessionReader(tmp_path / "s")
    with pytest.raises(SessionError):
        Session.open(tmp_path / "s")


def test_a_directory_without_a_session_is_refused(tmp_path):
    with pytest.raises(SessionError, match="holds no session"):
        SessionReader(tmp_path)
    Session.create(tmp_path / "s", {}).close()
    with pytest.raises(SessionError, match="already holds a session"):
        Session.create(tmp_path / "s", {})
