"""Headless scans: a plan run as a job on a bench, recorded in a session, with progress."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from analysis.planning import MotionModel, Plan, Workspace
from app.benches import Bench
from app.bus import EventBus, JobStateChanged, ProbeCompleted, Progress
from app.jobs import FINAL_STATES, Job, JobSpec, JobState, SessionWriter, Worker
from app.session import Session, SessionError


@dataclass(frozen=True)
class ScanResult:
    """How a scan ended."""

    session: Path
    job_id: int
    state: str
    message: str
    probes: int
    total: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "session": str(self.session),
            "job_id": self.job_id,
            "exit_status": self.state,
            "message": self.message,
            "probes": self.probes,
            "planned": self.total,
        }


def workspace_of(bench: Bench) -> Workspace:
    """The XY workspace of a bench (the simulated scene's travel, or the firmware's)."""
    motion = bench.motion
    params = getattr(motion, "params", None)
    if params is not None:
        return Workspace(x_mm=(0.0, params.x.travel_mm), y_mm=(0.0, params.y.travel_mm))
    settings = getattr(motion, "settings", {})
    return Workspace(
        x_mm=(0.5, float(settings.get("travel_x", 200.0))),
        y_mm=(0.5, float(settings.get("travel_y", 200.0))),
    )


def motion_model_of(bench: Bench) -> MotionModel:
    """The X/Y motion-time model of a bench: the slower axis's rate (mm/s) and acceleration
    (mm/s²) of the simulated stage or of the firmware's settings (rates capped by its
    step-rate limit); the probe cycle stays the default measured on the simulated bench."""
    params = getattr(bench.motion, "params", None)
    if params is not None:
        rate = min(params.x.max_rate_mm_s, params.y.max_rate_mm_s)
        accel = min(params.x.accel_mm_s2, params.y.accel_mm_s2)
    else:
        from hardware.arduino.driver import reachable_rate_mm_s

        settings = getattr(bench.motion, "settings", {}) or {}
        default = MotionModel()
        rate = min(
            reachable_rate_mm_s(settings, "x", default.xy_rate_mm_s),
            reachable_rate_mm_s(settings, "y", default.xy_rate_mm_s),
        )
        accel = min(
            float(settings.get("accel_x", default.xy_accel_mm_s2)),
            float(settings.get("accel_y", default.xy_accel_mm_s2)),
        )
    return MotionModel(xy_rate_mm_s=rate, xy_accel_mm_s2=accel)


def plan_summary(plan: Plan, motion_model: MotionModel, *, emphasis: str = "") -> str:
    """One line: the plan's probe count (wrapped in ``emphasis``, e.g. ``**``), its
    estimated time with ``motion_model`` and its travel (mm)."""
    seconds = plan.estimated_duration_s(motion_model)
    minutes, rest = divmod(int(round(seconds)), 60)
    eta = f"{minutes} min {rest:02d} s" if minutes else f"{rest} s"
    count = f"{emphasis}{plan.probe_count} probes{emphasis}"
    return f"{plan.kind}: {count}, about {eta}, {plan.travel_mm():.0f} mm of travel"


class _ProgressLine:
    """A one-line progress bar with ETA on stderr."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total = total
        self.enabled = enabled
        self.last = ""
        self.tty = sys.stderr.isatty()

    def __call__(self, event) -> None:
        if not self.enabled:
            return
        if isinstance(event, Progress):
            width = 30
            filled = int(width * event.done / max(1, self.total))
            eta = f"{event.eta_s:5.0f} s" if event.eta_s is not None else "   ? s"
            line = (
                f"\r[{'#' * filled}{'.' * (width - filled)}] {event.done}/{self.total} "
                f"probes, ETA {eta}"
            )
            sys.stderr.write(line)
            sys.stderr.flush()
            self.last = line
        elif isinstance(event, JobStateChanged) and event.state in {s.value for s in FINAL_STATES}:
            if self.last and self.tty:
                sys.stderr.write("\n")
            sys.stderr.write(f"job {event.job_id}: {event.state} {event.message}\n")
            sys.stderr.flush()


def run_job(
    bench: Bench,
    session: Session,
    job_id: int,
    spec: JobSpec,
    *,
    start_index: int = 0,
    progress: bool = True,
    model: Any = None,
    replay_results: list[dict[str, Any]] | None = None,
) -> ScanResult:
    """Run one stored job to its end on ``bench``, recording into ``session``.

    On a resume ``replay_results`` holds the recorded result of each target before
    ``start_index`` (see ``recorded_results``); the plan receives them in order, so an
    adaptive plan continues from the same state."""
    plan = Plan.from_dict(spec.plan)
    bus = EventBus()
    writer = SessionWriter(session, bus)
    counter = {"probes": 0}

    def count(event) -> None:
        if isinstance(event, ProbeCompleted):
            counter["probes"] += 1

    bus.subscribe(count, kinds=(ProbeCompleted,))
    bus.subscribe(_ProgressLine(plan.probe_count, progress))
    calibrated = bench.camera is not None and bench.stage_from_camera is not None
    worker = Worker(
        bench.motion,
        bench.audio,
        bus,
        model=model,
        motion_model=motion_model_of(bench),
        camera=bench.camera if calibrated else None,
        camera_to_stage=bench.stage_from_camera if calibrated else None,
    )
    job = worker.submit(
        Job(id=job_id, spec=spec, start_index=start_index, replay_results=replay_results)
    )
    try:
        while not job.done.wait(0.2):
            pass
    except KeyboardInterrupt:
        # Ctrl-C: stop after the probe in flight; everything recorded is kept.
        worker.cancel(job_id)
        job.done.wait()
    finally:
        worker.shutdown()
        writer.close()
    return ScanResult(
        session=session.directory,
        job_id=job_id,
        state=job.state.value,
        message=job.message,
        probes=start_index + counter["probes"],
        total=plan.probe_count,
    )


def start_scan(
    bench: Bench,
    plan: Plan,
    spec: JobSpec,
    session_dir: Path,
    meta: dict[str, Any],
    *,
    progress: bool = True,
) -> ScanResult:
    """Validate the plan and model, create the session (refusing bad directories), run.

    The session's metadata is ``meta`` plus the bench's description (``session_meta``)."""
    workspace = workspace_of(bench)
    plan.validate(workspace)
    model = _load_model(spec)
    session = Session.create(session_dir, session_meta(bench, meta, workspace))
    try:
        job_id = session.add_job("scan", spec.to_dict())
        return run_job(bench, session, job_id, spec, progress=progress, model=model)
    finally:
        session.close()


def session_meta(
    bench: Bench, meta: dict[str, Any], workspace: Workspace | None = None
) -> dict[str, Any]:
    """``meta`` with what a reviewer needs to know of the bench, unless ``meta`` says it:
    ``workspace_mm`` (X and Y travel and the stage step, mm), ``stage_from_camera`` (the
    4x4 camera -> stage transform in use, mm, or ``None`` without a calibrated camera)
    and, on the real bench, ``firmware_settings`` (the settings it reported)."""
    workspace = workspace or workspace_of(bench)
    pose = bench.stage_from_camera
    described: dict[str, Any] = {
        "workspace_mm": {
            "x": list(workspace.x_mm),
            "y": list(workspace.y_mm),
            "resolution": workspace.resolution_mm,
        },
        "stage_from_camera": None if pose is None else np.asarray(pose, dtype=float).tolist(),
    }
    settings = getattr(bench.motion, "settings", None)
    if isinstance(settings, dict) and settings:
        described["firmware_settings"] = {str(k): float(v) for k, v in settings.items()}
    return {**described, **meta}


def resume_scan(bench: Bench, session_dir: Path, *, progress: bool = True) -> ScanResult:
    """Continue the session's interrupted (or paused) scan jobs, oldest first, each from
    its next target; a job that does not complete stops the rest (they stay interrupted).
    Returns how the last job run ended."""
    session = Session.open(session_dir)
    try:
        candidates = [
            j
            for j in _jobs(session)
            if j["state"] in (JobState.INTERRUPTED.value, "paused")
            and j["spec"].get("kind", "scan") == "scan"  # homing or calibrating: just redo it
        ]
        if not candidates:
            raise SessionError(f"{session_dir} has no interrupted scan to resume")
        result: ScanResult | None = None
        for job in candidates:
            spec = JobSpec.from_dict(job["spec"])
            if progress and len(candidates) > 1:
                print(
                    f"resuming job {job['id']} ({spec.kind}, {job['probes']} probes kept)",
                    file=sys.stderr,
                )
            model = _load_model(spec)
            result = run_job(
                bench,
                session,
                job["id"],
                spec,
                start_index=session.next_index(job["id"]),
                progress=progress,
                model=model,
                replay_results=recorded_results(session, job["id"], model=model),
            )
            if result.state != JobState.COMPLETED.value:
                break
        assert result is not None
        return result
    finally:
        session.close()


def recorded_results(session: Session, job_id: int, *, model: Any = None) -> list[dict[str, Any]]:
    """The results the worker sent the plan for each stored probe of ``job_id``, in index
    order, rebuilt from the session: index, x/y (mm, where the stage was), features,
    probabilities (``None`` when the probe was not classified) and stop reason.
    ``contact_z_mm`` is not stored per probe and is ``None``. A probe stored with
    features but without its prediction (the scan stopped between the two commits) is
    classified again with ``model``, as the worker did."""
    from app.session import SessionReader

    probes = SessionReader.from_connection(session._db, session.directory).probes(job_id)
    results = []
    for probe in sorted(probes, key=lambda p: p["index"]):
        prediction = probe["prediction"] or {}
        probabilities = prediction.get("probabilities")
        if probabilities is None and model is not None and probe["features"]:
            row = model.predict_proba([probe["features"]])[0]
            probabilities = {c: float(p) for c, p in zip(model.classes, row)}
        results.append(
            {
                "index": probe["index"],
                "x_mm": probe["x_mm"],
                "y_mm": probe["y_mm"],
                "features": probe["features"],
                "probabilities": dict(probabilities) if probabilities else None,
                "contact_z_mm": None,
                "stop_reason": probe["stop_reason"],
            }
        )
    return results


def _load_model(spec: JobSpec) -> Any:
    if spec.model is None:
        return None
    from analysis.models import load

    return load(Path(spec.model))


def _jobs(session: Session) -> list[dict[str, Any]]:
    from app.session import SessionReader

    return SessionReader.from_connection(session._db, session.directory).jobs()
