"""``delineate sweep``: delineation tasks on Ray, on this machine or a cluster.

One Ray task per (scene, profile, seed, plan) of a spec (``app.experiments.sweep.spec``), each
building its own simulated bench (``app.experiments.delineation.run_task``); one classifier per
(scene, profile, training) is trained first, as a task of its own (or read from the
model cache of the node it runs on, ``app.classifiers.model_cache``), and handed to the tasks that
need it through Ray's object store. Rows go to the table (``app.experiments.sweep.table``) as each
task finishes; a stopped sweep resumes where it stopped.

Without ``address``, Ray is started on this machine with one worker per ``workers``
(default: every core) and **listens on loopback only**: Ray otherwise binds to the
machine's network address even when told 127.0.0.1, and the undocumented switch that
stops it (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, Ray's single-node mode) is set here
and nowhere else. With ``address`` (``HOST:PORT`` of a running cluster's head, as
``ray start --head`` prints), the tasks run wherever that cluster has CPUs.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from app.experiments.delineation import DelineationTask, run_task
from app.experiments.sweep.spec import SweepSpec
from app.experiments.sweep.summary import plot_group, summarise, summary_text
from app.experiments.sweep.table import SCHEMA, TABLE_NAME, finished_tasks, read_rows, write_rows

INSTALL_HINT = (
    "the sweep runs on Ray, an optional extra: install it with "
    "`.venv/bin/uv sync --all-extras` (tools/dev setup does), or `pip install 'delineate[sweep]'`"
)
LOOPBACK_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Set to ``0`` before a local Ray starts: it then runs as one node on 127.0.0.1 only."""
LOCAL_ENVIRONMENT = {LOOPBACK_SWITCH: "0", "RAY_USAGE_STATS_ENABLED": "0"}
"""The environment a local Ray starts in (and its processes inherit): one node on
loopback, and no usage report sent to Ray's makers (Ray sends one by default)."""


class SweepError(ValueError):
    """The sweep cannot start (the message says why and what to do)."""


def import_ray() -> Any:
    """The ``ray`` module, or ``SweepError`` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise SweepError(INSTALL_HINT) from None
    return ray


@dataclass
class RayStart:
    """How Ray was reached: ``start_s`` (s) to a usable instance, its nodes' addresses."""

    start_s: float
    local: bool
    node_addresses: list[str]
    cpus: float


@contextmanager
def ray_instance(
    workers: int | None, address: str | None, temp_dir: Path | None = None
) -> Iterator[RayStart]:
    """Ray for the sweep: a new local loopback-only instance with ``workers`` CPUs, or
    the cluster at ``address``; shut down (or disconnected) on exit. A local instance
    whose node is not on 127.0.0.1 is shut down at once (``SweepError``)."""
    started = time.perf_counter()
    if address is not None:
        ray = import_ray()
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    else:
        previous = {name: os.environ.get(name) for name in (*LOCAL_ENVIRONMENT, "RAY_ADDRESS")}
        # read by Ray when imported, here and in every process the instance starts
        os.environ.update(LOCAL_ENVIRONMENT)
        # a RAY_ADDRESS of the user's is for --address: this sweep starts its own Ray
        os.environ.pop("RAY_ADDRESS", None)
        ray = import_ray()
        import ray._private.ray_constants as constants

        constants.ENABLE_RAY_CLUSTER = False  # for a process that imported Ray before
    try:
        if address is None:
            ray.init(
                address="local",  # a new instance, never one an earlier `ray start` left
                num_cpus=workers or os.cpu_count() or 1,
                include_dashboard=False,
                _temp_dir=str(temp_dir) if temp_dir is not None else None,
                log_to_driver=False,
                configure_logging=False,
            )
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        start = RayStart(
            start_s=time.perf_counter() - started,
            local=address is None,
            node_addresses=sorted(str(n.get("NodeManagerAddress")) for n in nodes),
            cpus=float(ray.cluster_resources().get("CPU", 0.0)),
        )
        if address is None and start.node_addresses != ["127.0.0.1"]:
            raise SweepError(
                f"the local Ray came up on {', '.join(start.node_addresses)}, not on loopback "
                "only; it was stopped (use --address with a cluster you started yourself)"
            )
        yield start
    finally:
        ray.shutdown()
        if address is None:
            for name, value in previous.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value


def train_classifier(task: DelineationTask) -> Any:
    """The classifier of ``task``'s scene and profile (from this node's model cache, or
    trained now and cached)."""
    from app.bench.compute_threads import limit_compute_threads
    from app.classifiers.model_cache import cached_scene_model

    limit_compute_threads()  # a Ray worker: as every delineate process

    per_material, per_edge = task.training
    return cached_scene_model(
        task.scene, per_material=per_material, per_edge=per_edge, noise=task.noise
    ).model


def run_remote_task(task: DelineationTask, model: Any) -> dict[str, Any]:
    """``run_task`` as a Ray task: its rows and wall time, or the error that stopped it."""
    from app.bench.compute_threads import limit_compute_threads

    limit_compute_threads()
    started = time.perf_counter()
    node = _node_name()
    try:
        rows = run_task(task, model)
    except Exception as error:  # a task's failure is its row; the sweep goes on
        return {
            "rows": None,
            "error": f"{type(error).__name__}: {error}",
            "traceback": traceback.format_exc(limit=8),
            "wall_s": time.perf_counter() - started,
            "node": node,
        }
    return {"rows": rows, "error": None, "wall_s": time.perf_counter() - started, "node": node}


def _node_name() -> str:
    """The Ray node this runs on (its id's first 12 digits) and the host's name."""
    host = socket.gethostname()
    try:
        import ray

        return f"{host}/{ray.get_runtime_context().get_node_id()[:12]}"
    except Exception:  # not in a Ray worker
        return f"{host}/{os.getpid()}"


def task_rows(task: DelineationTask, outcome: dict[str, Any]) -> list[dict[str, Any]]:
    """The table rows of one finished (or failed) task."""
    common = {
        "task_id": task.task_id,
        "scene": task.scene_label,
        "class_name": task.class_name,
        "profile": task.profile,
        "seed": task.seed,
        "plan": task.plan.label,
        "plan_kind": task.plan.kind,
        "task_wall_s": round(outcome["wall_s"], 2),
        "node": outcome["node"],
    }
    blank = dict.fromkeys(SCHEMA.names)
    if outcome["rows"] is None:
        return [{**blank, **common, "row": 0, "error": outcome["error"]}]
    return [
        {**blank, **common, "row": i, "error": None, **row} for i, row in enumerate(outcome["rows"])
    ]


def ray_failure(error: BaseException) -> str:
    """One line for a task Ray could not run: the error at the end of its traceback,
    said to be the classifier's when its training failed."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    last = lines[-1] if lines else type(error).__name__
    if "train_classifier" in str(error):
        return f"training the scene's classifier failed: {last}"
    return last


@dataclass
class Progress:
    """Tasks done of a total and the estimated time left, drawn on ``stream``."""

    total: int
    concurrency: float
    stream: TextIO = field(default=sys.stderr)
    done: int = 0
    failed: int = 0
    started: float = field(default_factory=time.perf_counter)
    task_s: list[float] = field(default_factory=list)
    _drawn: bool = False

    def finished(self, wall_s: float, failed: bool) -> None:
        self.done += 1
        self.failed += int(failed)
        self.task_s.append(wall_s)
        self.draw(final_line=not self.stream.isatty())

    def eta_s(self) -> float | None:
        """Seconds left: the tasks left times the mean task time, over the workers."""
        if not self.task_s:
            return None
        left = self.total - self.done
        return left * (sum(self.task_s) / len(self.task_s)) / max(1.0, self.concurrency)

    def draw(self, final_line: bool = False) -> None:
        width = 30
        filled = width * self.done // max(1, self.total)
        elapsed = time.perf_counter() - self.started
        eta = self.eta_s()
        left = "estimating" if eta is None else f"about {_clock(eta)} left"
        failed = f", {self.failed} failed" if self.failed else ""
        text = (
            f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} tasks{failed}, "
            f"{_clock(elapsed)} elapsed, {left}"
        )
        if self.stream.isatty():
            self.stream.write("\r" + text.ljust(96))
            self._drawn = True
        elif final_line:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._drawn:
            self.stream.write("\n")
            self.stream.flush()


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


@dataclass
class SweepResult:
    """What ``run_sweep`` did: tasks in the spec, skipped as done, run now and failed;
    the summary; Ray's start-up; where the table, summary and plots are."""

    tasks: int
    skipped: int
    ran: int
    failed: int
    summary: list[dict[str, Any]]
    ray: RayStart | None
    table: Path
    plots: list[Path]
    wall_s: float
    stopped: bool = False


def _interrupt_on_sigterm() -> Callable[[], None]:
    """Turn SIGTERM and SIGINT into KeyboardInterrupt (rows so far are kept either way);
    returns the function that restores the old handlers. SIGINT too, because a process
    started in the background by a shell without job control (``cmd &`` in a script,
    a CI runner) inherits SIGINT ignored, and its Ctrl-C would otherwise do nothing."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}

    def handler(signum, frame):
        raise KeyboardInterrupt

    for sig in previous:
        signal.signal(sig, handler)

    def restore() -> None:
        for sig, old in previous.items():
            signal.signal(sig, old)

    return restore


def run_sweep(
    spec: SweepSpec,
    out: Path,
    *,
    workers: int | None = None,
    address: str | None = None,
    ray_temp_dir: Path | None = None,
    stream: TextIO = sys.stderr,
) -> SweepResult:
    """Run ``spec``'s tasks not yet in ``out``'s table; write the table, ``summary.json``,
    ``summary.txt`` and one plot per (scene, profile) into ``out`` (a folder)."""
    import json

    wall = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    table = out / TABLE_NAME
    rows = read_rows(table)
    tasks = spec.tasks()
    done = finished_tasks(rows)
    wanted = {t.task_id for t in tasks}
    pending = [t for t in tasks if t.task_id not in done]
    pending_ids = {t.task_id for t in pending}
    rows = [r for r in rows if r["task_id"] not in pending_ids]  # failed ones run again
    failed = 0
    stopped = False
    start: RayStart | None = None
    if pending:
        restore = _interrupt_on_sigterm()
        try:
            with ray_instance(workers, address, ray_temp_dir) as start:
                ray = import_ray()
                train = ray.remote(num_cpus=1, max_retries=0)(train_classifier)
                work = ray.remote(num_cpus=1, max_retries=0)(run_remote_task)
                models: dict[Any, Any] = {}
                refs: dict[Any, DelineationTask] = {}
                for task in pending:
                    if task.model_key not in models:
                        models[task.model_key] = train.remote(task)
                    refs[work.remote(task, models[task.model_key])] = task
                progress = Progress(len(pending), start.cpus, stream)
                progress.draw()
                try:
                    waiting = list(refs)
                    while waiting:
                        ready, waiting = ray.wait(waiting, num_returns=1, timeout=1.0)
                        if not ready:
                            progress.draw()
                            continue
                        task = refs[ready[0]]
                        try:
                            outcome = ray.get(ready[0])
                        except Exception as error:  # the classifier's training, or a lost worker
                            outcome = {
                                "rows": None,
                                "error": ray_failure(error),
                                "wall_s": 0.0,
                                "node": "",
                            }
                        new = task_rows(task, outcome)
                        rows.extend(new)
                        write_rows(table, rows)
                        failed += int(outcome["rows"] is None)
                        progress.finished(outcome["wall_s"], outcome["rows"] is None)
                finally:
                    progress.close()
        except KeyboardInterrupt:
            stopped = True
        finally:
            restore()
    current = [r for r in rows if r["task_id"] in wanted]
    groups = summarise(current, [entry.plan.label for entry in spec.plans])
    plots = []
    plot_dir = out / "plots"
    plot_dir.mkdir(exist_ok=True)
    for group in groups:
        path = plot_dir / f"{_safe(group['scene'])}-{_safe(group['profile'])}.png"
        plot_group(group, path)
        plots.append(path)
    result = SweepResult(
        tasks=len(tasks),
        skipped=len(tasks) - len(pending),
        ran=len(pending) if not stopped else len({r["task_id"] for r in rows} & pending_ids),
        failed=failed,
        summary=groups,
        ray=start,
        table=table,
        plots=plots,
        wall_s=time.perf_counter() - wall,
        stopped=stopped,
    )
    text = summary_text(groups)
    (out / "summary.txt").write_text(text + "\n")
    (out / "summary.json").write_text(
        json.dumps(
            {
                "tasks": result.tasks,
                "skipped": result.skipped,
                "ran": result.ran,
                "failed": result.failed,
                "stopped": stopped,
                "ray_start_s": None if start is None else round(start.start_s, 2),
                "ray_nodes": None if start is None else start.node_addresses,
                "wall_s": round(result.wall_s, 1),
                "groups": groups,
            },
            indent=1,
            default=str,
        )
    )
    return result


def prepare_folder(out: Path, spec_path: Path, *, fresh: bool) -> str | None:
    """Make ``out`` the sweep's folder, keeping a copy of the spec in it; returns a note
    when it resumes a sweep whose spec has changed. Refuses (``OutputError``) a folder in
    a session or one that holds anything but a sweep's. ``fresh``: set the old table
    aside as ``rows.parquet.old`` and start over."""
    from app.bench.outputs import (
        SWEEP_SPEC_COPY,
        OutputError,
        foreign_files_error,
        is_sweep_folder,
        session_holding,
        sweep_strangers,
    )

    resolved = out.expanduser().resolve()
    session = session_holding(resolved if resolved.exists() else resolved.parent)
    if session is not None:
        raise OutputError(f"{out} is inside the session {session}; write the sweep elsewhere")
    if resolved.exists():
        if not resolved.is_dir():
            raise OutputError(f"{out} exists and is not a folder; choose another --out")
        if any(resolved.iterdir()) and not is_sweep_folder(resolved):
            raise OutputError(
                f"{out} exists and is not a sweep's folder: it is left alone; choose another --out"
            )
        foreign = sweep_strangers(resolved) if is_sweep_folder(resolved) else []
        if foreign:
            raise foreign_files_error(out, "sweep", foreign)
    resolved.mkdir(parents=True, exist_ok=True)
    from app.bench.outputs import MANIFEST_NAME, SWEEP_PATTERNS, record_in_manifest

    # everything here is the sweep's (checked above): the manifest lists it, and every
    # name this run may write, before anything is written
    present = [p.name for p in resolved.iterdir() if p.name != MANIFEST_NAME]
    own = [n for n in present if not (n.startswith(".") and n.endswith(".partial"))]
    record_in_manifest(resolved, [*own, *SWEEP_PATTERNS, "plots"], command="sweep")
    text = spec_path.read_text()
    copy = resolved / SWEEP_SPEC_COPY
    note = None
    if fresh and (resolved / TABLE_NAME).exists():
        os.replace(resolved / TABLE_NAME, resolved / f"{TABLE_NAME}.old")
    elif copy.is_file() and copy.read_text() != text and (resolved / TABLE_NAME).exists():
        note = (
            "the spec has changed since this folder's last sweep: tasks that changed run "
            "anew; rows of tasks no longer in the spec stay in the table, out of the summary"
        )
    from app.bench.outputs import write_atomically

    with write_atomically(copy) as temporary:
        temporary.write_text(text)
    return note


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:60]
