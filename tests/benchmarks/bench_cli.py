"""Start-up of the ``delineate`` command: wall time of ``delineate --help`` and
``delineate scenes``, each a fresh process of the installed entry point, against the
anchor ``python -c pass`` (the interpreter's own start) in the same run; median of N
runs (5, ``--quick`` 2). Goal: under 1 s each. ``import_app_cli_s`` is
``python -c "import app.cli"``, what every command pays before it parses its arguments.

``--serve`` adds ``delineate serve`` on the simulated bench (``--scene``, default
``materials``): seconds from launch to the printed URL with an empty classifier cache
(``serve_cold_s``, the one training) and then with the cached classifier
(``serve_warm_s``, median of N), in temporary XDG folders. Prints one JSON line.

    .venv/bin/python tests/benchmarks/bench_cli.py [--quick] [--runs N] [--serve]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DELINEATE = Path(sys.executable).with_name("delineate")
GOAL_S = 1.0


def wall_s(command: list[str], env: dict[str, str] | None = None) -> float:
    """Seconds from starting ``command`` to its exit (it must succeed)."""
    started = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True, cwd=ROOT, env=env, timeout=120)
    return time.perf_counter() - started


def median_s(command: list[str], runs: int, env: dict[str, str] | None = None) -> float:
    return statistics.median(wall_s(command, env) for _ in range(runs))


def serve_to_url_s(scene: str, env: dict[str, str]) -> tuple[float, list[str]]:
    """Seconds from launching ``delineate serve`` to its URL line, and what it printed
    before; then it is stopped with SIGTERM."""
    started = time.perf_counter()
    process = subprocess.Popen(
        [str(DELINEATE), "serve", "--scene", scene, "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
        env=env,
    )
    assert process.stdout is not None
    before: list[str] = []
    try:
        for line in process.stdout:
            if line.startswith("delineate console: http://"):
                return time.perf_counter() - started, before
            before.append(line.rstrip())
        raise RuntimeError(f"serve printed no URL (exit code {process.wait()}): {before[-5:]}")
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def serve_figures(scene: str, runs: int) -> dict[str, object]:
    with tempfile.TemporaryDirectory(prefix="bench-cli-") as tmp:
        homes = ("CACHE", "DATA", "CONFIG")  # an empty cache; no user's sessions or keys
        env = {**os.environ, **{f"XDG_{h}_HOME": str(Path(tmp) / h.lower()) for h in homes}}
        cold_s, cold_out = serve_to_url_s(scene, env)
        warm = [serve_to_url_s(scene, env) for _ in range(runs)]
    trained = any(line.startswith("training a classifier") for line in cold_out)
    cached = all(any("using the cached classifier" in line for line in out) for _, out in warm)
    return {
        "serve_scene": scene,
        "serve_cold_s": round(cold_s, 2),
        "serve_warm_s": round(statistics.median(s for s, _ in warm), 2),
        "serve_cold_trained": trained,
        "serve_warm_used_cache": cached,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 runs of each")
    parser.add_argument("--runs", type=int, default=None, help="runs of each (default 5)")
    parser.add_argument("--serve", action="store_true", help="also time serve, cold and warm")
    parser.add_argument("--scene", default="materials", help="the scene --serve starts on")
    args = parser.parse_args()
    runs = args.runs or (2 if args.quick else 5)
    python = sys.executable
    anchor_s = median_s([python, "-c", "pass"], runs)
    import_s = median_s([python, "-c", "import app.cli"], runs)
    help_s = median_s([str(DELINEATE), "--help"], runs)
    scenes_s = median_s([str(DELINEATE), "scenes"], runs)
    figures: dict[str, object] = {
        "benchmark": "bench_cli",
        "runs": runs,
        "anchor_python_pass_s": round(anchor_s, 3),
        "import_app_cli_s": round(import_s, 3),
        "help_s": round(help_s, 3),
        "scenes_s": round(scenes_s, 3),
        "help_over_anchor": round(help_s / anchor_s, 1),
        "scenes_over_anchor": round(scenes_s / anchor_s, 1),
        "goal_s": GOAL_S,
        "meets_goal": bool(help_s < GOAL_S and scenes_s < GOAL_S),
        "quick": args.quick,
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
        },
    }
    if args.serve:
        figures.update(serve_figures(args.scene, runs))
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
