"""What the operator's controls do, without viser: turn a drawing and parameters into
a validated plan, and plans into jobs stored in the session and queued on the worker.

Every value arrives from a browser and is checked here, on the server, whatever the
browser's own limits said; a refusal is a ``ControlError`` (or the plan's own
``PlanError``) that says why and changes nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from analysis.planning import MotionModel, Plan, PlanError, Workspace, build_plan
from app.console.drawing import Drawing, DrawingError
from app.recording.jobs import Job, JobSpec, Worker
from app.recording.scan import continuation, plan_summary
from app.recording.scan_state import ACTIVE_STATES, ScanState
from app.recording.session import Session
from hardware.errors import BenchError
from hardware.interfaces import ProbeSettings

PLAN_KINDS = ("spokes", "raster", "polyline", "single", "active")
DEFAULT_MAX_PROBES = 5000
"""Most probes in one job (the bench file's ``[console] max_probes``)."""
DEFAULT_MAX_DURATION_S = 12 * 3600.0
"""Longest estimated duration of one job, s (``[console] max_job_hours``)."""

FORCE_MARGIN = 0.9
"""Settings whose expected peak force passes this share of the force limit are warned
about: the simulated bench peaked up to 0.25 N (6 %) above the model's figure at 2-3
mm/s on PLA 15 %."""

MotionModelSource = Callable[[ProbeSettings | None, float | None], MotionModel]
"""(probe settings or ``None`` for the defaults, surface height mm or ``None``) -> the
bench's time model now (``app.recording.scan.motion_model_of``)."""


class ControlError(ValueError):
    """An operator request that was refused, and why."""


@dataclass(frozen=True)
class PlanParameters:
    """The plan parameters the operator sets (mm unless named otherwise)."""

    n_spokes: int = 8
    spoke_step_mm: float = 2.0
    margin_mm: float = 3.0
    raster_step_mm: float = 2.0
    spacing_mm: float = 2.0
    offset_mm: float = 0.0
    budget: int = 60
    tolerance_mm: float = 0.0
    boundary_class: str = ""
    """Active search: the class whose border is sought."""

    def checked(self) -> PlanParameters:
        """Itself, or a ``ControlError`` naming the first value out of range."""
        ranges: dict[str, tuple[float, float]] = {
            "n_spokes": (2, 64),
            "spoke_step_mm": (0.1, 50.0),
            "margin_mm": (0.0, 50.0),
            "raster_step_mm": (0.1, 50.0),
            "spacing_mm": (0.1, 50.0),
            "offset_mm": (0.0, 20.0),
            "budget": (3, 2000),
            "tolerance_mm": (0.0, 20.0),
        }
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ControlError(f"{name} must be a number, got {value!r}")
            if not lo <= value <= hi:
                raise ControlError(f"{name} must be between {lo:g} and {hi:g}, got {value:g}")
        for name in ("n_spokes", "budget"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ControlError(f"{name} must be a whole number, got {getattr(self, name)}")
        return self


def plan_from_drawing(
    kind: str,
    drawing: Drawing,
    params: PlanParameters,
    workspace: Workspace,
    *,
    classes: tuple[str, ...] = (),
    max_probes: int = DEFAULT_MAX_PROBES,
) -> Plan:
    """The plan of ``kind`` over what was drawn; validated against ``workspace``.
    ``classes`` are the classifier's (an active search needs one of them). A raster
    over ``max_probes`` is refused before its targets are made."""
    if kind not in PLAN_KINDS:
        raise ControlError(f"unknown plan kind {kind!r}; one of {', '.join(PLAN_KINDS)}")
    params = params.checked()
    try:
        if kind == "single":
            if not drawing.vertices:
                raise ControlError("click the point to probe first")
            x, y, _ = drawing.vertices[-1]
            plan = build_plan("raster", center_xy_mm=(x, y), n=1, m=1, step_mm=1.0)
        elif kind == "polyline":
            plan = build_plan(
                "polyline",
                vertices_xy_mm=drawing.line_xy_mm(),
                spacing_mm=params.spacing_mm,
                offset_mm=params.offset_mm,
            )
        elif kind == "active":
            if not classes:
                raise ControlError("an active search needs a classifier: start with --model")
            if params.boundary_class not in classes:
                raise ControlError(
                    f"choose the class whose boundary to find (one of {', '.join(classes)})"
                )
            plan = build_plan(
                "active",
                roi_xy_mm=drawing.roi_xy_mm(),
                class_name=params.boundary_class,
                budget=int(params.budget),
                tolerance_mm=params.tolerance_mm,
                workspace=workspace,
            )
        elif kind == "spokes":
            plan = build_plan(
                "spokes",
                roi_xy_mm=drawing.roi_xy_mm(),
                n_spokes=int(params.n_spokes),
                step_mm=params.spoke_step_mm,
                margin_mm=params.margin_mm,
            )
        else:
            roi = drawing.roi_xy_mm()
            lo, hi = roi.min(axis=0), roi.max(axis=0)
            counts = np.floor((hi - lo) / params.raster_step_mm).astype(int) + 1
            if counts.prod() > max_probes:
                raise ControlError(
                    f"a {counts[0]} x {counts[1]} raster is {counts.prod():,} probes, over "
                    f"the limit of {max_probes:,} a job; use a larger step or a smaller ROI"
                )
            plan = build_plan(
                "raster",
                center_xy_mm=tuple((lo + hi) / 2),
                n=int(counts[0]),
                m=int(counts[1]),
                step_mm=params.raster_step_mm,
            )
    except DrawingError as error:
        raise ControlError(str(error)) from None
    plan.validate(workspace)
    return plan


def describe_plan(plan: Plan, motion_model: MotionModel) -> str:
    """One line (Markdown) for the preview: probe count, estimated time and travel."""
    return plan_summary(plan, motion_model, emphasis="**")


def probe_settings(
    base: ProbeSettings,
    *,
    depth_limit_mm: float,
    force_threshold_n: float,
    feed_mm_s: float,
    force_limit_n: float,
) -> ProbeSettings:
    """``base`` with the operator's values, validated against the bench's force limit."""
    try:
        settings = replace(
            base,
            depth_limit_mm=float(depth_limit_mm),
            force_threshold_n=float(force_threshold_n),
            feed_mm_s=float(feed_mm_s),
        )
        settings.validate(force_limit_n=force_limit_n)
    except (TypeError, ValueError) as error:
        raise ControlError(str(error)) from None
    return settings


class Controller:
    """Dispatches the operator's requests to the worker, recording jobs in the session."""

    def __init__(
        self,
        worker: Worker,
        session: Session,
        state: ScanState,
        *,
        workspace: Workspace,
        force_limit_n: float,
        motion_model: MotionModel | None = None,
        motion_model_for: MotionModelSource | None = None,
        model_path: str | None = None,
        has_camera: bool = False,
        stiffest: tuple[str, float] | None = None,
        max_probes: int = DEFAULT_MAX_PROBES,
        max_duration_s: float = DEFAULT_MAX_DURATION_S,
    ) -> None:
        self.max_probes = max_probes
        self.max_duration_s = max_duration_s
        self.worker = worker
        self.session = session
        self.state = state
        self.workspace = workspace
        self.force_limit_n = force_limit_n
        self.motion_model = motion_model or MotionModel()
        self.motion_model_for = motion_model_for
        """The bench's time model for given probe settings and surface height, as it is
        now (``app.recording.scan.motion_model_of``); without it, ``motion_model`` always."""
        self.model_path = model_path
        self.has_camera = has_camera
        self.stiffest = stiffest
        """(name, N/mm) of the stiffest sample the tool may meet (``stiffest_sample``);
        ``None``: settings are not checked against it."""

    def _submit(
        self,
        spec: JobSpec,
        plan: Plan | None,
        z_mm: float = 0.0,
        target_z_mm: np.ndarray | None = None,
    ) -> int:
        job_id = self.session.add_job(spec.kind, spec.to_dict())
        self.state.job_planned(job_id, spec.kind, plan, z_mm=z_mm, target_z_mm=target_z_mm)
        self.worker.submit(Job(id=job_id, spec=spec))
        return job_id

    def run_scan(
        self,
        plan: Plan,
        probe: ProbeSettings,
        *,
        label: str | None = None,
        z_mm: float = 0.0,
        target_z_mm: np.ndarray | None = None,
    ) -> int:
        """Queue ``plan`` as a scan job; returns its id. ``z_mm`` or ``target_z_mm`` (one
        per target): where the console draws the planned targets, mm."""
        plan.validate(self.workspace)
        probe.validate(force_limit_n=self.force_limit_n)
        self.check_limits(plan, probe, surface_z_mm=z_mm)
        self._refuse_a_repeat_or_an_alarm(plan)
        if label is not None:
            label = label.strip() or None
            if label is not None and (len(label) > 64 or not label.replace("_", "").isalnum()):
                raise ControlError("a label is up to 64 letters, digits or underscores")
        spec = JobSpec(plan=plan.to_dict(), probe=probe, model=self.model_path, label=label)
        return self._submit(spec, plan, z_mm, target_z_mm)

    def _refuse_a_repeat_or_an_alarm(self, plan: Plan) -> None:
        """A ``ControlError`` if the same plan is already queued or running (a double
        click on Run), or if no job runs and the bench has a latched alarm (the job
        would fail at once)."""
        _, jobs = self.state.snapshot()
        active = [job for job in jobs.values() if job.state in ACTIVE_STATES]
        for job in active:
            if (
                job.plan is not None
                and job.plan.kind == plan.kind
                and job.plan.targets.shape == plan.targets.shape
                and np.array_equal(job.plan.targets, plan.targets)
            ):
                raise ControlError(
                    f"this plan is already {job.state} as job {job.id}; to run it again, "
                    "wait for it or press Cancel first"
                )
        if active:
            return  # the queue runs it after them; the worker checks the bench then
        try:
            alarm = self.worker.motion.alarm()
        except BenchError:
            return  # a bench that cannot answer: the job says why when it runs
        if alarm is not None:
            raise ControlError(
                f"the bench is in alarm ({alarm.message or alarm.code}): press Home to clear "
                "it, then Run"
            )

    def model_for(
        self, probe: ProbeSettings | None = None, *, surface_z_mm: float | None = None
    ) -> MotionModel:
        """The time model of a scan with ``probe`` settings (default: the bench file's)
        over a surface at ``surface_z_mm`` (the drawing's height, mm; used where the bench
        cannot look the surface up)."""
        if self.motion_model_for is None:
            return self.motion_model
        return self.motion_model_for(probe, surface_z_mm)

    def check_limits(
        self,
        plan: Plan,
        probe: ProbeSettings | None = None,
        *,
        surface_z_mm: float | None = None,
    ) -> None:
        """A ``ControlError`` if ``plan`` has more probes or would take longer than one
        job may (whatever its kind: the count and the estimate are the plan's own; the
        estimate with ``probe`` settings over a surface at ``surface_z_mm``, mm)."""
        count = plan.probe_count
        if count > self.max_probes:
            raise ControlError(
                f"this {plan.kind} plan is {count:,} probes; one job may have at most "
                f"{self.max_probes:,} (max_probes in the bench file's [console])"
            )
        seconds = plan.estimated_duration_s(self.model_for(probe, surface_z_mm=surface_z_mm))
        if seconds > self.max_duration_s:
            raise ControlError(
                f"this {plan.kind} plan would take about {seconds / 3600:.1f} h; one job may "
                f"take at most {self.max_duration_s / 3600:g} h (max_job_hours in the bench "
                "file's [console])"
            )

    def force_warning(self, probe: ProbeSettings) -> str:
        """What the operator should know before probing with ``probe``: empty, or a
        sentence saying that the stiffest sample would trip the force limit (the peak is
        the threshold plus the overshoot of the stop at that feed) and what would not."""
        if self.stiffest is None:
            return ""
        cycle = self.model_for(probe).cycle
        if cycle is None:
            return ""
        name, k = self.stiffest
        peak = cycle.peak_force_n(k)
        bound = FORCE_MARGIN * self.force_limit_n
        if peak <= bound:
            return ""
        safe = cycle.safe_feed_mm_s(k, bound)
        if cycle.seek_peak_force_n(k) > bound:
            fix = "lower the seek feed (the bench file's probe settings)"
        elif safe >= 0.05:
            fix = f"use a feed under {math.floor(safe * 20) / 20:g} mm/s"
        else:
            fix = "lower the force threshold"
        return (
            f"At {probe.feed_mm_s:g} mm/s and {probe.force_threshold_n:g} N, a probe on "
            f"{name} ({k:.1f} N/mm) would peak near {peak:.1f} N, "
            + (
                f"over the force limit of {self.force_limit_n:g} N, and will trip it"
                if peak > self.force_limit_n
                else f"within 10 % of the force limit of {self.force_limit_n:g} N, and may trip it"
            )
            + f": {fix}."
        )

    def home(self) -> int:
        """Queue a home job (it clears a latched alarm first)."""
        return self._submit(JobSpec(plan={}, kind="home"), None)

    def calibrate(self) -> int:
        """Queue the camera calibration (needs the calibration target on the bench)."""
        if not self.has_camera:
            raise ControlError("this bench has no camera to calibrate")
        return self._submit(JobSpec(plan={}, kind="calibrate"), None)

    def _active(self) -> int:
        current = self.state.current_job()
        if current is None or current.state not in ACTIVE_STATES:
            raise ControlError("no job is running")
        return current.id

    def pause(self) -> int:
        job_id = self._active()
        self.worker.pause(job_id)
        return job_id

    def resume(self) -> int:
        """Resume the paused job; with none running, continue the last scan if it failed
        for a device, the disk or the link, as a new job of its plan (``continuation``)."""
        current = self.state.current_job()
        if current is not None and current.state in ACTIVE_STATES:
            self.worker.resume(current.id)
            return current.id
        follow = continuation(self.session, model=self.worker.model)
        if follow is None:
            raise ControlError(
                "no job is running, and the last scan did not fail for a device, the disk "
                "or the link (those can be continued)"
            )
        plan = Plan.from_dict(follow.spec.plan)
        job_id = self.session.add_job("scan", follow.spec.to_dict())
        self.state.job_planned(job_id, "scan", plan)
        self.worker.submit(
            Job(
                id=job_id,
                spec=follow.spec,
                start_index=follow.start_index,
                replay_results=follow.replay,
            )
        )
        return job_id

    def cancel(self) -> int:
        """Cancel the running job and every queued one."""
        job_id = self._active()
        _, jobs = self.state.snapshot()
        for view in jobs.values():
            if view.state in ACTIVE_STATES:
                self.worker.cancel(view.id)
        return job_id

    def estop(self) -> None:
        """Stop the bench now (does not wait behind the queue)."""
        self.worker.estop()

    def describe(
        self,
        plan: Plan,
        probe: ProbeSettings | None = None,
        *,
        surface_z_mm: float | None = None,
    ) -> str:
        """The preview's line for ``plan`` with ``probe`` settings (default: the bench
        file's) over a surface at ``surface_z_mm`` (mm; see ``model_for``)."""
        return describe_plan(plan, self.model_for(probe, surface_z_mm=surface_z_mm))


__all__ = [
    "DEFAULT_MAX_DURATION_S",
    "DEFAULT_MAX_PROBES",
    "PLAN_KINDS",
    "ControlError",
    "Controller",
    "MotionModelSource",
    "PlanError",
    "PlanParameters",
    "describe_plan",
    "plan_from_drawing",
    "probe_settings",
]
