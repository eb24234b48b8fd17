"""What the operator and observers read and see, without a browser: the status in plain
words, overlays lifted above the cloud, colours that stay coloured, clamped settings
explained over the wire, the chosen plan's fields only, the shared class of interest and
no stale refusal after a good login. (``test_console_ux.py`` looks at the same in
Chromium.)"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from app.console.page.status import duration_words, status_words
from app.console.picking import surface_heights
from app.console.views import BOUNDARY_RGB, PLANNED_RGB, _mfcc_markdown, listening_gain_db
from app.recording.probability_colours import probability_rgb
from app.recording.scan_state import JobView, ProbeMark
from hardware.interfaces import AudioClip
from tests.test_console_security import _notification_after
from tests.viser_wire import ViserWireClient


def test_the_status_says_what_runs_how_far_and_how_long_in_plain_words():
    assert status_words(None) == "**Idle**: no job yet"
    running = JobView(3, "scan", state="running", done=12, total=42, eta_s=73.0)
    running.message = "from target 0"
    line = status_words(running)
    assert line == "**Scan** (job 3): running · 12 of 42 probes done · about 1 min 13 s left"
    failed = JobView(4, "scan", state="failed", done=5, total=42, message="E-stop")
    assert status_words(failed).startswith("**Alarm**: job 4 (scan) stopped · 5 of 42")
    assert "E-stop" in status_words(failed)
    assert status_words(JobView(5, "home", state="completed")) == "**Homing** (job 5): finished"
    assert [duration_words(s) for s in (9.4, 200, 3000, 4000)] == [
        "9 s",
        "3 min 20 s",
        "50 min",
        "1 h 6 min",
    ]


def test_overlays_sit_on_the_top_of_the_cloud_under_them():
    cloud = np.array([[10.0, 10.0, 4.0], [10.5, 10.2, 17.0], [40.0, 40.0, 2.0]])
    heights = surface_heights(cloud, [[10.0, 10.0], [40.0, 41.0], [80.0, 80.0]], default_mm=-1)
    assert heights.tolist() == [17.0, 2.0, -1.0]  # the raised disc, its neighbour, no cloud
    assert surface_heights(None, [[0.0, 0.0]], default_mm=3.0).tolist() == [3.0]
    assert surface_heights(cloud, np.zeros((0, 2))).shape == (0,)


def test_both_ends_of_the_probability_colours_are_saturated_and_overlays_stand_out():
    ends = probability_rgb([0.0, 0.3, 0.5, 0.7, 1.0]).astype(int)
    for r, g, b in ends:
        assert max(r, g, b) - min(r, g, b) > 120, (r, g, b)  # never a pale grey or white
    assert ends[0, 2] > ends[0, 0] + 150 and ends[-1, 0] > ends[-1, 2] + 150
    materials = [(128, 128, 132), (40, 160, 70), (25, 25, 28), (150, 45, 40), (238, 232, 214)]
    for colour in (BOUNDARY_RGB, PLANNED_RGB):
        for material in materials:
            assert np.abs(np.subtract(colour, material)).sum() > 180, (colour, material)


def test_the_mfccs_are_one_table_apart_and_the_player_is_loud_enough():
    features = {"stiffness_n_per_mm": 7.9}
    for channel in ("left", "right"):
        features |= {f"mic_{channel}_mfcc_{i:02d}": float(i) for i in range(1, 13)}
    mark = ProbeMark(1, 0, 1.0, 2.0, 3.0, "force_threshold", features=features, trace=None)
    table = _mfcc_markdown(mark).splitlines()
    assert table[0] == "| MFCC | left | right |" and len(table) == 2 + 12
    assert _mfcc_markdown(ProbeMark(1, 0, 1.0, 2.0, 3.0, "x", {"a": 1.0}, None)) == ""
    quiet = AudioClip(np.full((100, 2), 0.003, np.float32), 48000.0, 0.0)
    gain = listening_gain_db(quiet)
    assert 20 * np.log10(0.003) + gain == pytest.approx(-1.0)
    assert listening_gain_db(AudioClip(np.zeros((10, 2), np.float32), 48000.0, 0.0)) == 0.0


@pytest.fixture
def console(tmp_path: Path, concentric_model):
    from app.bench.build import build_bench
    from app.bench.config import SimBenchConfig
    from app.console.app import open_console
    from hardware.sim.scene import load_scene

    bench = build_bench(SimBenchConfig(scene="concentric", realtime=True, speed=15.0))
    app = open_console(
        bench,
        load_scene("concentric"),
        tmp_path / "session",
        model=concentric_model,
        port=0,
        live=False,
    )
    try:
        yield app
    finally:
        app.close()
        bench.close()


def _props(client: ViserWireClient, label: str) -> dict:
    """The props of the GUI component labelled ``label`` with every update applied."""
    uuid = client.gui_id(label)
    props = dict(client.gui_component(uuid).data.get("props", {}))
    for message in client.messages:
        if message.type == "GuiUpdateMessage" and message.data.get("uuid") == uuid:
            props.update(message.data.get("updates", {}))
    return props


def _until(condition, what: str, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_settings_out_of_range_are_clamped_with_a_notification_that_says_so(console):
    app = console
    with ViserWireClient(app.console.server.get_port(), decode="headers") as client:
        client.wait_for(lambda m: m.data.get("props", {}).get("label") == "Become operator")
        since = len(client.messages)
        client.send_gui_update(client.gui_id("Operator token"), {"value": "wrong"})
        client.click_button(client.gui_id("Become operator"))
        _notification_after(client, since, "Not the operator")
        client.send_gui_update(client.gui_id("Operator token"), {"value": app.token})
        client.click_button(client.gui_id("Become operator"))
        panel = _until(lambda: next(iter(app.panels.values()), None), "the operator panel")
        client.wait_for(lambda m: m.data.get("props", {}).get("label") == "Depth limit (mm)")
        assert any(m.type == "RemoveNotificationMessage" for m in client.messages), (
            "the wrong token's refusal stayed up after the good login"
        )

        # E-STOP and Home are in the status panel that never scrolls, not in the folders.
        estop = client.gui_component(client.gui_id("E-STOP")).data
        assert estop["container_uuid"] == panel.estop_button._impl.parent_container_id
        assert estop["container_uuid"] not in {f._impl.uuid for f in panel.folders}

        for label, sent, used, entered in (
            ("Depth limit (mm)", -5.0, 0.1, "-5 mm was entered"),
            ("Force threshold (N)", 1000.0, 4.4, "1000 N was entered"),
        ):
            since = len(client.messages)
            client.send_gui_update(client.gui_id(label), {"value": sent})
            key = label.split(" (")[0].lower()
            shown = client.wait_for_type(
                "NotificationShowMessage",
                lambda m, entered=entered: entered in m.data["props"]["body"],
                since=since,
            ).data["props"]
            assert (
                shown["title"]
                == f"{panel.limits[key].name} changed to {panel.limits[key].words(used)}"
            )
            assert "must be between" in shown["body"]
            assert panel.limits[key].used == pytest.approx(used)
            _until(
                lambda label=label, used=used: _props(client, label).get("value") == used,
                f"{label} to show {used}",
            )
        assert app.controller.force_limit_n > panel.limits["force threshold"].used
        since = len(client.messages)
        client.send_gui_update(client.gui_id("Feed (mm/s)"), {"value": "fast"})
        refused = _notification_after(client, since, "Refused")
        assert refused == "Feed (mm/s): expected a number, got 'fast'"
        assert panel.limits["feed"].used == 1.0
        since = len(client.messages)
        client.send_gui_update(client.gui_id("Budget (probes)"), {"value": 2.0})  # hidden
        client.send_gui_update(client.gui_id("Depth limit (mm)"), {"value": 4.0})
        _until(lambda: panel.limits["depth limit"].used == 4.0, "the value after it")
        assert panel.limits["budget"].used == 60.0  # the guard dropped the hidden field's

        # Only the chosen plan kind's fields show; the class of interest is the default.
        assert not _props(client, "Budget (probes)").get("visible", True)
        client.send_gui_update(
            client.gui_id("Plan", kind="GuiDropdownMessage"), {"value": "active"}
        )
        _until(lambda: _props(client, "Budget (probes)").get("visible"), "the active fields")
        _until(lambda: not _props(client, "Spokes").get("visible", True), "spokes hidden")
        assert panel.boundary_class.value == "tpu" == app.state.focus_class
        view = app.views.view(panel.client.client_id)
        assert view is not None and view.colour_class() == "tpu"
        since = len(client.messages)
        client.send_gui_update(client.gui_id("Budget (probes)"), {"value": 2})
        body = _notification_after(client, since, "Budget changed to 3 probes")
        assert body.startswith("2 probes was entered; budget must be between 3 probes and 2000")
        assert panel.limits["budget"].used == 3.0
