"""Review of a large session: time to open it and to jump to an arbitrary probe.

A 1000-probe session is written first (a 40 x 25 raster at 1 mm over a two-material
boundary: each probe with a 1000-sample force trace, 0.25 s of two-channel audio, its
features and a classification; one keyframe). Then, timed:

* ``open_s``: the first view, what a reviewer waits for after picking the session:
  open the timeline (event log and jobs only), rebuild the scan at its end, and
  compute the probability map and boundary that the view draws;
* ``jump_ms_median`` / ``jump_ms_p90``: moving the slider to a random probe: rebuild
  the scan at that probe and compute its map (40 jumps).

The anchors are the goals (first view < 2 s, a jump < 200 ms). Prints one JSON line.

    .venv/bin/python tests/benchmarks/bench_review.py [--quick] [--probes N]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from analysis.planning import raster
from app.recording.replay import SessionTimeline
from app.recording.session import Session
from hardware.interfaces import AudioClip, ProbeSettings, ProbeTrace, StopReason


def _trace(x: float, y: float, stiffness: float, rng: np.random.Generator) -> ProbeTrace:
    n = 1000
    z = np.linspace(12.0, 9.0, n)
    force = np.clip((11.0 - z) * stiffness, 0, None) + rng.normal(0, 0.01, n)
    contact = int(np.argmax(force > 0.05))
    return ProbeTrace(
        x_mm=x,
        y_mm=y,
        time_s=np.linspace(0.0, 2.0, n),
        tool_z_mm=z,
        force_n=force,
        adc_counts=np.round(force / 0.0098).astype(np.int32),
        contact_index=contact,
        stop_index=n - 1,
        stop_reason=StopReason.THRESHOLD,
        settings=ProbeSettings(),
    )


def write_session(directory: Path, probes: int, seed: int = 0) -> None:
    """A session of ``probes`` classified probes over a straight boundary at x = 100 mm."""
    rng = np.random.default_rng(seed)
    columns = 40
    rows = int(np.ceil(probes / columns))
    plan = raster((100.0, 100.0), n=columns, m=rows, step_mm=1.0)
    session = Session.create(directory, {"bench": "sim", "scene": None})
    try:
        job = session.add_job("scan", {"kind": "scan", "plan": plan.to_dict()})
        session.set_job_state(job, "running")
        from hardware.sim.camera import SimCamera
        from hardware.sim.scene import load_scene

        camera = SimCamera(load_scene("concentric"), seed=seed)
        session.record_keyframe(job, camera.read_latest(), camera.stage_from_camera)
        audio = (rng.normal(0, 0.05, (12000, 2))).astype(np.float32)
        for index, (x, y) in enumerate(plan.targets[:probes]):
            soft = x < 100.0 + 3.0 * np.sin(y / 5.0)
            trace = _trace(float(x), float(y), 0.5 if soft else 8.0, rng)
            clip = AudioClip(audio, 48000.0, 0.0)
            features = {"stiffness_n_per_mm": 0.5 if soft else 8.0, "indentation_mm": 2.0}
            probe_id = session.record_probe(job, index, trace, clip, features)
            p = float(np.clip(rng.normal(0.9 if soft else 0.1, 0.05), 0, 1))
            session.record_prediction(
                probe_id, {"tpu": p, "pla": 1 - p}, "tpu" if p > 0.5 else "pla"
            )
        session.set_job_state(job, "completed")
    finally:
        session.close()


def first_view_s(directory: Path) -> tuple[float, SessionTimeline]:
    started = time.perf_counter()
    timeline = SessionTimeline(directory)
    moment = timeline.moment(timeline.event_count)
    pmap = moment.state.probability_map("tpu")
    assert pmap is not None and pmap.boundary_mm
    return time.perf_counter() - started, timeline


def jump_ms(timeline: SessionTimeline, jumps: int, seed: int = 1) -> list[float]:
    rng = np.random.default_rng(seed)
    out = []
    for k in rng.integers(1, timeline.probe_count + 1, size=jumps):
        started = time.perf_counter()
        moment = timeline.moment(timeline.position_of_probe(int(k)))
        moment.state.probability_map("tpu")
        out.append((time.perf_counter() - started) * 1e3)
        assert moment.probes == int(k)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="200 probes, 10 jumps")
    parser.add_argument("--probes", type=int, default=None)
    args = parser.parse_args()
    probes = args.probes or (200 if args.quick else 1000)
    jumps = 10 if args.quick else 40
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp) / "big"
        started = time.perf_counter()
        write_session(directory, probes)
        write_s = time.perf_counter() - started
        size_mb = sum(f.stat().st_size for f in directory.iterdir()) / 1e6
        open_s, timeline = first_view_s(directory)
        try:
            jumps_ms = jump_ms(timeline, jumps)
        finally:
            timeline.close()
    figures = {
        "benchmark": "bench_review",
        "probes": probes,
        "session_mb": round(size_mb, 1),
        "write_s": round(write_s, 2),
        "open_s": round(open_s, 3),
        "jump_ms_median": round(float(np.median(jumps_ms)), 1),
        "jump_ms_p90": round(float(np.percentile(jumps_ms, 90)), 1),
        "jump_ms_max": round(float(np.max(jumps_ms)), 1),
        "goal_open_s": 2.0,
        "goal_jump_ms": 200.0,
        "meets_goal": bool(open_s < 2.0 and np.percentile(jumps_ms, 90) < 200.0),
        "quick": args.quick,
        "machine": {"platform": platform.platform(), "cpu_count": __import__("os").cpu_count()},
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
