"""Reviewing recorded sessions: the timeline rebuilds the scan at any moment, a session
being written can be opened, bad files get clear errors, and in the browser two
reviewers scrub independently."""

from __future__ import annotations

import math
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from analysis.planning import spokes
from app.benches import build_bench
from app.config import SimBenchConfig
from app.console.replay import SessionTimeline
from app.console.review_app import open_review, sessions_at
from app.jobs import JobSpec
from app.scan import start_scan
from app.session import Session, SessionError
from tests.test_console_browser import ARGS, CHROMIUM, open_page
from tests.test_console_logic import _trace

# One worker: its tests share one recorded scan.
pytestmark = pytest.mark.xdist_group("review")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, concentric_model_path) -> tuple[Path, Path]:
    """A spokes scan of the concentric stack, classified, with a keyframe."""
    root = tmp_path_factory.mktemp("review")
    model_path = root / "svm.skops"
    shutil.copyfile(concentric_model_path, model_path)
    bench = build_bench(SimBenchConfig(scene="concentric"))
    bench.stage_from_camera = bench.camera.stage_from_camera  # type: ignore[attr-defined]
    roi = [
        (100 + 9 * math.cos(a), 100 + 9 * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 7)[:-1]
    ]
    plan = spokes(roi, n_spokes=6, step_mm=2.0, margin_mm=3.0)
    spec = JobSpec(plan=plan.to_dict(), model=str(model_path))
    result = start_scan(
        bench, plan, spec, root / "scan", {"bench": "sim", "scene": "concentric"}, progress=False
    )
    bench.close()
    assert result.state == "completed"
    return root / "scan", model_path


def test_the_timeline_shows_exactly_k_probes_after_the_kth(recorded):
    timeline = SessionTimeline(recorded[0])
    try:
        n = timeline.probe_count
        assert n > 20
        for k in (0, 1, 7, n):
            moment = timeline.moment(timeline.position_of_probe(k))
            probes, jobs = moment.state.snapshot()
            assert moment.probes == len(probes) == k
            assert all(m.probabilities is not None for m in probes if m.features)
            if k:
                assert jobs[1].done == k and jobs[1].plan is not None
                assert np.isfinite([m.z_mm for m in probes]).all()
        start, end = timeline.moment(0), timeline.moment(timeline.event_count)
        assert start.probes == 0 and end.probes == n
        assert end.keyframe_id is not None and end.state.jobs[1].state == "completed"
        middle = timeline.moment(timeline.position_at(timeline.duration_s / 2))
        assert 0 < middle.probes < n  # by time: about half way
        assert end.state.probability_map(end.state.classes[0]) is not None
        trace = timeline.trace(end.state.probes[-1])
        assert trace is not None and trace.force_n.size > 10  # loaded on demand
    finally:
        timeline.close()


def test_a_session_still_being_written_can_be_opened_and_refreshed(tmp_path):
    session = Session.create(tmp_path / "live", {"bench": "sim", "scene": "materials"})
    try:
        job = session.add_job("scan", {"kind": "scan", "plan": {}})
        session.set_job_state(job, "running")
        for index in range(3):
            session.record_probe(job, index, _trace(10.0 + index, 10.0), None, {"k": 1.0})
        timeline = SessionTimeline(tmp_path / "live")
        try:
            assert timeline.probe_count == 3
            for index in range(3, 5):
                session.record_probe(job, index, _trace(10.0 + index, 10.0), None, {"k": 1.0})
            assert timeline.refresh() == 2
            assert timeline.probe_count == 5
            moment = timeline.moment(timeline.event_count)
            assert moment.state.jobs[job].state == "running" and moment.probes == 5
        finally:
            timeline.close()
    finally:
        session.close()


def test_corrupt_foreign_and_missing_sessions_get_clear_errors(tmp_path):
    import sqlite3

    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "session.sqlite").write_bytes(b"this is not a database" * 100)
    with pytest.raises(SessionError, match="corrupt or not a session"):
        SessionTimeline(corrupt)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    db = sqlite3.connect(foreign / "session.sqlite")
    db.execute("CREATE TABLE photos (id INTEGER)")
    db.commit()
    db.close()
    with pytest.raises(SessionError, match="corrupt or not a session"):
        SessionTimeline(foreign)
    with pytest.raises(SessionError, match="holds no session"):
        SessionTimeline(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SessionError, match="neither a session nor a folder"):
        sessions_at(tmp_path / "empty")
    with pytest.raises(SessionError, match="does not exist"):
        open_review(tmp_path / "missing", port=0)
    with pytest.raises(SessionError, match="corrupt or not a session"):
        open_review(corrupt, port=0)


def _slider(page, name: str):
    return page.get_by_role("slider").nth(0 if name == "Probe" else 1)


def _wait(condition, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def test_two_reviewers_scrub_independently_in_the_browser(recorded):
    from playwright.sync_api import sync_playwright

    directory, model_path = recorded
    app = open_review(directory, port=0, models=[model_path])
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            pages, panels = [], []
            for _ in range(2):
                known = set(app.panels)
                page = open_page(
                    browser, app.url, "Re-classify", viewport={"width": 1200, "height": 800}
                )
                _wait(lambda known=known: set(app.panels) - known, 20, "the reviewer's panel")
                (client_id,) = set(app.panels) - known
                pages.append(page)
                panels.append(app.panels[client_id])
            total = panels[0].timeline.probe_count  # type: ignore[union-attr]
            _wait(lambda: all(p.view.probe_count() == total for p in panels), 20, "the full scan")

            # Reviewer A goes to probe 5 with the keyboard on the Probe slider.
            slider = _slider(pages[0], "Probe")
            slider.focus()
            slider.press("Home")
            for _ in range(5):
                slider.press("ArrowRight")
            _wait(
                lambda: panels[0].moment is not None and panels[0].moment.probes == 5, 20, "probe 5"
            )
            _wait(lambda: panels[0].view.probe_count() == 5, 10, "5 probes drawn for reviewer A")
            assert f"5 of {total} probes" in panels[0].info.content

            # Reviewer B goes to probe 12; A stays at 5.
            slider = _slider(pages[1], "Probe")
            slider.focus()
            slider.press("Home")
            for _ in range(12):
                slider.press("ArrowRight")
            _wait(lambda: panels[1].view.probe_count() == 12, 20, "12 probes drawn for reviewer B")
            assert panels[0].view.probe_count() == 5
            assert panels[0].moment is not None and panels[0].moment.probes == 5

            # Clicking Play moves A forward in time; B stays put.
            pages[0].get_by_text("Play").click()
            _wait(
                lambda: panels[0].moment is not None and panels[0].moment.probes > 5, 30, "playback"
            )
            pages[0].get_by_text("Play").click()
            assert panels[1].view.probe_count() == 12

            # A reviewer hears the latest probe shown: an audio player with its recording.
            pages[1].wait_for_selector("audio", state="attached")
            src = pages[1].locator("audio").first.get_attribute("src") or ""
            assert src.startswith("data:audio/wav;base64,") and len(src) > 10_000

            # Re-classify and compare maps side by side.
            pages[1].get_by_role("button", name="Re-classify and compare").click()
            _wait(lambda: panels[1].comparison.visible, 30, "the comparison image")
            assert panels[1].comparison.image.shape[1] > 400
            browser.close()
    finally:
        app.close()
