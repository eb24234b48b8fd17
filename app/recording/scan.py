"""Headless scans: a plan run as a job on a bench, recorded in a session, with progress."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from analysis.planning import (
    NOMINAL_STIFFNESS_N_PER_MM,
    NOMINAL_SURFACE_Z_MM,
    MotionModel,
    Plan,
    ProbeCycle,
    Workspace,
)
from app.bench.build import Bench
from app.bench.wording import counted
from app.recording.bus import EventBus, JobStateChanged, ProbeCompleted, Progress
from app.recording.jobs import FINAL_STATES, Job, JobSpec, JobState, SessionWriter, Worker
from app.recording.session import Session, SessionError
from hardware.interfaces import ProbeSettings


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


HOST_S = {"sim": (0.04, 0.03), "serial": (0.05, 0.005)}
"""Wall seconds of host work that no motion overlaps, by bench kind: per probe, and per
second of its recorded descent (``MotionModel.host_s``, ``host_s_per_recorded_s``): the
audio and force features, the classifier, the session's commit and, on the simulated
bench, the simulation of the descent and its sound. The simulated bench's were measured
through the console at 10x on the 2-core test machine (``bench_eta.py``, BENCHMARKS.md);
the serial bench's are the host's share of ``bench_scan.py`` plus its command round
trips (``bench_serial.py``), an estimate until measured on the bench."""

DEFAULT_SURFACE_Z_MM = NOMINAL_SURFACE_Z_MM
"""The surface height a bench that cannot look it up expects at every target, mm."""

DEFAULT_STIFFNESS_N_PER_MM = NOMINAL_STIFFNESS_N_PER_MM
"""The stiffness a bench that cannot look it up expects at every target, N/mm."""


def motion_model_of(
    bench: Bench,
    probe: ProbeSettings | None = None,
    *,
    travel_clearance_mm: float = 5.0,
    surface_z_mm: float | None = None,
) -> MotionModel:
    """The time model of a scan job on ``bench`` with ``probe`` settings (default
    ``ProbeSettings()``), as the worker runs it now (see ``MotionModel``).

    X/Y and Z rates (mm/s) and accelerations (mm/s²) are the simulated stage's or the
    firmware's settings (rates capped by its step-rate limit); the safe height is the
    bench's. The job starts where the tool is, after homing when the stage is not homed,
    and ends at the bench's park position (``Bench.park_position``). On the simulated
    bench the surface and stiffness at each target are the scene's (what the camera's
    cloud and the sample's material say), and a simulator in real time runs at its
    clock's speed; elsewhere every target is expected at ``surface_z_mm`` (the height
    of the operator's drawing; default ``DEFAULT_SURFACE_Z_MM``) and
    ``DEFAULT_STIFFNESS_N_PER_MM``."""
    from analysis.features import AUDIO_POST_STOP_S

    probe = probe or ProbeSettings()
    motion = bench.motion
    params = getattr(motion, "params", None)
    surface: Any = DEFAULT_SURFACE_Z_MM if surface_z_mm is None else float(surface_z_mm)
    stiffness: Any = DEFAULT_STIFFNESS_N_PER_MM
    speed, kind = 1.0, "serial"
    if params is not None:
        kind = "sim"
        rate = min(params.x.max_rate_mm_s, params.y.max_rate_mm_s)
        accel = min(params.x.accel_mm_s2, params.y.accel_mm_s2)
        z_rate, z_accel = params.z.max_rate_mm_s, params.z.accel_mm_s2
        safe_z = float(params.safe_z_mm)
        min_z, audio_after = _sim_min_z_mm(), 0.0  # the simulated audio is there at once
        truth = getattr(motion, "truth", None)
        if truth is not None:
            surface, stiffness = _scene_lookups(truth)
        clock = getattr(motion, "clock", None)
        if clock is not None and getattr(clock, "realtime", False):
            speed = float(clock.speed)
        chain = getattr(motion, "force_chain", None)
        lag = 1.0 / (2.0 * math.pi * chain.cutoff_hz) + 1e-3 if chain is not None else None
    else:
        from hardware.arduino.driver import reachable_rate_mm_s

        settings = getattr(motion, "settings", {}) or {}
        default = MotionModel()
        rate = min(
            reachable_rate_mm_s(settings, "x", default.xy_rate_mm_s),
            reachable_rate_mm_s(settings, "y", default.xy_rate_mm_s),
        )
        accel = min(
            float(settings.get("accel_x", default.xy_accel_mm_s2)),
            float(settings.get("accel_y", default.xy_accel_mm_s2)),
        )
        z_rate = reachable_rate_mm_s(settings, "z", 10.0)
        z_accel = float(settings.get("accel_z", 200.0))
        safe_z = float(settings.get("travel_z", 80.0)) - float(settings.get("home_pulloff", 2.0))
        min_z = 0.0  # the firmware's lowest Z soft limit
        audio_after = AUDIO_POST_STOP_S if getattr(bench, "audio", None) is not None else 0.0
        lag = None
    cycle = ProbeCycle(
        seek_feed_mm_s=probe.seek_feed_mm_s,
        feed_mm_s=probe.feed_mm_s,
        backoff_mm=probe.backoff_mm,
        depth_limit_mm=probe.depth_limit_mm,
        dwell_s=probe.dwell_s,
        contact_threshold_n=probe.contact_threshold_n,
        force_threshold_n=probe.force_threshold_n,
        travel_clearance_mm=travel_clearance_mm,
        z_rate_mm_s=z_rate,
        z_accel_mm_s2=z_accel,
        safe_z_mm=safe_z,
        min_z_mm=min_z,
        audio_after_stop_s=audio_after,
        surface_z_mm=surface,
        stiffness_n_per_mm=stiffness,
        **({} if lag is None else {"stop_lag_s": lag}),
    )
    setup, start = _start_of_job(bench, kind)
    park = getattr(bench, "park_position", None)
    return MotionModel(
        xy_rate_mm_s=rate,
        xy_accel_mm_s2=accel,
        cycle=cycle,
        speed=speed,
        host_s=HOST_S[kind][0],
        host_s_per_recorded_s=HOST_S[kind][1],
        setup_s=setup,
        start_xy_mm=start,
        park_xy_mm=park() if park is not None else None,
    )


def _sim_min_z_mm() -> float:
    from hardware.sim.bench import Z_MIN_MM

    return Z_MIN_MM


PAPER_STIFFEST = ("PLA 15 % (the paper's stiffest sample)", 30.39)
"""What a bench that cannot look its samples up expects the stiffest to be: the paper's
PLA 15 % infill, 30.39 N/mm, the stiffest of its four materials."""


def stiffest_sample(bench: Bench) -> tuple[str, float]:
    """The stiffest sample the tool may meet on ``bench``: (its name, N/mm, the bench's
    own compliance in series where the simulator knows it); a bench that cannot look it
    up expects ``PAPER_STIFFEST``."""
    truth = getattr(bench.motion, "truth", None)
    scene = getattr(truth, "scene", None) or getattr(bench.motion, "scene", None)
    if truth is None or scene is None or not getattr(scene, "samples", ()):
        return PAPER_STIFFEST
    from hardware.sim.contact import BENCH_STIFFNESS_N_PER_MM

    # each sample's own material, not what lies under its centre: stacked samples (the
    # concentric scene's) share one centre, where only the top one is met
    materials = [float(truth.materials[i].stiffness_n_per_mm) for i in range(len(scene.samples))]
    k = int(np.argmax(materials))
    series = 1.0 / (1.0 / materials[k] + 1.0 / BENCH_STIFFNESS_N_PER_MM)
    return scene.samples[k].name, float(series)


def _scene_lookups(truth: Any) -> tuple[Any, Any]:
    """The simulated scene's surface height (mm) and stiffness (N/mm) under the tip at
    targets (N, 2) mm: the highest point under the tip's face, and the material there
    in proportion to the share of the face that meets it (a tip hanging over an edge
    presses with part of its face)."""
    from hardware.sim.bench import TABLE_STIFFNESS_N_PER_MM
    from hardware.sim.contact import tip_offsets
    from hardware.sim.world import TABLE

    offsets = tip_offsets()

    def query(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = (np.asarray(xy, dtype=np.float64)[:, None, :] + offsets[None]).reshape(-1, 2)
        hit = truth.surface(points)
        heights = np.asarray(hit.height_mm, dtype=np.float64).reshape(-1, offsets.shape[0])
        which = np.asarray(hit.sample_index).reshape(heights.shape)
        top = heights.max(axis=1)
        meets = heights >= top[:, None] - 1.0  # off an edge, not over a relief
        highest = which[np.arange(top.size), heights.argmax(axis=1)]
        material = np.array(
            [
                TABLE_STIFFNESS_N_PER_MM if i == TABLE else truth.materials[i].stiffness_n_per_mm
                for i in highest
            ]
        )
        return top, material * meets.mean(axis=1)

    return (lambda xy: query(xy)[0]), (lambda xy: query(xy)[1])


def _start_of_job(bench: Bench, kind: str) -> tuple[float, tuple[float, float] | None]:
    """(bench seconds of homing before the first move, where the tool starts (x, y) mm)."""
    motion = bench.motion
    try:
        homed = bool(getattr(motion, "homed", True))
        position = motion.position() if hasattr(motion, "position") else None
    except Exception:  # a bench that cannot say: no homing, start above the first target
        return 0.0, None
    if homed:
        return 0.0, None if position is None else (position.x_mm, position.y_mm)
    if position is None:
        return 0.0, (0.0, 0.0)
    here = position.as_array()
    if kind == "sim":
        from hardware.sim.stage import move_time

        params = getattr(motion, "params", None)
        assert params is not None
        top = np.array([0.0, 0.0, params.z.travel_mm])
        seconds = move_time(here, top, params)
        seconds += 2.0 * move_time(np.zeros(3), np.full(3, 2.0), params)
        seconds += move_time(np.zeros(3), np.array([0.0, 0.0, params.safe_z_mm]), params)
        return seconds, (0.0, 0.0)
    settings = getattr(motion, "settings", {}) or {}
    feed = float(settings.get("home_feed", 5.0))
    slow = float(settings.get("home_slow", 1.0))
    pulloff = float(settings.get("home_pulloff", 2.0))
    travel_z = float(settings.get("travel_z", 80.0))
    seek = (max(0.0, travel_z - here[2]) + abs(here[0]) + abs(here[1])) / feed
    return seek + 3 * (2 * pulloff / feed + 2 * pulloff / slow), (pulloff, pulloff)


def plan_summary(plan: Plan, motion_model: MotionModel, *, emphasis: str = "") -> str:
    """One line: the plan's probe count (wrapped in ``emphasis``, e.g. ``**``), its
    estimated wall time with ``motion_model`` (see ``motion_model_of``) and its travel
    (mm)."""
    seconds = plan.estimated_duration_s(motion_model)
    minutes, rest = divmod(int(round(seconds)), 60)
    hours, minutes_left = divmod(minutes, 60)
    if hours:
        eta = f"{hours} h {minutes_left:02d} min"
    else:
        eta = f"{minutes} min {rest:02d} s" if minutes else f"{rest} s"
    count = f"{emphasis}{counted(plan.probe_count, 'probe')}{emphasis}"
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
        motion_model=motion_model_of(
            bench, spec.probe, travel_clearance_mm=spec.travel_clearance_mm
        ),
        camera=bench.camera if calibrated else None,
        camera_to_stage=bench.stage_from_camera if calibrated else None,
        park_xy_mm=bench.park_position(),
        tool_volume=bench.tool_volume(),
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


def continuable_job(jobs: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The session's last job if it is a scan that failed for a device, the disk or the
    link (``continuable``) and no job continues it yet; else ``None``."""
    scans = [j for j in jobs if j["spec"].get("kind", "scan") == "scan"]
    if not jobs or not scans or scans[-1]["id"] != jobs[-1]["id"]:
        return None
    last = scans[-1]
    continued = {j["spec"].get("continues") for j in jobs}
    if last["state"] != JobState.FAILED.value or not last.get("continuable"):
        return None
    return None if last["id"] in continued else last


@dataclass(frozen=True)
class Continuation:
    """A new job that continues a failed one's plan (``continuable_job``)."""

    failed: dict[str, Any]
    """The failed job (``SessionReader.job``)."""
    spec: JobSpec
    """Its spec, with ``continues`` set to its id."""
    start_index: int
    """The plan's first target not probed."""
    replay: list[dict[str, Any]]
    """What the plan was told for each probed target (``recorded_results``)."""


def continuation(session: Session, *, model: Any = None) -> Continuation | None:
    """How to continue the session's last scan if it failed for a device, the disk or
    the link; ``None`` otherwise. ``model`` classifies stored probes that lack their
    prediction, as the worker did."""
    failed = continuable_job(_jobs(session))
    if failed is None:
        return None
    spec = replace(JobSpec.from_dict(failed["spec"]), continues=failed["id"])
    return Continuation(
        failed,
        spec,
        session.next_index(failed["id"]),
        recorded_results(session, failed["id"], model=model),
    )


def resume_scan(bench: Bench, session_dir: Path, *, progress: bool = True) -> ScanResult:
    """Continue the session's interrupted (or paused) scan jobs, oldest first, each from
    its next target; a job that does not complete stops the rest (they stay interrupted).
    Without those, a last scan job that failed for a device, the disk or the link
    (``continuable_job``) gets a new job of the same plan (``JobSpec.continues``) that
    replays its probes and runs its remaining targets. Returns how the last job ended."""
    session = Session.open(session_dir)
    try:
        jobs = _jobs(session)
        candidates = [
            j
            for j in jobs
            if j["state"] in (JobState.INTERRUPTED.value, "paused")
            and j["spec"].get("kind", "scan") == "scan"  # homing or calibrating: just redo it
        ]
        follow = None if candidates else continuation(session)
        if follow is not None:
            failed, spec = follow.failed, follow.spec
            new_id = session.add_job("scan", spec.to_dict())
            if progress:
                print(
                    f"job {failed['id']} failed ({failed['message']}); continuing its plan "
                    f"as job {new_id} from target {follow.start_index}",
                    file=sys.stderr,
                )
            candidates = [{**failed, "id": new_id, "spec": spec.to_dict(), "replay": failed["id"]}]
        if not candidates:
            last = jobs[-1] if jobs else None
            why = "" if last is None else f" (its last job, {last['id']}, is {last['state']}"
            if last is not None and last["state"] == JobState.FAILED.value:
                why += ": a failure that a new job cannot simply continue, such as an E-stop "
                why += "or a tripped force limit; start a new scan"
            raise SessionError(
                f"{session_dir} has no interrupted scan to resume{why + ')' if why else ''}"
            )
        result: ScanResult | None = None
        for job in candidates:
            spec = JobSpec.from_dict(job["spec"])
            if progress and len(candidates) > 1:
                print(
                    f"resuming job {job['id']} ({spec.kind}, {job['probes']} probes kept)",
                    file=sys.stderr,
                )
            model = _load_model(spec)
            source = job.get("replay", job["id"])
            result = run_job(
                bench,
                session,
                job["id"],
                spec,
                start_index=session.next_index(source),
                progress=progress,
                model=model,
                replay_results=recorded_results(session, source, model=model),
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
    from app.recording.session import SessionReader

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
    from app.recording.session import SessionReader

    return SessionReader.from_connection(session._db, session.directory).jobs()
