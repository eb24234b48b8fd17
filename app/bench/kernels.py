"""Compile ahead of time the numba kernels the product runs, into numba's on-disk cache.

Numba compiles a kernel the first time it is called and, with ``cache=True``, keeps the
machine code on disk (in ``NUMBA_CACHE_DIR``, or beside each module's source). Cold, the
first probe's MFCCs (librosa's kernels) take about 20 s of a core and the first
deprojected frame (``analysis.geometry``) a few more; from a warm cache both load in
under 2 s. ``tools/dev setup`` runs this module once per environment so that no probe,
console or test pays that on first use.

    python -m app.bench.kernels     # prints what it compiled and how long it took
"""

from __future__ import annotations

import os
import time

import numpy as np

from analysis.features import mfcc_means
from analysis.geometry import CloudProjector
from hardware.interfaces import CameraIntrinsics

AUDIO_RATE_HZ = 48_000.0
"""The rate the kernels are compiled for (numba's compiled code does not depend on it,
only on the argument types: float32 audio, float32 depth)."""


def compile_kernels() -> dict[str, float]:
    """Run every numba-compiled path once, with the argument types the product uses;
    returns the wall seconds each took (s; cold: compiling, warm: loading)."""
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    rng = np.random.default_rng(0)
    mfcc_means(rng.standard_normal(int(AUDIO_RATE_HZ // 4)).astype(np.float32), AUDIO_RATE_HZ)
    seconds["mfcc"] = time.perf_counter() - start

    start = time.perf_counter()
    intrinsics = CameraIntrinsics(width=8, height=6, fx=6.0, fy=6.0, ppx=4.0, ppy=3.0)
    projector = CloudProjector(intrinsics, np.eye(4))
    depth = np.full((6, 8), 300.0, dtype=np.float32)
    projector.points(depth, np.zeros((6, 8, 3), dtype=np.uint8))
    seconds["deprojection"] = time.perf_counter() - start
    return seconds


def main() -> None:
    seconds = compile_kernels()
    parts = ", ".join(f"{name} {s:.1f} s" for name, s in seconds.items())
    where = os.environ.get("NUMBA_CACHE_DIR") or "their modules' folders"
    print(f"numba kernels ready in {where}: {parts}")


if __name__ == "__main__":
    main()
