"""The console end to end in headless Chromium, on the simulated bench: an operator logs
in, draws an ROI by clicking on the sample, runs a spokes job and sees the probes
coloured; E-stops a running job; an observer sees the same probes and has no controls.

Screenshots are kept in ``test-artifacts/console/`` (the README shows one).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import viser.transforms as vtf

from app.bench.build import build_bench
from app.bench.config import SimBenchConfig
from app.console.app import ConsoleApp, open_console
from hardware.sim.noise import noise_profile
from hardware.sim.scene import load_scene
from tests.test_console_browser import ARGS, CHROMIUM, open_page

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts" / "console"
VIEWPORT = {"width": 1200, "height": 800}
ROI_CENTRE_MM = (100.0, 100.0)
ROI_RADIUS_MM = 9.0
FINAL = ("completed", "failed", "cancelled", "interrupted")
TOP_Z_MM = 17.0  # concentric: the TPU top
SPEED = 15.0
"""Simulated seconds per wall second (the E-stopped run goes at 3)."""
LIVE_FPS = 0.25
"""The live cloud's rate in the browser tests. The scene is static and the tool is drawn
from its pose, so one frame serves the clicks and colours; a page in software WebGL
spends up to a core-second on each frame it receives (the streaming rate itself is
``bench_console.py``'s and ``test_console_app.py``'s)."""


def _wait(condition, timeout_s: float, what: str, step_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(step_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def _screenshot(page, name: str) -> np.ndarray:
    import matplotlib.image

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    data = page.screenshot()
    (ARTIFACTS / f"{name}.png").write_bytes(data)
    return matplotlib.image.imread(io.BytesIO(data), format="png")[..., :3]


def _look_down(client) -> None:
    """Put a browser's camera straight above the sample (stage frame in metres), and wait
    until the browser reports that camera back: from then on it draws from there, and
    ``client.camera`` holds its real aspect ratio."""
    target = (0.100, 0.100, 0.15)
    reported = threading.Event()

    def seen(camera) -> None:
        if np.allclose(camera.position, target, atol=1e-4):
            reported.set()

    client.camera.on_update(seen)
    with client.atomic():
        client.camera.position = target
        client.camera.look_at = (0.100, 0.100, 0.0)
        client.camera.up_direction = (0.0, 1.0, 0.0)
    assert reported.wait(60), "the browser never reported the camera it was given"


def _screen_of(client, point_mm, box) -> tuple[float, float]:
    """Page pixel of a stage-frame point (mm) in this client's camera view."""
    camera = client.camera
    rotation = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()
    p = rotation.T @ (np.asarray(point_mm) * 0.001 - np.asarray(camera.position))
    tan_half = math.tan(camera.fov / 2)
    u = (p[0] / p[2] / (tan_half * camera.aspect) + 1) / 2
    v = (p[1] / p[2] / tan_half + 1) / 2
    return box["x"] + u * box["width"], box["y"] + v * box["height"]


def _coloured_pixels(image: np.ndarray, box, centre_px, radius_px: float) -> int:
    """Pixels of the probability colour scale (blue through magenta to red) near
    ``centre_px``: red or blue well above green. The samples themselves are black,
    green and grey; the scale's middle (a classifier unsure under the sensors' noise)
    is magenta, which counts too."""
    h, w, _ = image.shape
    yy, xx = np.mgrid[0:h, 0:w]
    near = (xx - centre_px[0]) ** 2 + (yy - centre_px[1]) ** 2 < radius_px**2
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    blue = (b > r + 0.25) & (b > g + 0.15)
    red = (r > g + 0.3) & (r > b + 0.3)
    violet = (r > g + 0.15) & (b > g + 0.1)
    return int(((blue | red | violet) & near).sum())


@contextlib.contextmanager
def concentric_console(session_dir: Path, model, speed: float):
    """A console on the real-time simulated concentric stack at ``speed``, calibrated,
    colouring by ``model``, its live cloud at ``LIVE_FPS``; closed with its bench.

    The bench has the default noise but an ideal camera, whose true pose is then its
    calibration, as a calibrated bench's is to within its error: the test's clicks
    land where its stage coordinates say."""
    noise = dataclasses.replace(noise_profile(), camera=noise_profile("ideal").camera)
    bench = build_bench(SimBenchConfig(scene="concentric", realtime=True, speed=speed, noise=noise))
    bench.stage_from_camera = bench.camera.stage_from_camera  # type: ignore[attr-defined]
    app = open_console(
        bench, load_scene("concentric"), session_dir, model=model, port=0, live_fps=LIVE_FPS
    )
    try:
        yield app
    finally:
        app.close()
        bench.close()


@pytest.fixture
def console_app(tmp_path, concentric_model):
    with concentric_console(tmp_path / "session", concentric_model, SPEED) as app:
        yield app


def _client_of(app: ConsoleApp, known: set[int]):
    def new_client():
        fresh = [c for cid, c in app.console.server.get_clients().items() if cid not in known]
        return fresh[0] if fresh else None

    return new_client


def log_in_as_operator(browser, app: ConsoleApp, viewport: dict):
    """A new page on ``app`` logged in with its token: (Playwright page, its viser client,
    its operator panel)."""
    page = open_page(browser, app.url, "Become operator", viewport=viewport)
    client = _wait(_client_of(app, set()), 20, "the operator's browser to connect")
    page.get_by_role("textbox").first.fill(app.token)
    page.get_by_role("button", name="Become operator").click()
    page.wait_for_selector("text=Close polygon")
    panel = _wait(lambda: app.panels.get(client.client_id), 10, "the operator panel")
    return page, client, panel


def test_operator_draws_runs_spokes_e_stops_sees_colours_observer_watches(console_app):
    from playwright.sync_api import sync_playwright

    app = console_app
    started = time.monotonic()

    def say(what: str) -> None:
        print(f"[{time.monotonic() - started:5.1f} s] {what}", flush=True)

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        operator, op_client, panel = log_in_as_operator(browser, app, VIEWPORT)
        say("logged in")
        # Clicks meet the live cloud; before its first frame they fall back to the table
        # plane (z = 0), which a slow machine showed for the first vertex.
        _wait(lambda: panel.cloud.points() is not None, 60, "the first live cloud")
        _look_down(op_client)
        canvas = operator.locator("canvas").first.bounding_box()
        assert canvas is not None

        # Draw a hexagon ROI on the TPU top by clicking the screen.
        wanted = [
            (
                ROI_CENTRE_MM[0] + ROI_RADIUS_MM * math.cos(k * math.pi / 3),
                ROI_CENTRE_MM[1] + ROI_RADIUS_MM * math.sin(k * math.pi / 3),
                TOP_Z_MM,
            )
            for k in range(6)
        ]
        for k, point in enumerate(wanted):
            x, y = _screen_of(op_client, point, canvas)
            operator.mouse.click(x, y)
            _wait(lambda k=k: len(panel.drawing.vertices) > k, 10, f"vertex {k + 1}")
        picked = np.array(panel.drawing.vertices)
        error_mm = np.hypot(*(picked[:, :2] - np.array(wanted)[:, :2]).T)
        assert error_mm.max() < 2.0, f"picked vertices are off by {error_mm.max():.2f} mm"
        assert np.all(np.abs(picked[:, 2] - TOP_Z_MM) < 2.0), picked[:, 2]
        say("drawn")
        operator.get_by_role("button", name="Close polygon").click()
        _wait(lambda: panel.preview is not None, 10, "the plan preview")
        operator.wait_for_selector("text=probes")  # count and ETA shown
        planned = panel.preview.probe_count

        # Run, and E-stop it while it runs: slowly enough that the whole plan takes
        # about a minute, however long a loaded machine takes to deliver the click.
        app.worker.motion.clock.set_speed(3.0)
        operator.get_by_role("button", name="Run").click()
        first = _wait(lambda: max(app.state.jobs, default=None), 10, "the job to be queued")
        _wait(lambda: app.state.jobs[first].done >= 2, 60, "the first probes")
        operator.get_by_role("button", name="E-STOP").click(no_wait_after=True)
        _wait(lambda: app.state.jobs[first].state in FINAL, 20, "the E-stopped job to end")
        assert app.state.jobs[first].state == "failed", app.state.jobs[first]
        assert app.state.jobs[first].message == "E-stop"
        alarm = app.worker.motion.alarm()
        assert alarm is not None and "estop" in alarm.code
        stopped_at = app.state.jobs[first].done
        assert stopped_at < planned
        app.worker.motion.clock.set_speed(SPEED)
        operator.wait_for_selector("text=press Home")
        _screenshot(operator, "operator-after-estop")
        time.sleep(1.0)
        assert app.state.jobs[first].done == stopped_at  # nothing moved on
        say(f"E-stopped after {stopped_at} probes")

        # Home clears the alarm; run the plan again to the end.
        operator.get_by_role("button", name="Home").click()
        home = _wait(lambda: first + 1 in app.state.jobs and first + 1, 10, "the home job")
        _wait(lambda: app.state.jobs[home].state in FINAL, 60, "homing")
        assert app.state.jobs[home].state == "completed", app.state.jobs[home]
        assert app.worker.motion.alarm() is None
        operator.get_by_role("button", name="Run").click()
        scan = _wait(lambda: home + 1 in app.state.jobs and home + 1, 10, "the second scan")
        _wait(lambda: app.state.jobs[scan].state in FINAL, 180, "the scan", step_s=0.5)
        assert app.state.jobs[scan].state == "completed", app.state.jobs[scan]
        probes, _ = app.state.snapshot()
        finished = [m for m in probes if m.job_id == scan]
        assert len(finished) == planned
        assert all(m.probabilities is not None for m in finished if m.features)
        assert app.state.probability_map(app.state.classes[0]) is not None
        say("scanned")
        operator.get_by_role("button", name="Home").click()  # the tool leaves the view
        _wait(
            lambda: app.state.jobs.get(scan + 1) and app.state.jobs[scan + 1].state in FINAL,
            60,
            "homing",
        )

        say("homed")
        # An observer joins and sees the same probes, and has no controls.
        observer = open_page(browser, app.url, "Become operator", viewport=VIEWPORT)
        ob_client = _wait(
            _client_of(app, {op_client.client_id}), 20, "the observer's browser to connect"
        )
        _look_down(ob_client)
        say("the observer looks down")
        centre_mm = (*ROI_CENTRE_MM, TOP_Z_MM)
        edge_mm = (ROI_CENTRE_MM[0] + ROI_RADIUS_MM, ROI_CENTRE_MM[1], TOP_Z_MM)
        for page, client, name in (
            (operator, op_client, "operator"),
            (observer, ob_client, "observer"),
        ):
            box = page.locator("canvas").first.bounding_box()
            centre = _screen_of(client, centre_mm, box)
            radius = 1.6 * math.dist(centre, _screen_of(client, edge_mm, box))
            coloured = 0
            deadline = time.monotonic() + 90  # a page renders in software, maybe late
            while time.monotonic() < deadline:
                image = _screenshot(page, f"{name}-after-scan")
                coloured = _coloured_pixels(image, box, centre, radius)
                if coloured > 300:
                    break
                time.sleep(0.5)
            assert coloured > 300, f"no probability colours in the {name}'s view ({coloured} px)"
        say("colours seen by both")
        assert observer.get_by_role("button", name="E-STOP").count() == 0
        assert observer.get_by_role("button", name="Run").count() == 0
        assert observer.locator("text=Close polygon").count() == 0
        assert observer.locator(f"text=job {scan + 1}").count() >= 1  # the shared status
        assert observer.locator("text=latest probe").count() >= 1

        # Clicks on the probes draw a new ROI through them (not a probe's selection),
        # and the new plan shows above the earlier probes and map.
        operator.get_by_role("button", name="Clear").click()
        _wait(lambda: not panel.drawing.vertices, 10, "the drawing cleared")
        box = operator.locator("canvas").first.bounding_box()
        inner = [m for m in finished if math.dist((m.x_mm, m.y_mm), ROI_CENTRE_MM) < 8.0]
        on = [inner[k * len(inner) // 4] for k in range(4)]
        for k, mark in enumerate(on):
            x, y = _screen_of(op_client, (mark.x_mm, mark.y_mm, mark.z_mm + 2.5), box)
            operator.mouse.click(x, y)
            _wait(lambda k=k: len(panel.drawing.vertices) > k, 10, f"vertex {k + 1} on a probe")
        picked = np.array(panel.drawing.vertices)[:, :2]
        wanted = np.array([(m.x_mm, m.y_mm) for m in on])
        assert np.hypot(*(picked - wanted).T).max() < 2.0, (
            panel.drawing.vertices,
            [(m.x_mm, m.y_mm, m.z_mm) for m in on],
        )
        assert app.views.view(op_client.client_id)._selected is None  # no probe selected
        operator.get_by_role("button", name="Close polygon").click()
        _wait(lambda: panel.preview is not None, 10, "the new plan's preview")
        from app.console.operator import PROBE_TOP_MM

        near = [
            h
            for (tx, ty), h in zip(panel.preview.targets, panel.preview_heights, strict=True)
            if any(math.dist((tx, ty), (m.x_mm, m.y_mm)) < 1.0 for m in finished)
        ]
        tops = max(m.z_mm for m in finished) + PROBE_TOP_MM
        assert near and min(near) >= tops - 1.0, (min(near), tops)
        say("a new ROI drawn through the probes")
        browser.close()
