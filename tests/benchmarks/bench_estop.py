"""Click-to-alarm latency of the console's E-STOP, from the browser's event to the bench's
latched alarm, idle and beside CPU-bound neighbours.

The console on the real-time simulated concentric bench (its live cloud at
``--live-fps``), the operator's page in headless Chromium (software WebGL, as on a lab
PC without a GPU driver). Each trial: the page stamps the E-STOP's ``pointerdown`` with
the wall clock (``performance.timeOrigin + performance.now()``), Playwright clicks it,
and the bench's ``estop`` is stamped with the same clock when the alarm has latched; the
latency is the difference (``*_ms``); ``*_input_ms`` is from the click's input to the
browser instead (a page busy rendering delivers the event late). Home clears the alarm
between trials. Phases:

* ``idle``: nothing else runs (the anchor);
* ``loaded``: ``--neighbours`` processes spin on the CPU beside the console (a
  neighbour's compile, a report) for the whole phase.

Goal (issue 43): p95 ≤ 300 ms loaded. ``meets_goal`` says whether it holds. Prints one
JSON line.

    .venv/bin/python tests/benchmarks/bench_estop.py [--quick] [--trials N]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

GOAL_P95_MS = 300.0
STAMP = """() => {
    const button = [...document.querySelectorAll('button')]
        .find(b => b.textContent.includes('E-STOP'));
    window.__estop_at = null;
    button.addEventListener('pointerdown',
        () => { window.__estop_at = performance.timeOrigin + performance.now(); },
        { once: true });
}"""


def _spin(stop: Any) -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def _percentile(values: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def _phase(
    page: Any, app: Any, latched: dict[str, Any], trials: int
) -> tuple[list[float], list[float]]:
    """``trials`` E-STOP clicks, Home between them: the latencies from the page's
    ``pointerdown`` and from the click's input to the browser (a page busy rendering
    delivers it late), ms."""
    from tests.test_console_e2e import FINAL, _wait

    from_event: list[float] = []
    from_input: list[float] = []
    for _ in range(trials):
        if app.worker.motion.alarm() is not None:
            job = app.controller.home()
            _wait(lambda job=job: app.state.jobs[job].state in FINAL, 120, "homing")
        page.evaluate(STAMP)
        box = page.get_by_role("button", name="E-STOP").bounding_box()
        latched["at"] = None
        sent = time.time()
        page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        _wait(lambda: latched["at"] is not None, 30, "the alarm")
        clicked = page.evaluate("() => window.__estop_at")
        from_event.append(latched["at"] * 1e3 - float(clicked))
        from_input.append((latched["at"] - sent) * 1e3)
    return from_event, from_input


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 trials per phase")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--neighbours", type=int, default=1)
    parser.add_argument("--live-fps", type=float, default=5.0)
    args = parser.parse_args()
    trials = 5 if args.quick else args.trials

    import tests.test_console_e2e as e2e
    from app.bench.compute_threads import limit_compute_threads

    limit_compute_threads()
    e2e.LIVE_FPS = args.live_fps
    # viser prints its banner and "Server stopped" on stdout: keep stdout for the JSON line
    with contextlib.redirect_stdout(sys.stderr):
        figures = measure(trials, args.neighbours, args.live_fps)
    print(json.dumps(figures))


def measure(trials: int, neighbours: int, live_fps: float) -> dict[str, Any]:
    """Both phases' latencies (see the module docstring)."""
    from playwright.sync_api import sync_playwright

    from tests.test_console_browser import ARGS, CHROMIUM
    from tests.test_console_e2e import concentric_console, log_in_as_operator

    figures: dict[str, Any] = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "trials": trials,
        "neighbours": neighbours,
        "live_fps": live_fps,
    }
    with (
        tempfile.TemporaryDirectory() as tmp,
        concentric_console(Path(tmp) / "session", None, 20.0) as app,
    ):
        motion = app.worker.motion
        latched: dict[str, Any] = {"at": None}
        estop = motion.estop

        def stamped_estop() -> None:
            estop()
            latched["at"] = time.time()

        motion.estop = stamped_estop  # type: ignore[method-assign]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page, _client, _panel = log_in_as_operator(browser, app, {"width": 1366, "height": 768})
            for close in page.locator(".mantine-Notification-closeButton").all():
                close.click()
            idle, idle_input = _phase(page, app, latched, trials)
            stop = multiprocessing.Event()
            spinners = [
                multiprocessing.Process(target=_spin, args=(stop,), daemon=True)
                for _ in range(neighbours)
            ]
            for spinner in spinners:
                spinner.start()
            try:
                loaded, loaded_input = _phase(page, app, latched, trials)
            finally:
                stop.set()
                for spinner in spinners:
                    spinner.join(5)
            browser.close()
    for name, values in (
        ("idle", idle),
        ("loaded", loaded),
        ("idle_input", idle_input),
        ("loaded_input", loaded_input),
    ):
        figures[f"{name}_p50_ms"] = round(_percentile(values, 50), 1)
        figures[f"{name}_p95_ms"] = round(_percentile(values, 95), 1)
        figures[f"{name}_max_ms"] = round(max(values), 1)
    figures["loaded_over_idle_p95"] = round(figures["loaded_p95_ms"] / figures["idle_p95_ms"], 2)
    figures["goal_p95_ms"] = GOAL_P95_MS
    figures["meets_goal"] = max(figures["loaded_p95_ms"], figures["loaded_input_p95_ms"]) <= (
        GOAL_P95_MS
    )
    return figures


if __name__ == "__main__":
    main()
