"""The sweep on Ray: one worker against two, Ray's start-up, and a two-node cluster.

    .venv/bin/python tests/benchmarks/bench_sweep.py [--quick] [--no-cluster] [--seeds N]

One spec (``concentric``, a 12 x 12 mm ROI across the TPU disc's edge; the 1 mm raster
and the active search at 60 probes, at ``--seeds`` seeds: 16 tasks by default, each a
few seconds of probing) is swept three times with ``delineate sweep``, each into a
folder of its own:

* ``one_worker``: a local Ray with one CPU (the anchor);
* ``two_workers``: a local Ray with two CPUs;
* ``cluster`` (unless ``--no-cluster``, and only where ``unshare`` can make a network
  namespace): ``ray start --head`` and a second ``ray start --address`` node, one CPU
  each, inside a network and PID namespace of its own (only its loopback), then
  ``sweep --address``.

The classifier is trained (and cached) once before the timed runs, so each run's wall
time is Ray's start-up plus the tasks. A second anchor, ``plain_processes``, is this
machine's own ceiling for the work: the spec's first two tasks run one after the other
in one process, then at once in two plain processes (no Ray), and the ratio of the two
times; and the same for a pure-Python loop, which is not limited by the floating-point
units or memory the cores may share. Prints one JSON line: each run's wall time, Ray's
start-up (s, to a usable instance), the tasks' phase (wall minus start-up), the speed-up
of two workers over one (on the wall time, and on the tasks' phase), whether every run's
result columns equal the anchor's, and ``meets_goal`` (speed-up >= 1.8 on the wall time,
identical rows). ``--quick``: 8 tasks of a few probes, for the test suite.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from app.experiments.delineation import run_task  # noqa: E402
from app.experiments.sweep.table import read_rows, results_only  # noqa: E402

DELINEATE = [sys.executable, "-m", "app.cli"]
GOAL_SPEEDUP = 1.8


def spec_text(seeds: int, quick: bool) -> str:
    roi = "[[108, 94], [120, 94], [120, 106], [108, 106]]"
    raster_step, budget, training = (3.0, 12, "[4, 4]") if quick else (1.0, 60, "[12, 36]")
    return textwrap.dedent(
        f"""\
        seeds = {list(range(seeds))}
        training = {training}

        [[scene]]
        name = "concentric"
        class = "tpu"
        roi = {roi}

        [[plan]]
        kind = "raster"
        params = {{ step_mm = {raster_step} }}

        [[plan]]
        kind = "active"
        budgets = [{budget}]
        params = {{ initial_probes = 12 }}
        """
    )


def warm_model_cache(spec: Path) -> None:
    """Train the spec's classifier into this user's model cache (not timed)."""
    from app.experiments.sweep.run import train_classifier
    from app.experiments.sweep.spec import load_spec

    train_classifier(load_spec(spec).tasks()[0])


def _timed_task(index: int) -> float:
    task, model = _PLAIN[index], _PLAIN_MODEL[0]
    started = time.perf_counter()
    run_task(task, model)
    return time.perf_counter() - started


def _python_loop(n: int) -> int:
    total = 0
    for i in range(n):
        total += i * i
    return total


_PLAIN: list = []
_PLAIN_MODEL: list = []


def plain_processes(spec: Path) -> dict:
    """The first two tasks one after the other, then in two processes at once (s), and
    a pure-Python loop likewise: how much faster two cores do this machine's work."""
    from app.bench.compute_threads import limit_compute_threads
    from app.experiments.sweep.run import train_classifier
    from app.experiments.sweep.spec import load_spec

    limit_compute_threads()  # as the Ray workers and every delineate process (forked below)
    _PLAIN[:] = load_spec(spec).tasks()[:2]
    _PLAIN_MODEL[:] = [train_classifier(_PLAIN[0])]
    context = multiprocessing.get_context("fork")
    _timed_task(0)  # warm: imports, kernels
    started = time.perf_counter()
    _timed_task(0), _timed_task(1)
    one = time.perf_counter() - started
    with context.Pool(2) as pool:
        started = time.perf_counter()
        pool.map(_timed_task, [0, 1])
        two = time.perf_counter() - started
        loop = 15_000_000
        started = time.perf_counter()
        pool.map(_python_loop, [loop, loop])
        loop_two = time.perf_counter() - started
    started = time.perf_counter()
    _python_loop(loop), _python_loop(loop)
    loop_one = time.perf_counter() - started
    return {
        "tasks_one_after_the_other_s": round(one, 2),
        "tasks_in_two_processes_s": round(two, 2),
        "speedup_tasks": round(one / two, 2),
        "speedup_python_loop": round(loop_one / loop_two, 2),
    }


def run(spec: Path, out: Path, *args: str, prefix: list[str] | None = None) -> dict:
    """One ``delineate sweep`` into ``out``; its summary.json plus the rows."""
    done = subprocess.run(
        [*(prefix or []), *DELINEATE, "sweep", str(spec), "--out", str(out), *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=3600,
    )
    if done.returncode != 0:
        raise SystemExit(
            f"bench_sweep: the sweep failed ({done.returncode}):\n{done.stderr[-3000:]}"
        )
    summary = json.loads((out / "summary.json").read_text())
    rows = read_rows(out / "rows.parquet")
    return {
        "wall_s": summary["wall_s"],
        "ray_start_s": summary["ray_start_s"],
        "tasks_s": round(summary["wall_s"] - summary["ray_start_s"], 1),
        "nodes": summary["ray_nodes"],
        "task_nodes": len({r["node"] for r in rows}),
        "_rows": results_only(rows),
    }


def cluster_run(spec: Path, out: Path, temp: Path) -> dict | None:
    """The sweep on a two-node cluster in a namespace of its own; None where none can
    be made (no unshare, or no permission)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return None
    ray = Path(sys.executable).with_name("ray")
    script = temp / "cluster.sh"
    script.write_text(
        textwrap.dedent(
            f"""\
            set -e
            ip link set lo up
            {ray} start --head --port=6390 --num-cpus=1 --temp-dir={temp}/ray \\
                --include-dashboard=false --disable-usage-stats > {temp}/head.log 2>&1
            {ray} start --address=127.0.0.1:6390 --num-cpus=1 --disable-usage-stats \\
                > {temp}/node.log 2>&1
            set +e
            {" ".join(DELINEATE)} sweep {spec} --out {out} --address 127.0.0.1:6390 > /dev/null
            code=$?
            {ray} stop --force > /dev/null 2>&1
            exit $code
            """
        )
    )
    base = ["unshare", "--net", "--pid", "--fork", "--mount-proc"]
    prefix = base if os.geteuid() == 0 else [base[0], "--map-root-user", *base[1:]]
    done = subprocess.run(
        [*prefix, "bash", str(script)], capture_output=True, text=True, cwd=ROOT, timeout=3600
    )
    if done.returncode != 0:
        if "Operation not permitted" in done.stderr:
            return None
        raise SystemExit(f"bench_sweep: the cluster run failed:\n{done.stderr[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    rows = read_rows(out / "rows.parquet")
    return {
        "wall_s": summary["wall_s"],
        "connect_s": summary["ray_start_s"],
        "nodes": summary["ray_nodes"],
        "task_nodes": len({r["node"] for r in rows}),
        "_rows": results_only(rows),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="8 small tasks (the test suite's)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds (tasks = 2 x seeds)")
    parser.add_argument("--no-cluster", action="store_true", help="skip the two-node run")
    args = parser.parse_args()
    seeds = args.seeds or (4 if args.quick else 8)
    work = Path(tempfile.mkdtemp(prefix="bench_sweep-", dir="/tmp"))
    try:
        spec = work / "spec.toml"
        spec.write_text(spec_text(seeds, args.quick))
        warm_model_cache(spec)
        ceiling = plain_processes(spec)
        one = run(spec, work / "one", "--workers", "1", "--ray-temp-dir", str(work / "r1"))
        two = run(spec, work / "two", "--workers", "2", "--ray-temp-dir", str(work / "r2"))
        cluster = None if args.no_cluster else cluster_run(spec, work / "cluster", work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    speedup = one["wall_s"] / two["wall_s"]
    identical = two["_rows"] == one["_rows"] and (
        cluster is None or cluster["_rows"] == one["_rows"]
    )
    figures = {
        "benchmark": "bench_sweep",
        "quick": args.quick,
        "tasks": 2 * seeds,
        "rows": len(one["_rows"]),
        "one_worker": {k: v for k, v in one.items() if not k.startswith("_")},
        "two_workers": {k: v for k, v in two.items() if not k.startswith("_")},
        "speedup_two_over_one": round(speedup, 2),
        "speedup_tasks_phase": round(one["tasks_s"] / two["tasks_s"], 2),
        "plain_processes": ceiling,
        "cluster": None
        if cluster is None
        else {k: v for k, v in cluster.items() if not k.startswith("_")},
        "rows_identical": identical,
        "goal_speedup": GOAL_SPEEDUP,
        "meets_goal": bool(speedup >= GOAL_SPEEDUP and identical),
        "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version()},
    }
    print(json.dumps(figures), flush=True)


if __name__ == "__main__":
    main()
