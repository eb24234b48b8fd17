"""One BLAS thread per process unless told otherwise: what every delineate process and
Ray task sets before its numerical work (app/bench/compute_threads.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import json, os, sys
import numpy, scipy.linalg  # both link OpenBLAS, loaded before the limit
from app.bench.compute_threads import limit_compute_threads
from threadpoolctl import threadpool_info
if sys.argv[1] == "cli":
    from app.cli import main
    try:
        main(["scenes"])
    except SystemExit:
        pass
else:
    limit_compute_threads()
blas = sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})
print(json.dumps({"blas": blas, "env": os.environ.get("OPENBLAS_NUM_THREADS")}))
"""


def _threads(mode: str, **env: str) -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS",
             "MKL_NUM_THREADS", "DELINEATE_COMPUTE_THREADS")}  # fmt: skip
    done = subprocess.run(
        [sys.executable, "-c", PROBE, mode],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**clean, **env},
        timeout=120,
        check=True,
    )
    return {**json.loads(done.stdout.strip().splitlines()[-1]), "stderr": done.stderr}


def test_a_process_gets_one_blas_thread_even_with_numpy_loaded_first():
    assert _threads("limit")["blas"] == [1]
    assert _threads("cli")["blas"] == [1]  # the delineate command does it itself
    assert _threads("cli")["env"] == "1"  # and its child processes inherit it


def test_the_number_can_be_set_and_a_users_own_setting_is_kept():
    assert _threads("limit", DELINEATE_COMPUTE_THREADS="2")["blas"] == [2]
    assert _threads("limit", OPENBLAS_NUM_THREADS="2")["env"] == "2"
    bad = _threads("limit", DELINEATE_COMPUTE_THREADS="lots")
    assert bad["blas"] == [1] and "is not a positive whole number" in bad["stderr"]
