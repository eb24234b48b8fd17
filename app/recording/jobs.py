"""Probe jobs: saved descriptions, a queue, and the one worker thread that owns the bench.

A job is data (``JobSpec``: plan, probe settings, model, label), not a callback, so it
can be stored in a session and resumed. The worker runs jobs one at a time; for each
target it moves, probes, computes features and publishes events; it knows nothing of
who listens. Pause, resume and cancel act between probes; ``estop()`` goes straight to
the bench from the caller's thread, not through the queue. Every job ends in a
``finally`` that retracts the probe and records the exit state.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from analysis.features import audio_window, probe_features
from analysis.planning import MotionModel, Plan
from app.bench.tool_mask import ToolVolume, frame_without_tool
from app.bench.wording import alarm_words
from app.recording.bus import (
    BenchStateChanged,
    Event,
    EventBus,
    ForceSamples,
    JobStateChanged,
    KeyframeCaptured,
    ProbeClassified,
    ProbeCompleted,
    ProbeStarted,
    Progress,
)
from app.recording.session import Session, SessionError, write_failure
from hardware.errors import (
    BenchError,
    BenchTimeoutError,
    DeviceDisconnectedError,
    DeviceMissingError,
    ProtocolError,
)
from hardware.interfaces import AudioInput, LiveForce, Motion, ProbeSettings, StopReason

log = logging.getLogger(__name__)


class JobState(str, enum.Enum):
    """Where a job is in its life."""

    QUEUED = "queued"
    RUNNING = "running"
    PAUSED = "paused"
    COMPLETED = "completed"
    CANCELLED = "cancelled"
    FAILED = "failed"
    INTERRUPTED = "interrupted"


JOB_KINDS = ("scan", "home", "calibrate")

CONTINUABLE = (DeviceDisconnectedError, DeviceMissingError, ProtocolError, BenchTimeoutError)
"""Failures of a device or the link that leave the plan sound: once the device is back,
``scan --resume`` runs the remaining targets (so does a full disk, ``SessionError``)."""
FINAL_STATES = {JobState.COMPLETED, JobState.CANCELLED, JobState.FAILED, JobState.INTERRUPTED}


@dataclass(frozen=True)
class CalibrationFinished(Event):
    """A ``calibrate`` job's result: ``calibration`` is an ``app.bench.calibration.Calibration``
    and ``report`` its ``FitReport``."""

    calibration: Any
    report: Any


@dataclass(frozen=True)
class JobSpec:
    """Everything needed to run (or resume) a scan job; JSON-serialisable via ``to_dict``."""

    plan: dict[str, Any]
    """``Plan.to_dict()`` (for ``home``: empty; for ``calibrate``: ``CalibrationPlan``
    fields, empty for the defaults)."""
    probe: ProbeSettings = field(default_factory=ProbeSettings)
    model: str | None = None
    """Path of a trained model to classify each probe with (or ``None``)."""
    label: str | None = None
    """What the user says was probed (e.g. ``tpu``), for training."""
    travel_clearance_mm: float = 5.0
    """Between probes the tool travels this far above the highest contact seen so far
    (never above the safe height; the first probe starts from the safe height)."""
    kind: str = "scan"
    """``scan`` (probe the plan's targets), ``home`` (clear a latched alarm and home) or
    ``calibrate`` (the camera -> stage calibration on the calibration target)."""
    continues: int | None = None
    """The failed job of the same plan whose remaining targets this one probes."""

    def __post_init__(self) -> None:
        if self.kind not in JOB_KINDS:
            raise ValueError(f"unknown job kind {self.kind!r}; one of {', '.join(JOB_KINDS)}")

    def to_dict(self) -> dict[str, Any]:
        """Plain data for the session store."""
        return {
            "kind": self.kind,
            "plan": self.plan,
            "probe": asdict(self.probe),
            "model": self.model,
            "label": self.label,
            "travel_clearance_mm": self.travel_clearance_mm,
        } | ({} if self.continues is None else {"continues": self.continues})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JobSpec:
        """Inverse of ``to_dict``."""
        return cls(
            plan=data["plan"],
            probe=ProbeSettings(**data["probe"]),
            model=data.get("model"),
            label=data.get("label"),
            travel_clearance_mm=float(data.get("travel_clearance_mm", 5.0)),
            kind=str(data.get("kind", "scan")),
            continues=None if data.get("continues") is None else int(data["continues"]),
        )


class JobCancelled(Exception):
    """Raised inside the worker when the running job was cancelled."""


@dataclass
class Job:
    """A job handed to the worker, with its live state and controls."""

    id: int
    spec: JobSpec
    start_index: int = 0
    state: JobState = JobState.QUEUED
    message: str = ""
    done: threading.Event = field(default_factory=threading.Event)
    _pause: threading.Event = field(default_factory=threading.Event)
    _cancel: threading.Event = field(default_factory=threading.Event)
    probes_done: int = 0
    replay_results: list[dict[str, Any]] | None = None
    """On a resume: the recorded result of each finished target (index order), sent to
    the plan instead of ``None`` so an adaptive plan rebuilds its state."""

    def wait(self, timeout: float | None = None) -> JobState:
        """Block until the job has ended; returns its final state."""
        self.done.wait(timeout)
        return self.state


PRIOR_PROBES = 3.0
"""How many measured probes the time model's own per-probe figure weighs as, against the
probe times measured in the job (a job's first probes say little; ten say a lot)."""


KERNELS_WAIT_S = 60.0
"""The longest a job waits for the features' kernels to load (``Worker.warm_up``), s."""


def _load_kernels() -> None:
    from app.bench.kernels import compile_kernels

    started = time.monotonic()
    try:
        compile_kernels()
    except Exception:  # the first probe compiles them instead
        log.exception("could not load the features' kernels ahead of the first probe")
        return
    log.info("the features' kernels are ready (%.1f s)", time.monotonic() - started)


class TimeLeft:
    """A scan job's time left, wall s: the time model's estimate for the targets left
    (the one the console's preview shows), scaled by how long the job's probes took
    against what the model expected of those same probes (the first one comes down from
    the safe height, the later ones from just above the last contact)."""

    def __init__(self, model: MotionModel, targets: Any) -> None:
        """``targets``: (N, 2) mm, the job's targets still to probe, in order."""
        points = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        self.total_s = model.plan_duration_s(points) if len(points) else 0.0
        self._setup_s = model.setup_s / model.speed if model.cycle is not None else 0.0
        self._ends = model.probe_end_times_s(points) - self._setup_s
        """When the model expects each probe to end, wall s after the homing."""
        self._each_s = float(self._ends[-1]) / len(points) if len(points) else 0.0
        self._measured_s = 0.0
        self._count = 0

    def probe_done(self, seconds: float) -> None:
        """One probe took ``seconds`` (wall; from the end of the one before, or from
        the end of the homing for the first)."""
        self._measured_s += max(0.0, float(seconds))
        self._count += 1

    def left_s(self, probes_left: int) -> float:
        """The time to probe ``probes_left`` more targets (and park), s."""
        k = self._count
        if k == 0:
            return self.total_s
        prior = PRIOR_PROBES * self._each_s
        if k <= len(self._ends):
            expected = float(self._ends[k - 1])
            ratio = (self._measured_s + prior) / (expected + prior)
            modelled_left = self.total_s - self._setup_s - expected
            if k + probes_left == len(self._ends):
                return max(0.0, modelled_left) * ratio
        # an adaptive plan left its planned targets: per probe, as measured
        per_probe = (self._measured_s + prior) / (k + PRIOR_PROBES)
        return max(0, probes_left) * per_probe


class Worker:
    """The single thread that commands the bench. Submit jobs; control them by id."""

    def __init__(
        self,
        motion: Motion,
        audio: AudioInput | None,
        bus: EventBus,
        *,
        clock=time.monotonic,
        motion_model: MotionModel | None = None,
        motion_model_for: Callable[[ProbeSettings], MotionModel] | None = None,
        model: Any = None,
        camera: Any = None,
        camera_to_stage: Any = None,
        park_xy_mm: tuple[float, float] | None = None,
        tool_volume: ToolVolume | None = None,
    ) -> None:
        self.motion = motion
        self.tool_volume = tool_volume
        """The end effector's volume: with a calibrated camera its pixels are taken out of
        each keyframe's depth (``app.bench.tool_mask.frame_without_tool``), as out of the live
        cloud."""
        self.park_xy_mm = park_xy_mm
        """Where the tool waits (x, y mm, at the safe height) after a scan job completes or
        is cancelled, out of the camera's view of the samples; ``None``: above the last
        target. A job that fails (an E-stop, an alarm, a fault) leaves the tool where it
        stopped."""
        self.camera = camera
        """An ``hardware.interfaces.Camera``: a keyframe is kept at the start of each job."""
        self.camera_to_stage = camera_to_stage
        self.model = model
        """A trained ``analysis.models.Model`` classifying each probe, or ``None``."""
        self.audio = audio
        self.bus = bus
        self.clock = clock
        self.motion_model = motion_model or MotionModel()
        self.motion_model_for = motion_model_for
        """The bench's time model for a job's probe settings, as it is when the job starts
        (the console's preview uses the same); without it, ``motion_model``."""
        self._queue: queue.Queue[Job | None] = queue.Queue()
        self._jobs: dict[int, Job] = {}
        self._current: Job | None = None
        self._estopped = threading.Event()
        self._bench_lock = threading.Lock()
        """Orders the bench-state readings and the E-stop's own report."""
        self._force = _ForceForwarder(bus, clock)
        if isinstance(motion, LiveForce):
            motion.set_force_listener(self._force)
        self._warming: threading.Thread | None = None
        self._thread = threading.Thread(target=self._run, name="bench-worker", daemon=True)
        self._thread.start()

    # -- control ---------------------------------------------------------------------

    def submit(self, job: Job) -> Job:
        """Queue a job (its id comes from the session)."""
        self._jobs[job.id] = job
        self._publish_state(job, JobState.QUEUED)
        self._queue.put(job)
        return job

    def pause(self, job_id: int) -> None:
        """Hold the job before its next probe."""
        self._jobs[job_id]._pause.set()

    def resume(self, job_id: int) -> None:
        """Let a paused job go on."""
        self._jobs[job_id]._pause.clear()

    def cancel(self, job_id: int) -> None:
        """End the job: a queued one never starts, a running one stops after its probe."""
        job = self._jobs[job_id]
        job._cancel.set()
        job._pause.clear()

    def estop(self) -> None:
        """Stop the bench at once (not through the queue); the running job fails. A
        bench that cannot be reached raises its ``BenchError`` (and is reported as not
        answering)."""
        self._estopped.set()
        reached = False
        try:
            self.motion.estop()
            reached = True
        finally:
            job = self._current
            if job is not None:
                job._cancel.set()
                job._pause.clear()
            with self._bench_lock:  # after any reading the worker took before it
                self.bus.publish(
                    BenchStateChanged(
                        self.clock(),
                        job.id if job is not None else 0,
                        alarm_words("estop") if reached else "",
                        homed=False,
                        connected=reached,
                    ),
                    views_only=True,
                )

    def publish_bench_state(self, job_id: int = 0) -> BenchStateChanged:
        """Ask the bench what it has latched and tell the listeners (on the worker's
        thread, or before it runs a job)."""
        with self._bench_lock:  # an E-stop meanwhile publishes after this reading
            try:
                alarm = self.motion.alarm()
                homed = self.motion.homed
            except DeviceDisconnectedError:
                event = BenchStateChanged(self.clock(), job_id, "", homed=False, connected=False)
            except Exception as error:  # no answer in time, or worse: say so, never guess
                log.warning("the bench's state is unknown: %s", error)
                event = BenchStateChanged(self.clock(), job_id, "", homed=False, connected=False)
            else:
                words = alarm_words(alarm.code) if alarm is not None else ""
                event = BenchStateChanged(self.clock(), job_id, words, homed=homed)
            self.bus.publish(event, views_only=True)
        return event

    def shutdown(self, timeout: float = 10.0) -> None:
        """Finish the running job, drop the queued ones, stop the thread."""
        self._queue.put(None)
        self._thread.join(timeout)

    # -- the thread ------------------------------------------------------------------

    def _publish_state(
        self, job: Job, state: JobState, message: str = "", *, continuable: bool = False
    ) -> None:
        job.state = state
        job.message = message
        event = JobStateChanged(self.clock(), job.id, state.value, message, continuable)
        try:
            self.bus.publish(event)
        except Exception as error:  # the session could not record it: tell the browsers
            log.error("job %d's state %s could not be recorded: %s", job.id, state.value, error)
            self.bus.publish(event, views_only=True)

    def warm_up(self) -> None:
        """Load the features' compiled kernels now, on a thread of their own; the first
        job waits for them (else its first probe does: 1-2 s from numba's cache, 20 s
        cold, and the job's time left is wrong until the next probes). The console calls
        this once its page is served."""
        self._warming = threading.Thread(target=_load_kernels, name="kernels", daemon=True)
        self._warming.start()

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            if job._cancel.is_set():
                self._publish_state(job, JobState.CANCELLED, "cancelled before it started")
                job.done.set()
                continue
            self._current = job
            if self._warming is not None:
                self._warming.join(KERNELS_WAIT_S)
            try:
                self._execute(job)
            except Exception:  # a bug: the worker lives on for the next job
                log.exception("job %d ended with an unexpected error", job.id)
            finally:
                self._current = None
                job.done.set()

    def _wait_if_paused(self, job: Job) -> None:
        if not job._pause.is_set():
            return
        self._publish_state(job, JobState.PAUSED)
        while job._pause.is_set() and not job._cancel.is_set():
            time.sleep(0.05)
        if not job._cancel.is_set():
            self._publish_state(job, JobState.RUNNING, "resumed")

    def _execute(self, job: Job) -> None:
        if job.spec.kind != "scan":
            self._execute_task(job)
            return
        plan = Plan.from_dict(job.spec.plan)
        total = plan.probe_count
        self._publish_state(job, JobState.RUNNING, f"from target {job.start_index}")
        final, message = JobState.COMPLETED, ""
        continuable = False
        try:
            time_left = self._time_left(job, plan)
            if not self.motion.homed:
                self.motion.home()
            if self.camera is not None:
                frame = self._keyframe()
                self.bus.publish(
                    KeyframeCaptured(self.clock(), job.id, frame, self.camera_to_stage)
                )
            steps = plan.steps()
            target = next(steps, None)
            index = 0
            replay = job.replay_results or []
            if job.replay_results is not None and len(replay) < job.start_index:
                raise ValueError(
                    f"resume from target {job.start_index} needs {job.start_index} recorded "
                    f"results, got {len(replay)}"
                )
            while target is not None and index < job.start_index:  # resume: replay done targets
                target = _advance(steps, replay[index] if replay else None)
                index += 1
            highest_contact: float | None = None
            while target is not None:
                if job._cancel.is_set():
                    raise JobCancelled()
                self._wait_if_paused(job)
                if job._cancel.is_set():
                    raise JobCancelled()
                probe_started = time.monotonic()  # after homing, the keyframe, a pause
                result = self._probe_target(job, index, target, highest_contact)
                contact = result.get("contact_z_mm")
                if contact is not None:
                    highest_contact = max(highest_contact or contact, contact)
                job.probes_done += 1
                done = index + 1
                time_left.probe_done(time.monotonic() - probe_started)
                eta = time_left.left_s(total - done)
                self.bus.publish(Progress(self.clock(), job.id, done, total, eta))
                target = _advance(steps, result)
                index += 1
        except JobCancelled:
            if self._estopped.is_set():
                final, message = JobState.FAILED, "E-stop"
            else:
                final, message = JobState.CANCELLED, f"cancelled after {job.probes_done} probes"
        except BenchError as error:
            final = JobState.FAILED
            message = "E-stop" if self._estopped.is_set() else failure_message(error)
            continuable = isinstance(error, CONTINUABLE) and not self._estopped.is_set()
        except SessionError as error:  # a full disk, say: what is committed stays
            log.error("job %d failed: %s", job.id, error)
            final, message = JobState.FAILED, str(error)
            continuable = True
        except Exception as error:  # anything else: record it, never leave the job running
            log.exception("job %d failed", job.id)
            final, message = JobState.FAILED, failure_message(error)
        finally:
            retracted = False
            try:
                if self.motion.alarm() is None:
                    self.motion.retract()
                    retracted = True
            except Exception as error:  # the bench may be gone; the state is still recorded
                log.warning("could not retract after job %d: %s", job.id, error)
            if retracted and final in (JobState.COMPLETED, JobState.CANCELLED):
                final, message = self._park(job, final, message)
            self._estopped.clear()
            self.publish_bench_state(job.id)
            self._publish_state(job, final, message, continuable=continuable)

    def _time_left(self, job: Job, plan: Plan) -> TimeLeft:
        """The job's clock, with its first estimate published (the preview's)."""
        model = (
            self.motion_model_for(job.spec.probe)
            if self.motion_model_for is not None
            else self.motion_model
        )
        left = plan.targets[job.start_index :]
        time_left = TimeLeft(model, left)
        total = plan.probe_count
        self.bus.publish(Progress(self.clock(), job.id, job.start_index, total, time_left.total_s))
        return time_left

    def _keyframe(self) -> Any:
        """The camera's latest frame, without the tool's depth where its pose is known."""
        tip = self.motion.position()
        frame = self.camera.read_latest(max_age_s=2.0)
        if self.tool_volume is None or self.camera_to_stage is None:
            return frame
        return frame_without_tool(frame, self.camera_to_stage, tip.as_array(), self.tool_volume)

    def _park(self, job: Job, final: JobState, message: str) -> tuple[JobState, str]:
        """Move the retracted tool to the park position (X/Y at the safe height); returns
        the job's final state and message (an E-stop while parking fails the job)."""
        if self.park_xy_mm is None or self._estopped.is_set():
            return final, message
        x, y = self.park_xy_mm
        try:
            self.motion.move_to(x, y, self.motion.safe_z_mm)
        except Exception as error:  # the probes are recorded: say so, do not fail the scan
            if self._estopped.is_set():
                return JobState.FAILED, "E-stop"
            log.warning("could not park after job %d: %s", job.id, error)
            note = f"could not park: {failure_message(error)}"
            return final, f"{message}; {note}" if message else note
        if self._estopped.is_set():
            return JobState.FAILED, "E-stop"
        return final, message

    def _execute_task(self, job: Job) -> None:
        """A ``home`` or ``calibrate`` job: one action, the same states and exit record."""
        self._publish_state(job, JobState.RUNNING)
        final, message = JobState.COMPLETED, ""
        try:
            if job.spec.kind == "home":
                alarm = self.motion.alarm()
                if alarm is not None and alarm.code == "force_limit":
                    # the tool may still press into the sample: lift it out first
                    self.motion.relieve()
                if alarm is not None:
                    self.motion.unlock()
                self.motion.home()
                message = "homed"
                if alarm is not None and alarm.code == "force_limit":
                    message = "lifted the tool out of the sample, then homed"
            else:
                message = self._calibrate(job)
        except JobCancelled:
            final = JobState.FAILED if self._estopped.is_set() else JobState.CANCELLED
            message = "E-stop" if self._estopped.is_set() else "cancelled"
        except BenchError as error:
            final = JobState.FAILED
            message = "E-stop" if self._estopped.is_set() else failure_message(error)
        except Exception as error:
            log.exception("job %d (%s) failed", job.id, job.spec.kind)
            final, message = JobState.FAILED, failure_message(error)
        finally:
            try:
                if job.spec.kind == "calibrate" and self.motion.alarm() is None:
                    self.motion.retract()
            except Exception as error:
                log.warning("could not retract after job %d: %s", job.id, error)
            self._estopped.clear()
            self.publish_bench_state(job.id)
            self._publish_state(job, final, message)

    def _calibrate(self, job: Job) -> str:
        from app.bench.calibration import (
            CalibrationError,
            CalibrationPlan,
            CalibrationProgress,
            run_calibration,
        )
        from app.bench.targeting import simulated_targeting

        if self.camera is None:
            raise BenchError("calibration needs a camera, and this bench has none")
        if not self.motion.homed:
            self.motion.home()
        plan = CalibrationPlan(**job.spec.plan) if job.spec.plan else CalibrationPlan()
        started = time.monotonic()

        def progress(update: CalibrationProgress) -> None:
            elapsed = time.monotonic() - started
            eta = elapsed / update.done * (update.total - update.done) if update.done else None
            self.bus.publish(Progress(self.clock(), job.id, update.done, update.total, eta))

        try:
            calibration, report = run_calibration(
                self.motion, self.camera, plan, progress=progress, cancel=job._cancel
            )
        except CalibrationError:
            if job._cancel.is_set():
                raise JobCancelled() from None
            raise
        stats = calibration.statistics
        stats.update(simulated_targeting(self.camera, self.motion, calibration.stage_from_camera))
        self.bus.publish(CalibrationFinished(self.clock(), job.id, calibration, report))
        message = (
            f"calibrated: {stats.get('mean_error_mm', float('nan')):.2f} mm mean error "
            f"over {int(stats.get('n_points', 0))} points"
        )
        if "targeting_sample_p95_mm" in stats:
            message += (
                f"; a click on the samples lands within {stats['targeting_sample_p95_mm']:.2f} mm"
                " (95 %, the simulator's truth)"
            )
        return message

    def _probe_target(
        self, job: Job, index: int, target: tuple[float, float], highest_contact: float | None
    ) -> dict[str, Any]:
        x, y = target
        safe = self.motion.safe_z_mm
        travel = safe
        if highest_contact is not None:
            travel = min(safe, highest_contact + job.spec.travel_clearance_mm)
        self.bus.publish(ProbeStarted(self.clock(), job.id, index, x, y))
        self._force.start(job.id, index)
        here = self.motion.position()
        if travel > here.z_mm:
            self.motion.move_to(here.x_mm, here.y_mm, travel)
        self.motion.move_to(x, y, travel)
        try:
            trace = self.motion.probe(replace(job.spec.probe, start_height_mm=None))
        finally:
            self._force.flush()
        clip = None
        failure: Exception | None = None
        if self.audio is not None:
            t0, t1 = audio_window(trace)
            try:
                clip = self.audio.clip(
                    min(t0, float(trace.time_s[0])), max(t1, float(trace.time_s[-1]))
                )
            except DeviceDisconnectedError as error:  # the force trace is stored first
                failure = error
        features: dict[str, float] = {}
        if trace.contact_index is not None and trace.stop_reason in (
            StopReason.THRESHOLD,
            StopReason.DEPTH_LIMIT,
        ):
            features = probe_features(trace, clip)
        probabilities: dict[str, float] | None = None  # classified first: the plan gets it
        if self.model is not None and features and failure is None:
            try:
                row = self.model.predict_proba([features])[0]
                probabilities = {c: float(p) for c, p in zip(self.model.classes, row)}
            except Exception as error:  # stored first all the same, then the job fails
                failure = error
        completed = ProbeCompleted(self.clock(), job.id, index, x, y, trace, clip, features)
        self.bus.publish(completed)  # the session writer stores it first
        if failure is not None:
            raise failure
        if probabilities is not None:
            self.bus.publish(
                ProbeClassified(
                    self.clock(),
                    job.id,
                    index,
                    probabilities,
                    max(probabilities, key=probabilities.__getitem__),
                    probe_id=completed.probe_id[0] if completed.probe_id else None,
                )
            )
        if self.motion.alarm() is None:
            self.motion.move_to(x, y, travel)
        contact_z = (
            float(trace.tool_z_mm[trace.contact_index]) if trace.contact_index is not None else None
        )
        if trace.stop_reason == StopReason.FORCE_LIMIT:
            raise BenchError(f"force limit tripped at target {index} ({x:.2f}, {y:.2f}) mm")
        return {
            "index": index,
            "x_mm": x,
            "y_mm": y,
            "features": features,
            "probabilities": probabilities,
            "contact_z_mm": contact_z,
            "stop_reason": trace.stop_reason.value,
        }


class _ForceForwarder:
    """Collects live force samples from the bench's thread and publishes them as
    ``ForceSamples`` at most every ``period_s`` (and at the end of each descent)."""

    def __init__(self, bus: EventBus, clock, period_s: float = 0.1) -> None:
        self.bus = bus
        self.clock = clock
        self.period_s = period_s
        self._lock = threading.Lock()
        self._chunks: list[tuple[Any, Any, Any]] = []
        self._job, self._index = 0, -1
        self._last = 0.0

    def start(self, job_id: int, index: int) -> None:
        with self._lock:
            self._job, self._index, self._chunks = job_id, index, []

    def __call__(self, t: Any, z: Any, f: Any) -> None:
        with self._lock:
            self._chunks.append((t, z, f))
            due = time.monotonic() - self._last >= self.period_s
        if due:
            self.flush()

    def flush(self) -> None:
        import numpy as np

        with self._lock:
            chunks, self._chunks = self._chunks, []
            job, index = self._job, self._index
            self._last = time.monotonic()
        if not chunks:
            return
        t, z, f = (np.concatenate([c[k] for c in chunks]) for k in range(3))
        self.bus.publish(ForceSamples(self.clock(), job, index, t, z, f))


def _advance(steps, result):
    try:
        return steps.send(result)
    except StopIteration:
        return None


def failure_message(error: BaseException) -> str:
    """What a failed job says, in the operator's words: a bench's or a session's error is
    its own sentence (each says what happened and what to do); anything else is a fault
    of delineate's, named as such with its type (the log has the traceback)."""
    if isinstance(error, (BenchError, SessionError)):
        return str(error) or "the bench reported a failure without a reason"
    return f"an internal error ({type(error).__name__}: {error}); the log has the details"


class SessionWriter:
    """The critical, first subscriber: every event goes to the session before anyone else."""

    def __init__(self, session: Session, bus: EventBus) -> None:
        self.session = session
        self._unsubscribe = bus.subscribe(self._on_event, priority=1000, critical=True)

    def _on_event(self, event) -> None:
        import sqlite3

        try:
            self._record(event)
        except (sqlite3.Error, OSError) as error:
            raise write_failure(self.session.directory, error) from None

    def _record(self, event) -> None:
        if isinstance(event, ProbeCompleted):
            probe_id = self.session.record_probe(
                event.job_id, event.index, event.trace, event.clip, event.features
            )
            event.probe_id.append(probe_id)
        elif isinstance(event, KeyframeCaptured):
            self.session.record_keyframe(event.job_id, event.frame, event.transform)
        elif isinstance(event, ProbeClassified) and event.probe_id is not None:
            self.session.record_prediction(event.probe_id, event.probabilities, event.predicted)
        elif isinstance(event, JobStateChanged):
            self.session.set_job_state(
                event.job_id, event.state, event.message, continuable=event.continuable
            )

    def close(self) -> None:
        self._unsubscribe()
