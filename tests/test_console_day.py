"""The operator's day in headless Chromium at a laptop's 1366×625 and at 1920×1080: the
E-STOP stays visible and clickable under ten notifications, after a try to fold its
panel, in an alarm, after a reload and when the link is lost; Esc E-stops; Bench status
says what the bench latched and Run is off with the reason; Home closes the stop
notifications; a double click on Run queues one job; a reload keeps the operator; the
token field shows dots; a lost link shows a banner that says since when.

Screenshots are kept in ``test-artifacts/console/``.
"""

from __future__ import annotations

import math
import time

import pytest

from tests.test_console_browser import ARGS, CHROMIUM, open_page
from tests.test_console_e2e import FINAL, _screenshot, _wait, concentric_console, log_in_as_operator
from tests.test_console_ux import UNCOVERED

LAPTOP = {"width": 1366, "height": 625}
DESKTOP = {"width": 1920, "height": 1080}
SPEED = 20.0

BANNER = """() => {
    const after = getComputedStyle(document.body, '::after');
    return after.display !== 'none' && after.position === 'fixed' ? after.content : '';
}"""
TOKEN_MASK = """() => {
    const label = [...document.querySelectorAll('label')]
        .find(l => l.textContent.includes('Operator token'));
    const input = label.parentElement.parentElement.parentElement.querySelector('input');
    return getComputedStyle(input).webkitTextSecurity;
}"""
STOP_TOASTS = """() => [...document.querySelectorAll('.mantine-Notification-root')]
    .filter(n => /E-stop|stopped/.test(n.textContent)).length"""


@pytest.fixture
def console_app(tmp_path, concentric_model):
    with concentric_console(tmp_path / "session", concentric_model, SPEED) as app:
        yield app


PINNED = (
    "(el) => el.closest('[data-floating-window]')?.querySelector('[data-delineate-pinned]') != null"
)
FOCUS_LABEL_FIELD = """() => {
    const label = [...document.querySelectorAll('label')]
        .find(l => l.textContent.includes('Label (for training)'));
    label.parentElement.parentElement.parentElement.querySelector('input').focus();
}"""


def _estop_usable(page) -> bool:
    """One E-STOP, in view, uncovered, in the status panel that cannot be folded."""
    estop = page.get_by_role("button", name="E-STOP")
    return estop.count() == 1 and bool(estop.evaluate(UNCOVERED)) and estop.evaluate(PINNED)


def test_the_e_stop_is_never_covered_and_the_bench_state_is_always_shown(console_app):
    from playwright.sync_api import sync_playwright

    app = console_app
    started = time.monotonic()

    def say(what: str) -> None:
        print(f"[{time.monotonic() - started:5.1f} s] {what}", flush=True)

    def alarmed() -> bool:
        return app.worker.motion.alarm() is not None

    def home() -> None:
        page.get_by_role("button", name="Home").click()
        _wait(lambda: not alarmed(), 60, "Home to clear the alarm")
        page.wait_for_selector("text=Alarm latched", state="detached", timeout=30_000)

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page, client, panel = log_in_as_operator(browser, app, LAPTOP)
        say("logged in")

        # Ten notifications stack at the top left; none covers E-STOP or Home.
        for k in range(10):
            client.add_notification(f"Note {k}", "a message that stays", color="yellow")
        _wait(lambda: page.locator(".mantine-Notification-root").count() >= 10, 30, "10 shown")
        assert _estop_usable(page), "ten notifications cover the E-STOP"
        assert page.get_by_role("button", name="Home").evaluate(UNCOVERED)

        # A tap on the panel's grip bar or its title does not fold it.
        page.locator("[data-dock-griphandle]").first.click(force=True)
        page.get_by_text("Bench status").first.click(force=True)
        time.sleep(0.5)  # a fold animates; give it the time it would take
        assert _estop_usable(page), "the status panel folded the E-STOP away"
        _screenshot(page, "day-notifications")
        say("ten notifications, fold tried")

        # A spokes plan (the longest panel) previews with Run in view at 1366x625.
        for k in range(6):
            angle = k * math.pi / 3
            panel.drawing.add((100 + 8 * math.cos(angle), 100 + 8 * math.sin(angle), 17.0))
        panel.drawing.close()
        panel._drawing_changed()
        _wait(lambda: not panel.run_button.disabled, 20, "Run on for the spokes plan")
        page.wait_for_selector("text=spokes:")
        assert page.get_by_role("button", name="Run").evaluate(UNCOVERED), "Run out of view"

        # E-STOP with no job: the status says the alarm and what to do; Run is off.
        panel.drawing.clear()
        panel.kind.value = "single"
        panel.drawing.add((100.0, 100.0, 17.0))
        panel._drawing_changed()
        _wait(lambda: not panel.run_button.disabled, 20, "Run on for the single probe")
        page.get_by_role("button", name="E-STOP").click()
        _wait(alarmed, 20, "the E-stop's alarm")
        page.wait_for_selector("text=Alarm latched: E-stop")
        page.wait_for_selector("text=Run is off: the bench is in alarm")
        assert panel.run_button.disabled
        assert page.locator("text=then press Home").count() >= 1
        assert _estop_usable(page)
        home()
        _wait(lambda: page.evaluate(STOP_TOASTS) == 0, 10, "Home to close the stop notices")
        say("E-STOP, Home")

        # Esc is the E-STOP's key (when no field has the cursor: a field keeps its keys).
        page.evaluate(FOCUS_LABEL_FIELD)
        page.keyboard.press("Escape")
        time.sleep(1.0)  # what a key press would have done by now
        assert not alarmed(), "Esc in a text field E-stopped the bench"
        page.evaluate("() => document.activeElement && document.activeElement.blur()")
        page.keyboard.press("Escape")
        _wait(alarmed, 20, "the Esc key's E-stop")
        page.wait_for_selector("text=Alarm latched: E-stop")
        _screenshot(page, "day-alarm")
        home()
        say("Esc, Home")

        # A double click on Run queues one job; Run is off while it runs.
        jobs_before = set(app.state.jobs)
        _wait(lambda: not panel.run_button.disabled, 20, "Run on again")
        page.get_by_role("button", name="Run").dblclick()
        job = _wait(lambda: next(iter(set(app.state.jobs) - jobs_before), None), 20, "the job")
        _wait(lambda: app.state.jobs[job].state in FINAL, 60, "the single probe")
        assert app.state.jobs[job].state == "completed", app.state.jobs[job]
        assert set(app.state.jobs) - jobs_before == {job}, "a double click queued two jobs"
        say("double click: one job")

        # A reload keeps the operator; a newcomer's token field shows dots.
        page.reload()
        page.wait_for_selector("text=a reload keeps it", timeout=30_000)
        assert _estop_usable(page), "the E-STOP is gone after a reload"
        observer = open_page(browser, app.url, "Become operator", viewport=LAPTOP)
        assert observer.evaluate(TOKEN_MASK) == "disc"
        assert observer.get_by_role("button", name="E-STOP").count() == 0
        observer.close()
        say("reloaded, still the operator")

        page.set_viewport_size(DESKTOP)
        time.sleep(0.5)  # the panels re-anchor to the new size
        assert _estop_usable(page), "the E-STOP is covered at 1920x1080"
        _screenshot(page, "day-desktop")
        page.set_viewport_size(LAPTOP)

        # The link is lost: a banner says since when, and to use the hardware E-stop.
        assert page.evaluate(BANNER) == ""
        app.console.server.stop()
        _wait(lambda: page.evaluate(BANNER), 30, "the lost-link banner")
        banner = page.evaluate(BANNER)
        assert "No link to the console since" in banner and "hardware E-stop" in banner
        assert page.get_by_role("button", name="E-STOP").count() == 1  # shown, dimmed
        _screenshot(page, "day-lost-link")
        say("lost link")
        browser.close()
