"""Wall and CPU time of ``delineate report``, full and ``--quick``, on this machine.

Runs the command as a user would (a fresh process each, its own output directory) and
prints one JSON line: ``full_s`` and ``quick_s`` (wall time), ``full_cpu_s`` and
``quick_cpu_s`` (user + system CPU of the process and its children), the probes each
simulated, and ``cpu_count``. The anchor is the issue's budget on a 2-core machine:
``goal_full_s`` 600 and ``goal_quick_s`` 120. With ``--quick`` only the quick report
runs. With ``--out DIR`` the reports are kept in ``DIR/quick`` (and ``DIR/full``), with
what each command printed (``delineate report --json``) in ``printed.json`` beside them.

    .venv/bin/python tests/benchmarks/bench_report.py [--quick] [--out DIR]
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

GOAL_FULL_S = 600.0
GOAL_QUICK_S = 120.0


def timed_report(out_dir: Path, quick: bool) -> tuple[float, float, int]:
    """(wall s, CPU s, simulated probes) of one ``delineate report`` run."""
    exe = str(Path(sys.executable).with_name("delineate"))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(
        [exe, "report", "--out", str(out_dir), "--json", *(["--quick"] if quick else [])],
        check=True,
        capture_output=True,
        text=True,
        timeout=3600,
    )
    wall = time.perf_counter() - start
    (out_dir / "printed.json").write_text(done.stdout)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    metrics = json.loads((out_dir / "metrics.json").read_text())
    probes = sum(row["n"] for row in metrics["stiffness"].values())
    probes += metrics["boundary_search"]["probes"] + metrics["tissue"]["probes"]
    return wall, cpu, int(probes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="time the quick report only")
    parser.add_argument("--out", type=Path, default=None, help="keep the reports here")
    args = parser.parse_args()
    figures: dict[str, object] = {"benchmark": "bench_report"}
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.out or Path(scratch)
        quick_s, quick_cpu, quick_probes = timed_report(Path(tmp) / "quick", True)
        figures.update(
            quick_s=round(quick_s, 1), quick_cpu_s=round(quick_cpu, 1), quick_probes=quick_probes
        )
        if not args.quick:
            full_s, full_cpu, full_probes = timed_report(Path(tmp) / "full", False)
            figures.update(
                full_s=round(full_s, 1), full_cpu_s=round(full_cpu, 1), full_probes=full_probes
            )
    figures.update(
        goal_quick_s=GOAL_QUICK_S,
        goal_full_s=GOAL_FULL_S,
        cpu_count=os.cpu_count(),
        machine=f"{platform.machine()} {platform.processor() or ''}".strip(),
    )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
