"""Host overhead per probe of a scan, and a 100-probe simulated raster end to end.

``overhead_ms_median``: features (force + 12 MFCCs per microphone), classification by
the all-sensor SVM a simulated scan uses (``train_scene_model``, saved and loaded as a
model file is) and the durable session commits (trace, both audio channels, then the
prediction) per probe, as the worker does them. Motion is excluded. Goal: <= 20 ms. The
anchor in the same run is ``sim_probe_ms_median``, the simulator's own cost per probe;
``classify_ms_median`` is the classification's share. ``raster100_wall_s``:
``start_scan`` of a 10 x 10 raster at 1 mm with that model, headless, end to end.

    .venv/bin/python tests/benchmarks/bench_scan.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from analysis.features import audio_window, probe_features
from analysis.models import load, save
from analysis.planning import raster
from app.bench.build import Bench
from app.classifiers.scene_model import train_scene_model
from app.recording.jobs import JobSpec
from app.recording.scan import start_scan
from app.recording.session import Session
from hardware.sim.bench import SimBench


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 5 x 5 raster")
    args = parser.parse_args()
    n = 5 if args.quick else 10
    with tempfile.TemporaryDirectory() as tmp:
        bench = SimBench("materials", seed=0)
        bench.home()
        cx, cy = bench.scene.sample("pla5").center_xy_mm
        model_path = save(train_scene_model("materials", per_material=8), Path(tmp) / "m.skops")
        model = load(model_path)
        session = Session.create(Path(tmp) / "overhead", {})
        job = session.add_job("scan", {})
        model.predict_proba([probe_features(*_one(bench, cx, cy))])  # warm up; not counted
        overhead, sim, classify = [], [], []
        for i in range(n * n):
            start = time.perf_counter()
            trace, clip = _one(bench, cx - 4 + i % n, cy - 4 + i // n)
            middle = time.perf_counter()
            features = probe_features(trace, clip)
            probe_id = session.record_probe(job, i, trace, clip, features)
            before_classify = time.perf_counter()
            row = model.predict_proba([features])[0]
            probabilities = {c: float(p) for c, p in zip(model.classes, row)}
            after_classify = time.perf_counter()
            session.record_prediction(
                probe_id, probabilities, max(probabilities, key=probabilities.__getitem__)
            )
            end = time.perf_counter()
            sim.append((middle - start) * 1000)
            classify.append((after_classify - before_classify) * 1000)
            overhead.append((end - middle) * 1000)
        session.close()

        scan_bench = SimBench("materials", seed=1)
        plan = raster(scan_bench.scene.sample("tpu").center_xy_mm, n, n, 1.0)
        start = time.perf_counter()
        result = start_scan(
            Bench(scan_bench, scan_bench.audio, "sim", "materials"),
            plan,
            JobSpec(plan=plan.to_dict(), model=str(model_path)),
            Path(tmp) / "raster",
            {},
            progress=False,
        )
        wall = time.perf_counter() - start
    print(
        json.dumps(
            {
                "benchmark": "bench_scan",
                "probes": n * n,
                "overhead_ms_median": round(statistics.median(overhead), 2),
                "overhead_ms_p90": round(sorted(overhead)[int(0.9 * len(overhead))], 2),
                "classify_ms_median": round(statistics.median(classify), 2),
                "sim_probe_ms_median": round(statistics.median(sim), 2),
                f"raster{n * n}_wall_s": round(wall, 2),
                "raster_exit_status": result.state,
                "goal_overhead_ms": 20,
            }
        )
    )


def _one(bench: SimBench, x: float, y: float):
    bench.move_to(x, y, 13.0)
    trace = bench.probe()
    bench.retract(13.0)
    t0, t1 = audio_window(trace)
    clip = bench.audio.clip(min(t0, float(trace.time_s[0])), max(t1, float(trace.time_s[-1])))
    return trace, clip


if __name__ == "__main__":
    main()
