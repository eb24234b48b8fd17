"""Boundary error against probes: the 1 mm raster, spokes and the active search.

    .venv/bin/python tests/benchmarks/bench_delineation.py [--scene FILE ...] [--files-only]
        [--quick [--smoke]] [--out DIR] [--jobs N]

A sweep (``delineate sweep``, ``app.experiments.sweep.run``) of the spec ``sweeps/delineation.toml``
(``delineation-quick.toml`` with ``--quick``, ``delineation-smoke.toml`` with
``--quick --smoke``), plus any scene files given with ``--scene``: for each scene, three
ways of finding one class's boundary inside a region of interest (ROI), scored against
the simulator's ground truth (``app.experiments.delineation``, which says exactly how):

* ``raster``: every point of a 1 mm grid inside the ROI (the paper's resolution). Its
  mean boundary error is the mark the others must reach.
* ``spokes``: the paper's method (1 mm steps, no margin) at several numbers of spokes.
* ``active``: ``analysis.active`` with its defaults and 12 initial probes; its error at
  budget B is that of the first B probes of one run with the largest budget. Full runs
  use seeds 0, 1 and 2 (raster and spokes seed 0); ``--quick`` seed 0.

A scene file given with ``--scene`` is scored on its last sample's material, in an ROI
of that sample's footprint bounding box grown by 4 mm (clipped to the stage travel).

Prints one JSON line per scene with each method's figures, the probes each needs to
reach the raster's mean error (per seed: the smallest evaluated count from which it
stays at or below it; the median over seeds), ``probe_ratio_raster_over_active``,
whether active beats spokes at each spokes probe count, and ``goal_met`` (ratio >= 10
and active better at every equal count). The sweep's folder (``--out``, default a new
temporary directory) holds the rows, the summary and one plot per scene
(``plots/SCENE-evidence.png``: error against probes and against scan time).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from app.experiments.delineation import reach  # noqa: E402
from app.experiments.sweep.run import run_sweep  # noqa: E402
from app.experiments.sweep.spec import parse_spec  # noqa: E402
from hardware.sim.fields import load_toml  # noqa: E402

SPECS = Path(__file__).resolve().parent / "sweeps"


def spec_table(quick: bool, smoke: bool, scene_files: list[str], files_only: bool) -> dict:
    """The benchmark's spec, with ``scene_files`` added (and the bundled scenes dropped
    with ``files_only``)."""
    name = "delineation-smoke" if smoke else "delineation-quick" if quick else "delineation"
    table = load_toml(SPECS / f"{name}.toml")
    scenes = [] if files_only else list(table.get("scene", []))
    scenes += [{"file": str(Path(p).resolve())} for p in scene_files]
    if not scenes:
        raise SystemExit("bench_delineation: no scene to run (--files-only needs --scene)")
    table["scene"] = scenes
    return table


def scene_figures(group: dict[str, Any], quick: bool, plot: Path) -> dict[str, Any]:
    """One scene's JSON line from the sweep's summary of it."""
    plans = {p["kind"]: p for p in group["plans"]}
    raster = group["raster"]
    spokes = plans.get("spokes", {"points": [], "reach_median": None})
    active = plans.get("active", {"points": [], "reach_median": None, "seeds": []})
    mark = raster["mean_mm"]
    spoke_rows = spokes["points"]
    active_rows = active["points"]
    by_count = {r["probes"]: r for r in active_rows}
    versus = [
        {
            "probes": s["probes"],
            "spokes_mean_mm": s["mean_mm"],
            "active_mean_mm": by_count[s["probes"]]["mean_mm"],
            "active_better": by_count[s["probes"]]["mean_mm"] < s["mean_mm"],
        }
        for s in spoke_rows
        if s["probes"] in by_count
    ]
    reach_active = active["reach_median"]
    ratio = raster["probes"] / reach_active if reach_active else None
    beats = bool(versus) and all(v["active_better"] for v in versus)
    return {
        "benchmark": "bench_delineation",
        "scene": group["scene"],
        "quick": quick,
        "class_name": group["class_name"],
        "roi_area_mm2": group["roi_area_mm2"],
        "true_boundary_mm": group["true_boundary_mm"],
        "raster": {
            k: raster[k]
            for k in ("probes", "mean_mm", "hausdorff_mm", "symmetric_difference_mm2", "scan_s")
        },
        "spokes": [
            {
                k: r[k]
                for k in (
                    "n_spokes",
                    "probes",
                    "mean_mm",
                    "hausdorff_mm",
                    "symmetric_difference_mm2",
                    "scan_s",
                )
            }
            for r in spoke_rows
        ],
        "active": active_rows,
        "active_seeds": active["seeds"],
        "probes_to_reach_raster": {"spokes": reach(spoke_rows, mark), "active": reach_active},
        "probes_to_reach_raster_by_seed": active.get("reach_by_seed", {}),
        "active_worst_seed": {
            "seed": active.get("worst_seed"),
            "probes": active.get("reach_worst"),
        },
        "probe_ratio_raster_over_active": round(ratio, 2) if ratio else None,
        "active_vs_spokes": versus,
        "active_beats_spokes_at_equal_probes": beats,
        "goal_met": bool(ratio is not None and ratio >= 10 and beats),
        "plot": str(plot),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--scene", action="append", default=[], help="a scene file (repeatable)")
    parser.add_argument("--quick", action="store_true", help="small ROIs, few densities")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="with --quick: tiny ROIs and a classifier trained on a third of the probes",
    )
    parser.add_argument("--out", type=Path, default=None, help="the sweep's folder")
    parser.add_argument("--jobs", type=int, default=2, help="Ray workers (tasks in parallel)")
    parser.add_argument(
        "--files-only", action="store_true", help="only the --scene files, not the bundled ones"
    )
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_delineation-"))
    spec = parse_spec(spec_table(args.quick, args.smoke, args.scene, args.files_only))
    wall = time.perf_counter()
    result = run_sweep(spec, out, workers=args.jobs, ray_temp_dir=None, stream=sys.stderr)
    if result.failed:
        raise SystemExit(f"bench_delineation: {result.failed} task(s) failed; see {result.table}")
    machine = {"cpu_count": os.cpu_count(), "python": platform.python_version()}
    for group, plot in zip(result.summary, result.plots):
        figures = scene_figures(group, args.quick, plot)
        figures.update(
            {
                "sweep_wall_s": round(time.perf_counter() - wall, 1),
                "ray_start_s": None if result.ray is None else round(result.ray.start_s, 2),
                "workers": args.jobs,
                "machine": machine,
            }
        )
        print(json.dumps(figures), flush=True)


if __name__ == "__main__":
    main()
