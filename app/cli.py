"""The ``delineate`` command line: a table of commands, each defined beside what it drives.

=========  ================================  =============================
command    what it does                      defined in
=========  ================================  =============================
scenes     the bundled simulated scenes      ``app.bench.commands``
probe      palpate one point                 ``app.bench.commands``
calibrate  hand-eye calibration              ``app.bench.commands``
devices    the devices a real bench can use  ``app.bench.commands``
scan       a plan run headless               ``app.recording.commands``
sessions   the recorded sessions             ``app.recording.commands``
export     a session in other formats        ``app.recording.commands``
train      a classifier from sessions        ``app.experiments.commands``
report     the paper's experiments           ``app.experiments.commands``
sweep      plans scored on Ray               ``app.experiments.sweep.commands``
serve      the operator's console            ``app.console.commands``
review     past sessions in the browser      ``app.console.commands``
access     the observer key, operator token  ``app.console.commands``
proxy      the nginx files of a remote site  ``app.console.commands``
=========  ================================  =============================

Modules that build a bench (scipy, open3d: seconds to import) are imported inside the
commands, so that ``--help``, bad arguments and the file commands answer at once.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import tyro

from app.bench import commands as bench
from app.bench.config import ConfigError
from app.console import commands as console
from app.experiments import commands as experiments
from app.experiments.sweep import commands as sweeps
from app.recording import commands as recording
from app.recording.session import SessionError
from hardware.errors import BenchError, SceneError

COMMANDS: dict[str, Callable[..., None]] = {
    "scenes": bench.scenes,
    "probe": bench.probe,
    "scan": recording.scan,
    "sessions": recording.sessions,
    "export": recording.export,
    "train": experiments.train,
    "report": experiments.report,
    "serve": console.serve,
    "review": console.review,
    "access": console.access,
    "proxy": console.proxy,
    "devices": bench.devices,
    "calibrate": bench.calibrate,
    "sweep": sweeps.sweep,
}


def describe_failure(error: BaseException) -> str:
    """One line for an expected failure: what happened to what, and what to do."""
    import errno
    import sqlite3

    if isinstance(error, KeyError) and error.args:
        return str(error.args[0])
    if isinstance(error, OSError) and not isinstance(error, BenchError):
        where = f" ({error.filename})" if error.filename else ""
        if error.errno == errno.ENOSPC:
            return f"the disk is full{where}: free some space and run again"
        if error.errno in (errno.EACCES, errno.EPERM):
            return f"permission denied{where}: check who owns it and its mode"
        if error.errno == errno.EROFS:
            return f"the file system is read-only{where}"
        return f"{error.strerror or error}{where}"
    if isinstance(error, sqlite3.DatabaseError):
        if "full" in str(error):
            return "the disk is full: free some space and run again"
        return f"a session database is corrupt or unreadable: {error}"
    return str(error)


EXPECTED_FAILURES: tuple[type[BaseException], ...] = (
    BenchError,
    SceneError,
    ConfigError,
    SessionError,
    ValueError,
    KeyError,
    OSError,
    TimeoutError,
)
"""What a user can cause (a bad file or value, a device, the disk, permissions, corrupt
data, a timeout): one line on stderr and exit code 2. Anything else is a bug: a
traceback. ``--debug`` (or ``DELINEATE_DEBUG=1``) shows the traceback always."""


def use_the_environments_kernel_cache() -> None:
    """Point numba at the kernels ``tools/dev setup`` compiled into this environment
    (``<venv>/numba-cache``, ``app.bench.kernels``) unless ``NUMBA_CACHE_DIR`` is set:
    without it every ``delineate`` process compiles librosa's MFCC kernels again (about
    20 s of a core before its first probe). Called before anything imports numba."""
    import os
    from pathlib import Path

    cache = Path(sys.prefix) / "numba-cache"
    if "NUMBA_CACHE_DIR" not in os.environ and cache.is_dir():
        os.environ["NUMBA_CACHE_DIR"] = str(cache)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``delineate`` console script."""
    import os
    import sqlite3

    use_the_environments_kernel_cache()
    from app.bench.compute_threads import limit_compute_threads

    limit_compute_threads()
    args = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("DELINEATE_DEBUG", "") not in ("", "0")
    if "--debug" in args:
        args.remove("--debug")
        debug = True
    try:
        tyro.extras.subcommand_cli_from_dict(
            COMMANDS,
            prog="delineate",
            description="delineate: multimodal palpation bench for tissue boundary delineation. "
            "--debug (or DELINEATE_DEBUG=1) shows a traceback with every error.",
            args=args,
        )
    except (*EXPECTED_FAILURES, sqlite3.DatabaseError) as error:
        if debug:
            raise
        print(f"delineate: error: {describe_failure(error)}", file=sys.stderr)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        if debug:
            raise
        print("delineate: stopped (Ctrl-C)", file=sys.stderr)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
