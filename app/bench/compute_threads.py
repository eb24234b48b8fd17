"""How many threads numpy's and scipy's BLAS may use in each of delineate's processes.

The product's numerical work is many small BLAS calls (a probe's features, a classifier
over a few hundred rows, a 3 × 3 fit). OpenBLAS starts one thread per core for each
library that links it, and on such calls the extra threads spin: measured on the 2-core
machine of docs/BENCHMARKS.md, ``delineate report --quick`` took 59.1 s wall and 96.8 s
of CPU with OpenBLAS's default of 2 threads, and 61.2 s wall and 59.3 s of CPU with 1. Two
such processes at once (the test suite's two workers, a sweep's plain-process anchor, a
console beside a report) then put four busy threads on two cores. One thread per process
is therefore the default; ``DELINEATE_COMPUTE_THREADS=N`` sets another for every
variable below, and without it a variable the user set is left as it is.

``limit_compute_threads()`` is called first by every entry point: the ``delineate``
command, each Ray task of a sweep, the benchmarks' anchors and the test suite. It sets
the environment (for libraries loaded later and for child processes) and, if numpy is
already loaded, limits its running pools with threadpoolctl.
"""

from __future__ import annotations

import logging
import os
import sys

log = logging.getLogger(__name__)

THREADS_ENV = "DELINEATE_COMPUTE_THREADS"
"""The variable that overrides the number of BLAS threads per process."""
DEFAULT_THREADS = 1
"""BLAS threads per process unless ``THREADS_ENV`` says otherwise (measured above)."""
BLAS_VARIABLES = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""What OpenBLAS (numpy's and scipy's wheels) and MKL read when they load."""


def compute_threads() -> int:
    """The BLAS threads per process: ``THREADS_ENV`` if it is a positive whole number,
    else ``DEFAULT_THREADS`` (a bad value is logged and ignored)."""
    text = os.environ.get(THREADS_ENV, "").strip()
    if not text:
        return DEFAULT_THREADS
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        log.warning("%s=%r is not a positive whole number; using %d", THREADS_ENV, text, 1)
        return DEFAULT_THREADS
    return value


def limit_compute_threads() -> int:
    """Hold this process (and the processes it starts) to ``compute_threads()`` BLAS
    threads; returns that number."""
    threads = compute_threads()
    forced = bool(os.environ.get(THREADS_ENV, "").strip())
    for name in BLAS_VARIABLES:
        if forced or name not in os.environ:
            os.environ[name] = str(threads)
    if "numpy" in sys.modules:  # its pools already run: limit them where they are
        from threadpoolctl import threadpool_limits

        try:
            limit = int(os.environ["OPENBLAS_NUM_THREADS"])
        except (KeyError, ValueError):  # a user's empty or odd value: ours
            limit = threads
        threadpool_limits(limits=max(limit, 1), user_api="blas")
    return threads
