"""Simulated probes per wall second, headless.

Runs the paper's 10 x 10 raster at 1 mm on each of the four materials (400 probes)
and prints one JSON line. The anchor is the simulated clock of the same run: the
time the same rasters take on the real bench, so ``realtime_factor`` says how much
faster than the bench the simulator runs. Goal: ``probes_per_s`` >= 20 (a 100-probe
raster in <= 5 s).

    .venv/bin/python tests/benchmarks/bench_sim.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from hardware.sim.bench import SimBench
from hardware.sim.contact import calibrate

MATERIALS = ("pla15", "pla5", "tpu", "porcine")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="5 x 5 rasters instead of 10 x 10")
    args = parser.parse_args()
    n = 5 if args.quick else 10

    bench = SimBench("materials", seed=0)
    for name in MATERIALS:  # calibration is a one-off per material; not part of the rate
        calibrate(bench.scene.materials[name], z_steps_per_mm=bench.params.z.steps_per_mm)
    bench.home()
    per_material: dict[str, float] = {}
    total_probes = 0
    wall_start = time.perf_counter()
    sim_start = bench.clock.now()
    for name in MATERIALS:
        cx, cy = bench.scene.sample(name).center_xy_mm
        top = float(bench.truth.surface(np.array([[cx, cy]])).height_mm[0])
        start = time.perf_counter()
        offsets = (np.arange(n) - (n - 1) / 2) * 1.0
        for dx in offsets:
            for dy in offsets:
                bench.move_to(cx + dx, cy + dy, top + 3.0)
                bench.probe()
                bench.retract(top + 3.0)
        per_material[name] = round(n * n / (time.perf_counter() - start), 2)
        total_probes += n * n
    wall = time.perf_counter() - wall_start
    simulated = bench.clock.now() - sim_start
    print(
        json.dumps(
            {
                "benchmark": "bench_sim",
                "probes": total_probes,
                "probes_per_s": round(total_probes / wall, 2),
                "raster_100_wall_s": round(100 * wall / total_probes, 3),
                "simulated_s_per_probe": round(simulated / total_probes, 3),
                "realtime_factor": round(simulated / wall, 1),
                "probes_per_s_by_material": per_material,
                "goal_probes_per_s": 20,
                "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            }
        )
    )


if __name__ == "__main__":
    main()
