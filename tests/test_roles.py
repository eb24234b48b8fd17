"""Operator and observers: only the browser with the token gets controls that move the bench."""

from __future__ import annotations

import time

import pytest

from app.bus import EventBus
from app.console.roles import MAX_ATTEMPTS, OperatorGate, Roles, estop_panel, new_token
from app.console.server import start_console
from app.jobs import Worker
from hardware.sim.bench import SimBench
from tests.test_console_browser import ARGS, CHROMIUM, open_page


def test_one_operator_at_a_time_and_wrong_tokens_lock_a_browser():
    token = new_token()
    roles = Roles(token)
    assert roles.login(1, "nope").startswith("wrong token")
    assert roles.login(1, f" {token} ") == "operator"  # pasted with spaces
    assert roles.is_operator(1) and not roles.is_operator(2)
    assert "another browser is the operator" in roles.login(2, token)
    assert roles.leave(1) and roles.operator is None
    assert roles.login(2, token) == "operator"
    for _ in range(MAX_ATTEMPTS):
        roles.login(3, "guess")
    assert roles.login(3, token).startswith("locked")  # even the right one, once locked
    with pytest.raises(ValueError, match="at least 12"):
        Roles("short")


def test_only_the_browser_with_the_token_gets_the_e_stop_and_it_stops_the_bench():
    from playwright.sync_api import sync_playwright

    bench = SimBench("materials", seed=0)
    bench.home()
    worker = Worker(bench, bench.audio, EventBus())
    console = start_console(bench.scene, port=0)
    token = new_token()
    OperatorGate(console.server, token, estop_panel(worker.estop))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            operator, observer = (
                open_page(
                    browser, console.url, "Become operator", viewport={"width": 1000, "height": 700}
                )
                for _ in range(2)
            )
            observer.get_by_role("textbox").first.fill("not-the-token")
            observer.get_by_role("button", name="Become operator").click()
            observer.wait_for_selector("text=wrong token")
            operator.get_by_role("textbox").first.fill(token)
            operator.get_by_role("textbox").first.press("Enter")
            operator.get_by_role("button", name="Become operator").click()
            operator.wait_for_selector("text=E-STOP")
            time.sleep(0.5)
            assert observer.get_by_role("button", name="E-STOP").count() == 0
            assert bench.alarm() is None
            operator.get_by_role("button", name="E-STOP").click()
            deadline = time.monotonic() + 10
            while bench.alarm() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            alarm = bench.alarm()
            assert alarm is not None and "estop" in alarm.code
            browser.close()
    finally:
        worker.shutdown(timeout=2.0)
        console.stop()
