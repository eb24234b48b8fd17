"""The scan's time estimate against the scans it predicts, on the simulated bench.

For each case, the estimate is what the console's preview and ``delineate scan`` print
(``app.recording.scan.motion_model_of`` of the bench with the job's probe settings, then
``Plan.estimated_duration_s``), made just before the job is queued:

* ``bench_pred_s`` / ``bench_actual_s``: the bench's own time (``MotionModel.
  bench_duration_s``) against the simulated time its devices let pass
  (``SimClock.advanced_s``), the figure a loaded machine cannot move;
* ``wall_pred_s`` / ``wall_actual_s`` (real time only): the estimate in wall seconds
  (the bench's time over the clock's speed, plus ``host_s`` per probe) against the
  wall time from queueing the job to its final state; ``host_s_measured`` is what the
  host really added per probe, ``(wall_actual_s - bench_actual_s / speed) / probes``;
* ``old_pred_s``: the estimate before (3.7 s per probe plus the X/Y moves, no speed).

Cases: headless, spokes over the tiers of ``concentric`` and 3 x 3 rasters on each
material of ``materials``; in real time (``--quick``: only at 10x, a 2 x 2 raster), a
3 x 3 raster on TPU at 1x and at 10x, once through the console (``open_console`` with
its live feed at 15 fps, the job queued by ``Controller.run_scan``) and once through
``start_scan`` (what ``delineate scan`` runs), and 77 spokes on porcine muscle through
the console at 10x. Prints one JSON line.

    .venv/bin/python tests/benchmarks/bench_eta.py [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from analysis.planning import MotionModel, Plan, raster, spokes
from app.bench.build import build_bench
from app.bench.config import SimBenchConfig
from app.recording.bus import EventBus, JobStateChanged
from app.recording.jobs import Job, JobSpec, SessionWriter, Worker
from app.recording.scan import motion_model_of, start_scan
from app.recording.session import Session
from hardware.interfaces import ProbeSettings
from hardware.sim.bench import SimBench

FINAL = ("completed", "failed", "cancelled")


def _figures(
    plan: Plan, model: MotionModel, bench_actual: float, wall_actual: float | None, state: str
) -> dict[str, Any]:
    bench_pred = model.bench_duration_s(plan.targets)
    row: dict[str, Any] = {
        "probes": plan.probe_count,
        "state": state,
        "bench_pred_s": round(bench_pred, 1),
        "bench_actual_s": round(bench_actual, 1),
        "bench_error": round((bench_pred - bench_actual) / bench_actual, 4),
        "old_pred_s": round(plan.estimated_duration_s(MotionModel()), 1),
    }
    if wall_actual is not None:
        wall_pred = plan.estimated_duration_s(model)
        row.update(
            speed=model.speed,
            wall_pred_s=round(wall_pred, 2),
            wall_actual_s=round(wall_actual, 2),
            wall_error=round((wall_pred - wall_actual) / wall_actual, 4),
            host_s_measured=round((wall_actual - bench_actual / model.speed) / plan.probe_count, 3),
        )
    return row


def headless(scene: str, plan: Plan, tmp: Path, name: str) -> dict[str, Any]:
    """A job run by a worker on a headless simulated bench, parking after it."""
    config = SimBenchConfig(scene=scene)
    bench = build_bench(config)
    sim = bench.motion
    assert isinstance(sim, SimBench)
    probe = ProbeSettings()
    model = motion_model_of(bench, probe)
    session = Session.create(tmp / name, {})
    spec = JobSpec(plan=plan.to_dict(), probe=probe)
    job_id = session.add_job("scan", spec.to_dict())
    bus = EventBus()
    writer = SessionWriter(session, bus)
    worker = Worker(sim, sim.audio, bus, park_xy_mm=bench.park_position())
    started = sim.clock.advanced_s
    state = worker.submit(Job(id=job_id, spec=spec)).wait(1800).value
    worker.shutdown()
    writer.close()
    session.close()
    return _figures(plan, model, sim.clock.advanced_s - started, None, state)


def via_console(
    speed: float, n: int, tmp: Path, sample: str = "tpu", kind: str = "raster"
) -> dict[str, Any]:
    """The console's preview against the job it queues, the live feed running: an n x n
    raster at 2 mm on ``sample`` or 8 spokes every 2 mm in a 30 mm square on it."""
    from app.console.app import open_console
    from hardware.sim.scene import load_scene

    bench = build_bench(SimBenchConfig(scene="materials", realtime=True, speed=speed))
    sim = bench.motion
    assert isinstance(sim, SimBench)
    bench.stage_from_camera = getattr(bench.camera, "stage_from_camera", None)  # as serve does
    folder = tmp / f"console-{speed:g}x-{sample}-{kind}"
    app = open_console(bench, load_scene("materials"), folder, port=0)
    try:
        x, y = sim.scene.sample(sample).center_xy_mm
        if kind == "raster":
            plan = raster((x, y), n, n, 2.0)
        else:
            square = [(x - 15, y - 15), (x + 15, y - 15), (x + 15, y + 15), (x - 15, y + 15)]
            plan = spokes(square, 8, 2.0, 2.0)
        probe = ProbeSettings()
        model = app.controller.model_for(probe)
        ended = threading.Event()
        app.bus.subscribe(
            lambda e: e.state in FINAL and ended.set(), kinds=(JobStateChanged,), priority=-1
        )
        bench_start, wall_start = sim.clock.advanced_s, time.monotonic()
        job_id = app.controller.run_scan(plan, probe)
        if not ended.wait(1800):
            raise TimeoutError("the console's scan did not end")
        wall = time.monotonic() - wall_start
        row = _figures(
            plan, model, sim.clock.advanced_s - bench_start, wall, app.state.jobs[job_id].state
        )
        row["live_frames"] = app.feed.frames if app.feed is not None else 0
        return row
    finally:
        app.close()
        bench.close()


def via_start_scan(speed: float, n: int, tmp: Path) -> dict[str, Any]:
    """``start_scan`` (the CLI's path) in real time, its estimate printed just before."""
    bench = build_bench(SimBenchConfig(scene="materials", realtime=True, speed=speed))
    sim = bench.motion
    assert isinstance(sim, SimBench)
    plan = raster(sim.scene.sample("tpu").center_xy_mm, n, n, 2.0)
    probe = ProbeSettings()
    model = motion_model_of(bench, probe)
    spec = JobSpec(plan=plan.to_dict(), probe=probe)
    bench_start, wall_start = sim.clock.advanced_s, time.monotonic()
    result = start_scan(bench, plan, spec, tmp / f"scan-{speed:g}x", {}, progress=False)
    wall = time.monotonic() - wall_start
    bench.close()
    return _figures(plan, model, sim.clock.advanced_s - bench_start, wall, result.state)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two small cases")
    args = parser.parse_args()
    roi = [(60.0, 60.0), (140.0, 60.0), (140.0, 140.0), (60.0, 140.0)]
    figures: dict[str, Any] = {"benchmark": "bench_eta"}
    # viser prints its banner on stdout: keep stdout for the one JSON line
    with tempfile.TemporaryDirectory() as folder, contextlib.redirect_stdout(sys.stderr):
        tmp = Path(folder)
        if args.quick:
            name = "headless_concentric_spokes"
            figures[name] = headless("concentric", spokes(roi, 4, 12.0, 6.0), tmp, name)
            figures["console_10x"] = via_console(10.0, 2, tmp)
        else:
            name = "headless_concentric_spokes"
            figures[name] = headless("concentric", spokes(roi, 8, 6.0, 5.0), tmp, name)
            for sample in ("pla15", "pla5", "tpu", "porcine"):
                centre = SimBench("materials").scene.sample(sample).center_xy_mm
                name = f"headless_{sample}_raster"
                figures[name] = headless("materials", raster(centre, 3, 3, 2.0), tmp, name)
            figures["console_10x_porcine_spokes"] = via_console(10.0, 0, tmp, "porcine", "spokes")
            for speed in (10.0, 1.0):
                figures[f"console_{speed:g}x"] = via_console(speed, 3, tmp)
                figures[f"start_scan_{speed:g}x"] = via_start_scan(speed, 3, tmp)
    errors = [abs(v["bench_error"]) for v in figures.values() if isinstance(v, dict)]
    walls = [
        abs(v["wall_error"]) for v in figures.values() if isinstance(v, dict) and "wall_error" in v
    ]
    figures["max_abs_bench_error"] = round(max(errors), 4)
    figures["max_abs_wall_error"] = round(max(walls), 4)
    figures["goal_abs_error"] = 0.15
    figures["machine"] = f"{platform.machine()} {platform.processor() or ''}".strip()
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
