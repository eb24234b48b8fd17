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

from analysis.geometry import CloudProjector, stage_crop_box_mm, voxel_decimate
from analysis.planning import spokes
from app.bench.build import build_bench
from app.bench.config import SimBenchConfig
from app.console.review import Timelines, keyframe_cloud, list_session_dirs
from app.console.review_app import open_review, sessions_at
from app.console.views import listening_gain_db
from app.recording.bus import CloudFrame, EventBus
from app.recording.jobs import JobSpec
from app.recording.live import LiveFeed
from app.recording.replay import SessionTimeline, session_travel_mm
from app.recording.scan import start_scan
from app.recording.session import Session, SessionError, SessionReader
from hardware.interfaces import AudioClip, CameraIntrinsics, RgbdFrame
from tests.test_console_browser import ARGS, CHROMIUM, open_page
from tests.test_console_logic import _trace
from tests.viser_wire import ViserWireClient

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


# -- a session made by hand, and a browser on the wire ------------------------------------

INTRINSICS = CameraIntrinsics(width=64, height=48, fx=60.0, fy=60.0, ppx=31.5, ppy=23.5)
LOOKING_DOWN = np.array(  # 350 mm above the table centre: image x = +X, image y = -Y
    [[1.0, 0, 0, 100.0], [0, -1.0, 0, 100.0], [0, 0, -1.0, 350.0], [0, 0, 0, 1.0]]
)
TOOL_TIP_MM = (110.0, 100.0, 50.0)


def _keyframe() -> RgbdFrame:
    """The table 350 mm away, wider than the stage (it reaches X -87..287 mm), with a
    tool: its tip 50 mm above the table (inside the travel), its body at 100 mm (above
    the 80 mm Z travel), and a hole."""
    depth = np.full((48, 64), 350.0, dtype=np.float32)
    depth[20:28, 30:38] = 300.0  # the shaft near the tip: Z 50 mm, about (110, 100)
    depth[12:18, 30:38] = 250.0  # the body: Z 100 mm
    depth[40, 10] = 0.0  # a hole (no depth)
    color = np.zeros((48, 64, 3), dtype=np.uint8)
    color[..., 1] = 120
    return RgbdFrame(color, depth, INTRINSICS, time_s=1.0, frame_number=1, serial="TEST")


def _clip(left_hz: float, right_hz: float, n: int = 4800) -> AudioClip:
    t = np.arange(n) / 48_000.0
    samples = np.column_stack(
        [0.5 * np.sin(2 * np.pi * left_hz * t), 0.25 * np.sin(2 * np.pi * right_hz * t)]
    ).astype(np.float32)
    return AudioClip(samples=samples, rate_hz=48_000.0, start_s=0.0)


def _make_session(
    directory: Path,
    meta: dict,
    *,
    probes: int = 3,
    keyframe: bool = False,
    tool_mm: tuple[float, float, float] | None = None,
    classified: bool = False,
) -> Path:
    """A closed session of ``probes`` probes (force features, a two-channel clip each:
    left 440 Hz, right 1000 Hz + 100 Hz per probe), optionally with a keyframe and
    with predictions."""
    session = Session.create(directory, meta)
    try:
        job = session.add_job("scan", {"kind": "scan", "plan": {}})
        session.set_job_state(job, "running")
        if keyframe:
            session.record_keyframe(job, _keyframe(), LOOKING_DOWN, tool_mm=tool_mm)
        for index in range(probes):
            soft = index % 2 == 0
            features = {
                "stiffness_n_per_mm": 0.5 if soft else 3.0,
                "indentation_mm": 2.0 if soft else 0.5,
                "smoothness": 0.1,
            }
            probe = session.record_probe(
                job, index, _trace(10.0 + index, 10.0), _clip(440.0, 1000.0 + 100 * index), features
            )
            if classified:
                p = {"hard": 0.2, "soft": 0.8} if soft else {"hard": 0.9, "soft": 0.1}
                session.record_prediction(probe, p, max(p, key=p.__getitem__))
        session.set_job_state(job, "completed")
    finally:
        session.close()
    return directory


def _force_model(path: Path) -> Path:
    """A small force-only classifier (``soft`` and ``hard``) saved at ``path``."""
    from analysis.models import save, train

    rows, labels = [], []
    rng = np.random.default_rng(0)
    for k in range(16):
        soft = k % 2 == 0
        rows.append(
            {
                "stiffness_n_per_mm": (0.5 if soft else 3.0) + 0.1 * rng.standard_normal(),
                "indentation_mm": (2.0 if soft else 0.5) + 0.1 * rng.standard_normal(),
                "smoothness": 0.1 + 0.01 * rng.standard_normal(),
            }
        )
        labels.append("soft" if soft else "hard")
    model, _ = train(rows, labels, sensors="force", cv_folds=2)
    return save(model, path)


def _reviewer(app):
    """A browser (on the wire) admitted to the review ``app``, and its Sessions panel."""
    known = set(app.panels)
    client = ViserWireClient(app.console.server.get_port())
    _wait(lambda: set(app.panels) - known, 60, "the reviewer's Sessions panel")
    (client_id,) = set(app.panels) - known
    return client, app.panels[client_id]


def _gui_id(client: ViserWireClient, label: str, kind: str | None = None) -> str:
    """The uuid of the GUI component ``label``, once the browser has been given it."""

    def given() -> bool:
        try:
            client.gui_id(label, kind=kind)
        except KeyError:
            return False
        return True

    _wait(given, 30, f"the browser to get {label!r}")
    return client.gui_id(label, kind=kind)


def _options_sent(client: ViserWireClient, uuid: str) -> tuple[str, ...]:
    """The options the browser was last told dropdown ``uuid`` has."""
    options = tuple(client.gui_component(uuid).data["props"]["options"])
    for message in client.messages_of("GuiUpdateMessage"):
        if message.data.get("uuid") == uuid and "options" in message.data.get("updates", {}):
            options = tuple(message.data["updates"]["options"])
    return options


def test_the_keyframe_cloud_is_cropped_to_the_live_box_of_the_sessions_travel(tmp_path):
    """Review crops a keyframe as the live feed crops a frame: the same box, made by the
    same function from the stage travel the session recorded (by ``delineate scan`` on
    the real bench, or the simulated scene's); the tool's body above the travel and the
    table off the stage are left out. A session that tells no travel keeps the
    keyframe's own extent."""
    assert stage_crop_box_mm((200.0, 200.0, 80.0)) == ((-20.0, -20.0, -5.0), (220.0, 220.0, 80.0))
    scan_meta = {
        "bench": "serial",
        "workspace_mm": {"x": [0.5, 200.0], "y": [0.5, 200.0], "resolution": 0.01},
        "firmware_settings": {"travel_x": 200.0, "travel_y": 200.0, "travel_z": 80.0},
    }
    assert session_travel_mm(scan_meta) == (200.0, 200.0, 80.0)
    assert session_travel_mm({"bench": "sim", "scene": "materials"}) == (200.0, 200.0, 80.0)
    assert session_travel_mm({"bench": "serial", "scene": None}) == (None, None, None)

    directory = _make_session(tmp_path / "scan", scan_meta, keyframe=True)
    timelines = Timelines()
    try:
        timeline = timelines.open(directory)
        moment = timeline.moment(timeline.event_count)
        assert moment.keyframe_id is not None
        points, colours = timelines.cloud(timeline, moment.keyframe_id)
        low, high = stage_crop_box_mm((200.0, 200.0, 80.0))
        assert len(points) > 500 and colours.shape == (len(points), 3)
        assert (points >= np.array(low) - 1e-3).all() and (points <= np.array(high) + 1e-3).all()
        assert points[:, 2].max() == pytest.approx(50.0, abs=1.0)  # the body (100 mm) is gone
        assert (colours[:, 1] == 120).all()  # the image's colours, no filler for holes

        # The live feed, fed the same frame, makes the same cloud.
        frame, transform = SessionReader(directory).keyframe(moment.keyframe_id)

        class Camera:
            intrinsics = INTRINSICS

            def read_latest(self, max_age_s: float = 0.5) -> RgbdFrame:
                return frame

        bus, live = EventBus(), []
        bus.subscribe(live.append, kinds=(CloudFrame,))
        feed = LiveFeed(
            Camera(),  # type: ignore[arg-type]
            transform,
            bus,
            crop_box_mm=stage_crop_box_mm((200.0, 200.0, 80.0)),
        )
        feed.step()
        (event,) = live
        assert np.array_equal(np.asarray(event.points_mm), points)
        assert np.array_equal(np.asarray(event.colors), colours)

        uncropped = voxel_decimate(
            CloudProjector(INTRINSICS, LOOKING_DOWN).points(frame.depth_mm, frame.color), 1.5
        )
        assert len(uncropped) > len(points)
        assert np.asarray(uncropped.points_mm)[:, 2].max() == pytest.approx(100.0, abs=1.0)
        # Nothing known of the travel: the keyframe's own extent (nothing cut away).
        unknown = keyframe_cloud(frame, transform, (None, None, None))
        assert len(unknown) == len(uncropped)
        # X and Y known, Z not: the table off the stage goes, the body stays.
        partial = keyframe_cloud(frame, transform, (200.0, 200.0, None))
        assert np.asarray(partial.points_mm)[:, 0].min() >= -20.0 - 1e-3
        assert np.asarray(partial.points_mm)[:, 2].max() == pytest.approx(100.0, abs=1.0)
    finally:
        timelines.close()


def test_a_keyframe_that_knows_where_the_tool_was_gets_the_tool_mask(tmp_path):
    """The hook for the live feed's tool mask: a session that stored the tool tip with
    its keyframe hands it to ``Timelines(tool_mask=...)``, which drops the tool's own
    points; without the mask, or without the tool's position, they stay."""
    seen: list[tuple[float, float, float]] = []

    def tool_mask(points_mm: np.ndarray, tip_mm: tuple[float, float, float]) -> np.ndarray:
        seen.append(tip_mm)
        near = np.hypot(points_mm[:, 0] - tip_mm[0], points_mm[:, 1] - tip_mm[1]) < 25.0
        return ~(near & (points_mm[:, 2] > tip_mm[2] - 2.0))

    meta = {"bench": "sim", "scene": "materials"}
    known = _make_session(tmp_path / "known", meta, keyframe=True, tool_mm=TOOL_TIP_MM)
    unknown = _make_session(tmp_path / "unknown", meta, keyframe=True)
    masked, plain = Timelines(tool_mask=tool_mask), Timelines()
    try:
        for timelines, directory, tool_left in (
            (masked, known, False),
            (plain, known, True),
            (masked, unknown, True),
        ):
            timeline = timelines.open(directory)
            moment = timeline.moment(timeline.event_count)
            assert moment.keyframe_id is not None
            points, _ = timelines.cloud(
                timeline, moment.keyframe_id, tool_mm=moment.keyframe_tool_mm
            )
            assert bool(points[:, 2].max() > 40.0) is tool_left, directory
        assert seen == [TOOL_TIP_MM]
    finally:
        masked.close()
        plain.close()


def test_the_sessions_list_shows_every_session_of_the_folder_and_keeps_up(tmp_path):
    """Every session of the folder is offered (nested ones too, and the one being
    recorded), labelled with its name, date and probe count; one recorded while the page
    is open appears in the browser's list without a reload, and the session being
    reviewed stays picked."""
    root = tmp_path / "runs"
    meta = {"bench": "sim", "scene": "materials"}
    _make_session(root / "tpu", meta, probes=3)
    _make_session(root / "2024-06" / "silicone", meta, probes=1)
    (root / "exports").mkdir()  # a folder of other things
    (root / "exports" / "probes.csv").write_text("x\n")
    recording = Session.create(root / "live", meta)  # open for writing, as serve's is
    try:
        assert {p.name for p in list_session_dirs(root)} == {"tpu", "silicone", "live"}
        app = open_review(root, port=0)
        try:
            client, panel = _reviewer(app)
            with client:
                uuid = _gui_id(client, "Session", "GuiDropdownMessage")

                def offered() -> tuple[str, ...]:
                    return _options_sent(client, uuid)

                _wait(lambda: len(offered()) == 3, 30, "three sessions in the browser's list")
                labels = offered()
                assert any(x.startswith("tpu · ") and x.endswith(" · 3 probes") for x in labels)
                assert any(x.startswith("silicone · ") and x.endswith(" · 1 probe") for x in labels)
                assert any(x.startswith("live · ") and x.endswith("recording now") for x in labels)
                assert all(len(x.split(" · ")[1]) == len("2025-01-31 14:05") for x in labels)
                assert panel.timeline is not None
                picked = panel.timeline.directory
                assert (panel.chosen() or Path()).resolve() == picked

                _make_session(root / "later", meta, probes=2)  # while the page is open
                _wait(
                    lambda: any(x.startswith("later · ") for x in offered()),
                    30,
                    "the new session in the browser's list",
                )
                assert len(offered()) == 4
                assert (panel.chosen() or Path()).resolve() == picked
        finally:
            app.close()
    finally:
        recording.close()


def test_a_console_offers_its_own_folder_and_the_default_sessions_folder(tmp_path, monkeypatch):
    """``serve --session runs/live`` offers ``runs/`` and also the default folder, where
    ``delineate scan`` records without ``--session``; each session once."""
    from app.console.review import console_sessions
    from app.recording.session import default_sessions_dir

    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    meta = {"bench": "sim", "scene": "materials"}
    default = default_sessions_dir()
    _make_session(default / "20260101-120000", meta, probes=1)
    _make_session(tmp_path / "runs" / "tpu", meta, probes=1)
    live = Session.create(tmp_path / "runs" / "live", meta)
    try:
        found = console_sessions(tmp_path / "runs" / "live")
        assert sorted(p.name for p in found) == ["20260101-120000", "live", "tpu"]
        assert [p.name for p in console_sessions(default / "20260101-120000")] == [
            "20260101-120000"
        ]
    finally:
        live.close()


def test_a_reviewed_probe_plays_both_microphones(tmp_path):
    """The player of a probe opened in review holds the stored clip's two channels, left
    and right, at its rate (read back from what the browser was sent)."""
    import base64
    import io
    import re

    from scipy.io import wavfile

    directory = _make_session(tmp_path / "s", {"bench": "sim", "scene": "materials"}, probes=2)
    reader = SessionReader(directory)
    try:
        stored = reader.clip(reader.probes()[-1]["id"])
    finally:
        reader.close()
    assert stored is not None and stored.samples.shape == (4800, 2)
    app = open_review(directory, port=0)
    try:
        client, _panel = _reviewer(app)
        with client:
            found = re.compile(r'src="data:audio/wav;base64,([A-Za-z0-9+/=]+)"')

            def players() -> list[str]:
                texts = [str(m.data) for m in client.messages_of("GuiUpdateMessage")]
                texts += [str(m.data) for m in client.messages_of("GuiHtmlMessage")]
                return [g for t in texts for g in found.findall(t)]

            _wait(lambda: players(), 30, "an audio player for the latest probe")
            rate, pcm = wavfile.read(io.BytesIO(base64.b64decode(players()[-1])))
            assert rate == 48_000 and pcm.shape == (4800, 2) and pcm.dtype == np.int16
            heard = pcm.astype(np.float64) / 32767
            gain = 10.0 ** (listening_gain_db(stored) / 20.0)  # one gain, both channels
            assert np.abs(heard).max() == pytest.approx(10 ** (-1 / 20), abs=1e-3)  # -1 dBFS
            assert np.allclose(heard, stored.samples * gain, atol=2 / 32767)
            assert not np.allclose(heard[:, 0], heard[:, 1], atol=0.05)  # two channels
    finally:
        app.close()


def test_an_unclassified_session_says_so_and_a_chosen_model_colours_it(tmp_path):
    """A session recorded without a classifier says plainly how to colour it; picking a
    model and re-classifying colours its probes (and keeps them coloured while
    scrubbing). A classified session says nothing of the kind."""
    from app.recording.probability_colours import UNCLASSIFIED_RGB

    root = tmp_path / "runs"
    meta = {"bench": "sim", "scene": "materials"}
    _make_session(root / "plain", meta, probes=4)
    _make_session(root / "done", meta, probes=4, classified=True)
    model = _force_model(root / "force.skops")
    app = open_review(root / "plain", port=0, models=[model])
    try:
        client, panel = _reviewer(app)
        with client:
            # the model is offered once checked (in the background): the hint follows
            _wait(lambda: "Re-classify with" in panel.info.content, 30, "the unclassified hint")
            assert "not classified" in panel.info.content and model.name in panel._model_choices
            client.send_gui_update(
                _gui_id(client, "Re-classify with", "GuiDropdownMessage"), {"value": model.name}
            )
            client.click_button(_gui_id(client, "Re-classify and compare"))
            # the re-classification is stored, then shown: wait for the panel to say it
            _wait(
                lambda: panel.reclassified is not None and "force.skops" in panel.info.content,
                60,
                "the re-classification shown",
            )
            assert "not classified" not in panel.info.content
            assert "force.skops" in panel.info.content
            assert panel.moment is not None
            probes, _ = panel.moment.state.snapshot()
            assert [m.predicted for m in probes] == ["soft", "hard", "soft", "hard"]
            assert panel.comparison.visible
            panel.show(panel.timeline.position_of_probe(2))  # type: ignore[union-attr]
            probes, _ = panel.moment.state.snapshot()
            assert len(probes) == 2 and all(m.probabilities for m in probes)
            app.views.refresh_now()

            def colours() -> np.ndarray | None:
                for message in reversed(client.messages_of("BatchedMeshesMessage")):
                    if message.data.get("name") == "/stage/probes":
                        return np.asarray(message.data["props"]["batched_colors"]).reshape(-1, 3)
                return None

            def coloured() -> bool:
                drawn = colours()
                return (
                    drawn is not None
                    and len(drawn) == 2
                    and not (drawn == np.array(UNCLASSIFIED_RGB)).all(axis=1).any()
                )

            # (the refresher may draw the 2 probes once before their colours: wait for both)
            _wait(coloured, 30, "2 probes drawn in the re-classification's colours")

            panel.open(root / "done")
            assert panel.reclassified is None and "not classified" not in panel.info.content
    finally:
        app.close()


def test_back_to_live_gives_the_view_its_own_recordings_again(tmp_path):
    """After reviewing a session, a clicked live probe's sound comes from the live
    session again, not from the reviewed one's reader (where its id means another
    probe, or none)."""
    import viser

    from app.console.review import ReviewPanel
    from app.console.views import ClientView
    from app.recording.scan_state import ScanState

    directory = _make_session(tmp_path / "old", {"bench": "sim", "scene": "materials"})
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    timelines = Timelines()
    try:
        with ViserWireClient(server.get_port()):
            _wait(lambda: server.get_clients(), 60, "the browser to connect")
            (client,) = server.get_clients().values()
            live = ScanState()

            def live_clip(_mark):
                return None

            view = ClientView(client, live, load_clip=live_clip)
            panel = ReviewPanel(
                client, view, timelines, sessions=lambda: [directory], live_state=live, relist_s=0
            )
            panel.open(directory)
            assert view.load_clip is not live_clip and view.state is not live
            panel.back_to_live()
            assert view.load_clip is live_clip and view.load_trace is None and view.state is live
            panel.close()
    finally:
        timelines.close()
        server.stop()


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
            pages[0].get_by_text("Play", exact=True).click()
            _wait(
                lambda: panels[0].moment is not None and panels[0].moment.probes > 5, 30, "playback"
            )
            pages[0].get_by_text("Play", exact=True).click()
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
