"""Exporting a 1000-probe session to MCAP, against the time the session took to record.

A session is recorded first on the simulated bench: a 40 x 25 raster at 1 mm across the
edge of the concentric stack's TPU disc, classified by the scene's cached SVM, with the
camera's keyframe (each probe with its ~1.3 s force trace and both microphones). Then
``delineate export SESSION --to mcap`` runs as a user runs it (its own process, imports
included).

Figures: ``recording_bench_s``, the anchor: the session's length on the bench's own
clock, first sample to last (what a real bench takes for it; the simulator ran faster,
``recording_wall_s``); ``export_s``, the command's wall time; ``speedup``, the first over
the second (goal ≥ 100); the file's size beside the session's on disk; the export
process's peak RSS; messages per topic.

    .venv/bin/python tests/benchmarks/bench_export.py [--quick] [--probes N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
GOAL_SPEEDUP = 100.0


def record(directory: Path, probes: int, model: Path) -> float:
    """Record the raster session into ``directory``, classified by ``model``; its wall
    time, s."""
    from analysis.planning import raster
    from app.bench.build import build_bench
    from app.bench.config import SimBenchConfig
    from app.recording.jobs import JobSpec
    from app.recording.scan import start_scan

    columns = 40
    rows = max(1, -(-probes // columns))
    plan = raster((114.0, 100.0), n=min(columns, probes), m=rows, step_mm=1.0)
    bench = build_bench(SimBenchConfig(scene="concentric"))
    bench.stage_from_camera = bench.camera.stage_from_camera  # type: ignore[attr-defined]
    spec = JobSpec(plan=plan.to_dict(), model=str(model))
    started = time.perf_counter()
    try:
        result = start_scan(
            bench, plan, spec, directory, {"bench": "sim", "scene": "concentric"}, progress=True
        )
    finally:
        bench.close()
    if result.state != "completed":
        raise SystemExit(f"the recording ended {result.state}")
    return time.perf_counter() - started


def scene_model(scratch: Path) -> Path:
    """The concentric scene's classifier as ``serve`` uses it (cached, else trained)."""
    from analysis.models import save
    from app.classifiers.model_cache import cached_scene_model

    cached = cached_scene_model("concentric")
    if cached.path is not None:
        return cached.path
    path = scratch / "concentric-svm.skops"
    save(cached.model, path)
    return path


def bench_span_s(directory: Path) -> tuple[int, float]:
    """The session's probes and its length on the bench clock (first to last sample), s."""
    from app.recording.session import SessionReader

    reader = SessionReader(directory)
    try:
        probes = reader.probes()
        first = reader.trace(probes[0]["id"]).time_s[0]
        last = reader.trace(probes[-1]["id"]).time_s[-1]
    finally:
        reader.close()
    return len(probes), float(last - first)


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="100 probes")
    parser.add_argument("--probes", type=int, default=None)
    parser.add_argument("--model", type=Path, default=None, help="the classifier (.skops)")
    args = parser.parse_args()
    probes = args.probes or (100 if args.quick else 1000)
    with tempfile.TemporaryDirectory(prefix="bench-export-") as scratch:
        session = Path(scratch) / "session"
        wall = record(session, probes, args.model or scene_model(Path(scratch)))
        recorded, span = bench_span_s(session)
        out = Path(scratch) / "out"
        started = time.perf_counter()
        exe = str(Path(sys.executable).with_name("delineate"))
        done = subprocess.run(
            [exe, "export", str(session), "--to", "mcap", "--out", str(out)],
            capture_output=True,
            text=True,
            cwd=ROOT,
        )
        export_s = time.perf_counter() - started
        if done.returncode != 0:
            raise SystemExit(done.stderr)
        mcap = out / "session.mcap"
        from mcap.reader import make_reader

        with mcap.open("rb") as handle:
            summary = make_reader(handle).get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {
            summary.channels[c].topic: n
            for c, n in summary.statistics.channel_message_counts.items()
        }
        figures = {
            "benchmark": "bench_export",
            "probes": recorded,
            "recording_bench_s": round(span, 1),
            "recording_wall_s": round(wall, 1),
            "export_s": round(export_s, 2),
            "speedup": round(span / export_s, 1),
            "goal_speedup": GOAL_SPEEDUP,
            "meets_goal": span / export_s >= GOAL_SPEEDUP,
            "mcap_bytes": _size(mcap),
            "session_bytes": _size(session),
            "export_peak_rss_mb": round(
                resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024 / 1e6, 1
            ),
            "messages": dict(sorted(counts.items())),
            "quick": args.quick,
            "machine": {
                "platform": platform.platform(),
                "processor": platform.processor() or platform.machine(),
                "cpu_count": os.cpu_count(),
                "python": platform.python_version(),
            },
        }
    print(json.dumps(figures), flush=True)


if __name__ == "__main__":
    main()
