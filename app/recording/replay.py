"""A recorded session as a timeline: the state of the scan after any moment, rebuilt by
feeding the stored events into a fresh ``ScanState`` (the state the live console
draws from), so a replay is drawn by exactly the code that draws a live scan.

Opening reads only the event log and the job table; traces, audio and keyframe
images are read when a view asks for them. A session still being written can be
opened, and ``refresh()`` picks up what was added since.
"""

from __future__ import annotations

import bisect
import logging
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from analysis.planning import Plan, PlanError
from app.recording.bus import JobStateChanged, ProbeClassified, Progress
from app.recording.scan_state import ACTIVE_STATES, ProbeMark, ScanState
from app.recording.session import SessionError, SessionReader
from hardware.interfaces import AudioClip, ProbeTrace, RgbdFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Moment:
    """What the scan looked like after ``events`` events (at ``time_s`` from the start)."""

    state: ScanState
    events: int
    time_s: float
    probes: int
    keyframe_id: int | None
    tool_xy_mm: tuple[float, float] | None
    keyframe_tool_mm: tuple[float, float, float] | None = None
    """Where the tool tip was (stage frame, mm) when keyframe ``keyframe_id`` was
    taken, if the session recorded it (``Session.record_keyframe(tool_mm=...)``)."""


class ScanReplay:
    """Stored events (``SessionReader.events`` rows) fed in order into a fresh
    ``ScanState``: the scan as the live console drew it, event by event.

    ``jobs`` are the session's job rows by id, ``plans`` their plans (``None``: none
    stored or unreadable), ``z_of`` a probe event's touch height (mm).
    """

    def __init__(
        self,
        jobs: dict[int, dict[str, Any]],
        plans: dict[int, Plan | None],
        z_of: Callable[[dict[str, Any]], float],
        focus_class: str = "",
    ) -> None:
        """``focus_class``: the class the review colours by at first (``focus_class_of``)."""
        self.jobs = jobs
        self.plans = plans
        self.z_of = z_of
        self.state = ScanState(focus_class=focus_class)
        self.keyframe_id: int | None = None
        self.tool_xy_mm: tuple[float, float] | None = None
        """Where the newest probe was (stage frame, mm)."""
        self.keyframe_tool_mm: tuple[float, float, float] | None = None
        self._index_of: dict[int, tuple[int, int]] = {}
        self._counts: dict[int, int] = {}
        self._seen_jobs: set[int] = set()

    def feed(self, event: dict[str, Any]) -> None:
        """Apply one stored event to ``state``."""
        state = self.state
        kind, payload = event["kind"], event["payload"]
        job_id: int = event["job_id"] if event["job_id"] is not None else 0
        if job_id not in self._seen_jobs and job_id in self.jobs:
            self._seen_jobs.add(job_id)
            job = self.jobs[job_id]
            plan = self.plans.get(job_id)
            state.job_planned(job_id, str(job["spec"].get("kind", job["kind"])), plan)
        if kind == "job_state":
            state.apply(
                JobStateChanged(
                    event["time_s"], job_id, payload["state"], payload.get("message", "")
                )
            )
        elif kind == "probe":
            mark = _mark(event, self.z_of(event))
            self._index_of[event["probe_id"]] = mark.key
            state.add_probe(mark)
            self._counts[job_id] = self._counts.get(job_id, 0) + 1
            plan = self.plans.get(job_id)
            total = plan.probe_count if plan is not None else None
            state.apply(Progress(event["time_s"], job_id, self._counts[job_id], total, None))
            self.tool_xy_mm = (mark.x_mm, mark.y_mm)
        elif kind == "prediction" and event["probe_id"] in self._index_of:
            job, index = self._index_of[event["probe_id"]]
            state.apply(
                ProbeClassified(
                    event["time_s"],
                    job,
                    index,
                    payload["probabilities"],
                    payload["predicted"],
                    probe_id=event["probe_id"],
                )
            )
        elif kind == "keyframe":
            self.keyframe_id = int(payload["keyframe_id"])
            self.keyframe_tool_mm = _point_mm(payload.get("tool_mm"))

    def settle(self) -> None:
        """After the last event: a job the events leave active takes its row's final
        state (a console stopped mid-job records it there, not as an event)."""
        _, views = self.state.snapshot()
        for view in views.values():
            row = self.jobs.get(view.id)
            if view.state in ACTIVE_STATES and row is not None:
                final = str(row.get("state", ""))
                if final and final not in ACTIVE_STATES:
                    self.state.apply(
                        JobStateChanged(0.0, view.id, final, str(row.get("message") or ""))
                    )


def focus_class_of(meta: dict[str, Any], plans: Iterable[Plan | None]) -> str:
    """The class a recorded session is about: an active search's class, else the
    simulated scene's boundary material ("" when neither is known)."""
    for plan in plans:
        if plan is not None and plan.kind == "active" and plan.params.get("class_name"):
            return str(plan.params["class_name"])
    if meta.get("bench") in ("sim", "twin") and meta.get("scene"):
        try:
            from hardware.sim.scene import load_scene

            return str(load_scene(str(meta["scene"])).boundary_of or "")
        except Exception:  # a scene no longer bundled
            return ""
    return ""


class SessionTimeline:
    """The events of one session directory, ready to be scrubbed."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self._reader = SessionReader(self.directory)  # SessionError: missing, foreign, corrupt
        self._lock = threading.Lock()
        try:
            self.meta = self._reader.meta()
            if "schema_version" not in self.meta:
                raise SessionError(
                    f"{self.directory} is not a delineate session (no schema version)"
                )
        except SessionError:
            self._reader.close()
            raise
        except Exception as error:
            self._reader.close()
            raise SessionError(f"{self.directory} is corrupt or not a session: {error}") from None
        self._events: list[dict[str, Any]] = []
        self._jobs: dict[int, dict[str, Any]] = {}
        self._plans: dict[int, Plan | None] = {}
        self._z_cache: dict[int, float] = {}
        self._probe_positions: list[int] = []
        """Event position just after each probe event."""
        self._predictions = 0
        self.focus_class = ""
        """The class the session is about (``focus_class_of``)."""
        self.travel_mm = session_travel_mm(self.meta)
        """The stage's X, Y, Z travel (mm) as the session recorded it; ``None`` for an
        axis it does not say."""
        self.refresh()

    # -- loading -------------------------------------------------------------------------

    def refresh(self) -> int:
        """Read events recorded since the last call (a session still being written);
        returns how many are new."""
        with self._lock:
            last = self._events[-1]["seq"] if self._events else 0
            try:
                new = [e for e in self._reader.events() if e["seq"] > last]
                jobs = {j["id"]: j for j in self._reader.jobs()}
            except Exception as error:
                raise SessionError(f"{self.directory}: cannot read its events: {error}") from None
            for job_id, job in jobs.items():
                if job_id not in self._plans:
                    self._plans[job_id] = plan_of_job(job)
            self._jobs = jobs
            if not self.focus_class:
                self.focus_class = focus_class_of(self.meta, self._plans.values())
            for event in new:
                self._events.append(event)
                if event["kind"] == "probe":
                    self._probe_positions.append(len(self._events))
                elif event["kind"] == "prediction":
                    self._predictions += 1
            return len(new)

    @property
    def event_count(self) -> int:
        return len(self._events)

    @property
    def probe_count(self) -> int:
        return len(self._probe_positions)

    @property
    def classified(self) -> bool:
        """Whether any probe of the session was classified when it was recorded."""
        return self._predictions > 0

    @property
    def start_s(self) -> float:
        return float(self._events[0]["time_s"]) if self._events else 0.0

    @property
    def duration_s(self) -> float:
        """Wall time from the first to the last event, s."""
        return float(self._events[-1]["time_s"]) - self.start_s if self._events else 0.0

    # -- positions -----------------------------------------------------------------------

    def position_of_probe(self, k: int) -> int:
        """Events up to and including the k-th probe's classification (k probes shown);
        ``k`` is clipped to 0..probe_count."""
        k = max(0, min(int(k), self.probe_count))
        if k == 0:
            return self._probe_positions[0] - 1 if self._probe_positions else len(self._events)
        end = self._probe_positions[k] - 1 if k < self.probe_count else len(self._events)
        return end

    def position_at(self, time_s: float) -> int:
        """Events recorded up to ``time_s`` seconds after the first."""
        times = [e["time_s"] for e in self._events]
        return bisect.bisect_right(times, self.start_s + float(time_s))

    def moment(self, position: int) -> Moment:
        """The scan after the first ``position`` events."""
        position = max(0, min(int(position), len(self._events)))
        replay = ScanReplay(self._jobs, self._plans, self._z, self.focus_class)
        for event in self._events[:position]:
            replay.feed(event)
        if position == len(self._events):
            replay.settle()
        time_s = float(self._events[position - 1]["time_s"]) - self.start_s if position else 0.0
        probes = bisect.bisect_right(self._probe_positions, position)
        return Moment(
            replay.state,
            position,
            time_s,
            probes,
            replay.keyframe_id,
            replay.tool_xy_mm,
            replay.keyframe_tool_mm,
        )

    def _z(self, event: dict[str, Any]) -> float:
        """The probe's touch height, mm: from the event, or (sessions recorded before it
        was logged) from its trace, read once."""
        z = event["payload"].get("z_mm")
        if z is not None:
            return float(z)
        probe_id = event["probe_id"]
        if probe_id not in self._z_cache:
            try:
                with self._lock:
                    trace = self._reader.trace(probe_id)
                at = trace.contact_index if trace.contact_index is not None else -1
                self._z_cache[probe_id] = float(trace.tool_z_mm[at])
            except (SessionError, IndexError):
                self._z_cache[probe_id] = 0.0
        return self._z_cache[probe_id]

    # -- blobs on demand -----------------------------------------------------------------

    def trace(self, mark: ProbeMark) -> ProbeTrace | None:
        if mark.probe_id is None:
            return None
        with self._lock:
            return self._reader.trace(mark.probe_id)

    def clip(self, mark: ProbeMark) -> AudioClip | None:
        if mark.probe_id is None:
            return None
        with self._lock:
            return self._reader.clip(mark.probe_id)

    def keyframe(self, keyframe_id: int) -> tuple[RgbdFrame, np.ndarray]:
        with self._lock:
            return self._reader.keyframe(keyframe_id)

    def close(self) -> None:
        with self._lock:
            self._reader.close()


def _positive(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if np.isfinite(number) and number > 0 else None


def _point_mm(value: Any) -> tuple[float, float, float] | None:
    """A stored (x, y, z) mm, or ``None`` if it is missing or not three finite numbers."""
    try:
        x, y, z = (float(v) for v in value)
    except (TypeError, ValueError):
        return None
    return (x, y, z) if np.isfinite([x, y, z]).all() else None


def session_travel_mm(meta: dict[str, Any]) -> tuple[float | None, float | None, float | None]:
    """The stage's X, Y and Z travel (mm) a session's metadata tells, axis by axis
    (``None`` where it says nothing), from the first that has it: ``travel_mm``
    ([x, y, z]), ``workspace_mm`` (the X and Y workspace ``delineate scan`` stores: its
    upper ends), ``firmware_settings`` (``travel_x``, ``travel_y``, ``travel_z`` of the
    real bench), and on the simulated bench the scene's stage."""
    axes: list[float | None] = [None, None, None]

    def offer(values: list[Any]) -> None:
        for k, value in enumerate(values):
            if axes[k] is None:
                axes[k] = _positive(value)

    explicit = meta.get("travel_mm")
    if isinstance(explicit, list | tuple) and len(explicit) == 3:
        offer(list(explicit))
    workspace = meta.get("workspace_mm")
    if isinstance(workspace, dict):
        ends = []
        for name in ("x", "y"):
            span = workspace.get(name)
            ends.append(span[-1] if isinstance(span, list | tuple) and span else None)
        offer([*ends, None])
    settings = meta.get("firmware_settings")
    if isinstance(settings, dict):
        offer([settings.get(f"travel_{name}") for name in "xyz"])
    if None in axes and meta.get("bench") in ("sim", "twin") and meta.get("scene"):
        from hardware.errors import SceneError
        from hardware.sim.scene import load_scene

        try:
            offer(list(load_scene(str(meta["scene"])).stage.travel_mm))
        except (SceneError, OSError, ValueError) as error:
            log.info("the session's scene %r gives no stage travel: %s", meta["scene"], error)
    return axes[0], axes[1], axes[2]


def plan_of_job(job: dict[str, Any]) -> Plan | None:
    """The plan a stored scan job ran (``None``: another kind of job, or none readable)."""
    plan = job["spec"].get("plan")
    if not plan or job["spec"].get("kind", "scan") != "scan":
        return None
    try:
        return Plan.from_dict(plan)
    except PlanError:
        return None


def _mark(event: dict[str, Any], z_mm: float) -> ProbeMark:
    payload = event["payload"]
    return ProbeMark(
        job_id=int(event["job_id"]),
        index=int(payload["index"]),
        x_mm=float(payload["x_mm"]),
        y_mm=float(payload["y_mm"]),
        z_mm=z_mm,
        stop_reason=str(payload["stop_reason"]),
        features=dict(payload.get("features") or {}),
        trace=None,
        probe_id=event["probe_id"],
    )
