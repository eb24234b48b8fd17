"""What a scan has shown so far, kept from the bus's events: jobs, their plans and
progress, every probe with its classification, and the maps they imply.

No viser here: the console's views draw from this state, one view per browser, so a
live scan and a replayed one (fed the stored events) are drawn by the same code.
Thread-safe: the worker's thread applies events while viser's threads read.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from analysis.maps import (
    GridMap,
    MapError,
    interpolate_on,
    interpolated_map,
    level_lines,
    outvoted_probes,
    radial_grid_map,
    spokes_from_plan,
    triangulate,
)
from analysis.planning import Plan
from app.recording.bus import (
    BenchStateChanged,
    Event,
    ForceSamples,
    JobStateChanged,
    ProbeClassified,
    ProbeCompleted,
    ProbeStarted,
    Progress,
)
from hardware.interfaces import AudioClip, ProbeTrace

ACTIVE_STATES = ("queued", "running", "paused")


@dataclass(frozen=True)
class ProbeMark:
    """One finished probe as the console shows it; position in the stage frame, mm."""

    job_id: int
    index: int
    x_mm: float
    y_mm: float
    z_mm: float
    """Where the tool touched (contact), or where it stopped when it never did."""
    stop_reason: str
    features: dict[str, float]
    trace: ProbeTrace | None
    """The recorded trace (``None`` when replayed: loaded from the session on demand)."""
    probe_id: int | None = None
    probabilities: dict[str, float] | None = None
    predicted: str | None = None

    @property
    def key(self) -> tuple[int, int]:
        """(job id, target index): unique within a session."""
        return (self.job_id, self.index)


@dataclass
class JobView:
    """A job as the console shows it."""

    id: int
    kind: str
    state: str = "queued"
    message: str = ""
    plan: Plan | None = None
    done: int = 0
    total: int | None = None
    eta_s: float | None = None
    probing: tuple[float, float] | None = None
    """The target being probed now, mm."""
    plan_z_mm: float = 0.0
    """Height at which to show the planned targets (where the ROI was drawn), mm."""
    target_z_mm: npt.NDArray[np.float64] | None = None
    """(N,) the surface's height at each planned target when it was planned, mm (the
    targets are drawn just above it), or ``None``: at ``plan_z_mm``."""


@dataclass(frozen=True)
class ProbabilityMap:
    """The probability of one class over a job's probed area, and where it is 0.5."""

    class_name: str
    grid: GridMap
    surface_z_mm: npt.NDArray[np.float64]
    """(H, W) height of the probed surface under each grid point, mm."""
    boundary_mm: list[npt.NDArray[np.float64]]
    """Polylines (K, 3) mm on the surface where the probability crosses 0.5."""
    method: str
    """``radial`` (the paper's spokes interpolation) or ``linear`` (Delaunay)."""


Listener = Callable[[str], None]


@dataclass
class ScanState:
    """Jobs and probes of a session as events arrive; ``classes`` of the model, if any."""

    classes: tuple[str, ...] = ()
    focus_class: str = ""
    """The class of interest every browser colours by at first (the scene's boundary
    material, or the plan's boundary class); empty: the first class."""
    jobs: dict[int, JobView] = field(default_factory=dict)
    probes: list[ProbeMark] = field(default_factory=list)
    latest_clip: tuple[tuple[int, int], AudioClip] | None = None
    map_step_mm: float = 0.5
    live_force: tuple[tuple[int, int], np.ndarray, np.ndarray] | None = None
    """The descent in progress (or the last one): (job, index), time (s) from its
    first sample and force (N), for the live force plot."""
    bench: BenchStateChanged | None = None
    """What the bench latched, as last seen (``None``: nothing seen yet)."""
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _listeners: list[Listener] = field(default_factory=list, repr=False)
    _maps: dict[tuple[int, str, int], ProbabilityMap | None] = field(
        default_factory=dict, repr=False
    )

    # -- feeding -------------------------------------------------------------------------

    def subscribe(self, listener: Listener) -> Callable[[], None]:
        """Call ``listener(what)`` after each change; ``what`` is ``jobs``, ``probes``,
        ``progress`` or ``force``. Returns an unsubscribe."""
        with self._lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return unsubscribe

    def _changed(self, what: str) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            listener(what)

    def job_planned(
        self,
        job_id: int,
        kind: str,
        plan: Plan | None,
        *,
        z_mm: float = 0.0,
        target_z_mm: npt.ArrayLike | None = None,
    ) -> None:
        """Record a job's kind and plan (the bus's events do not carry them) and the
        height (mm) its targets are shown at: ``target_z_mm`` (N,) one per target, else
        ``z_mm`` for all."""
        heights = None
        if target_z_mm is not None and plan is not None:
            heights = np.asarray(target_z_mm, dtype=np.float64).reshape(-1)
            if heights.shape != (plan.probe_count,) or not np.isfinite(heights).all():
                heights = None
        with self._lock:
            view = self.jobs.setdefault(job_id, JobView(job_id, kind))
            view.kind, view.plan, view.plan_z_mm = kind, plan, z_mm
            view.target_z_mm = heights
            if plan is not None:
                view.total = plan.probe_count
        self._changed("jobs")

    def apply(self, event: Event) -> None:
        """Take one bus event into the state."""
        what = None
        with self._lock:
            if isinstance(event, JobStateChanged):
                view = self.jobs.setdefault(event.job_id, JobView(event.job_id, "scan"))
                view.state, view.message = event.state, event.message
                if event.state not in ACTIVE_STATES:
                    view.probing = None
                what = "jobs"
            elif isinstance(event, BenchStateChanged):
                self.bench = event
                what = "jobs"
            elif isinstance(event, Progress):
                view = self.jobs.setdefault(event.job_id, JobView(event.job_id, "scan"))
                view.done, view.total, view.eta_s = event.done, event.total, event.eta_s
                what = "progress"
            elif isinstance(event, ForceSamples):
                key = (event.job_id, event.index)
                t = np.asarray(event.sample_time_s, dtype=np.float64)
                f = np.asarray(event.force_n, dtype=np.float64)
                if self.live_force is None or self.live_force[0] != key:
                    self.live_force = (key, t, f)
                else:
                    _, t0, f0 = self.live_force
                    self.live_force = (key, np.concatenate([t0, t]), np.concatenate([f0, f]))
                what = "force"
            elif isinstance(event, ProbeStarted):
                view = self.jobs.setdefault(event.job_id, JobView(event.job_id, "scan"))
                view.probing = (event.x_mm, event.y_mm)
                what = "progress"
            elif isinstance(event, ProbeCompleted):
                self.probes.append(_mark(event))
                if event.clip is not None:
                    self.latest_clip = ((event.job_id, event.index), event.clip)
                what = "probes"
            elif isinstance(event, ProbeClassified):
                for i in range(len(self.probes) - 1, -1, -1):
                    mark = self.probes[i]
                    if mark.job_id == event.job_id and mark.index == event.index:
                        self.probes[i] = replace(
                            mark, probabilities=dict(event.probabilities), predicted=event.predicted
                        )
                        if not self.classes:
                            self.classes = tuple(event.probabilities)
                        what = "probes"
                        break
        if what is not None:
            self._changed(what)

    def add_probe(self, mark: ProbeMark) -> None:
        """Take a finished probe (a replay's, without its trace) into the state."""
        with self._lock:
            self.probes.append(mark)
        self._changed("probes")

    # -- reading -------------------------------------------------------------------------

    def snapshot(self) -> tuple[list[ProbeMark], dict[int, JobView]]:
        """Copies of the probes and jobs, safe to read without the lock."""
        with self._lock:
            return list(self.probes), {k: replace(v) for k, v in self.jobs.items()}

    def current_job(self) -> JobView | None:
        """The running or paused job, else the newest one."""
        with self._lock:
            for view in self.jobs.values():
                if view.state in ("running", "paused"):
                    return replace(view)
            return replace(self.jobs[max(self.jobs)]) if self.jobs else None

    def plan_height(self, job_id: int) -> float:
        """Where job ``job_id``'s targets are drawn: the ROI's height, or once probes
        touched, their median contact height, mm."""
        with self._lock:
            z = [m.z_mm for m in self.probes if m.job_id == job_id and np.isfinite(m.z_mm)]
            if z:
                return float(np.median(z))
            view = self.jobs.get(job_id)
            return view.plan_z_mm if view is not None else 0.0

    def map_job(self) -> int | None:
        """The newest scan job with classified probes (the one the map shows)."""
        with self._lock:
            for mark in reversed(self.probes):
                if mark.probabilities is not None:
                    return mark.job_id
            return None

    def probability_map(self, class_name: str, job_id: int | None = None) -> ProbabilityMap | None:
        """The map of ``class_name`` over ``job_id``'s probes (default: ``map_job``), or
        ``None`` while there are too few classified probes. Cached per probe count."""
        with self._lock:
            job_id = self.map_job() if job_id is None else job_id
            if job_id is None:
                return None
            marks = [
                m
                for m in self.probes
                if m.job_id == job_id
                and m.probabilities is not None
                and class_name in m.probabilities
            ]
            key = (job_id, class_name, len(marks))
            if key in self._maps:
                return self._maps[key]
            view = self.jobs.get(job_id)
            plan = view.plan if view is not None else None
        result = _probability_map(class_name, marks, plan, self.map_step_mm)
        with self._lock:
            self._maps[key] = result
        return result


def _mark(event: ProbeCompleted) -> ProbeMark:
    trace = event.trace
    if trace.contact_index is not None:
        z = float(trace.tool_z_mm[trace.contact_index])
    else:
        z = float(trace.tool_z_mm[-1]) if len(trace.tool_z_mm) else float("nan")
    return ProbeMark(
        job_id=event.job_id,
        index=event.index,
        x_mm=event.x_mm,
        y_mm=event.y_mm,
        z_mm=z,
        stop_reason=trace.stop_reason.value,
        features=dict(event.features),
        trace=trace,
        probe_id=event.probe_id[0] if event.probe_id else None,
    )


def _probability_map(
    class_name: str, marks: list[ProbeMark], plan: Plan | None, step_mm: float
) -> ProbabilityMap | None:
    if len(marks) < 3:
        return None
    xy = np.array([(m.x_mm, m.y_mm) for m in marks])
    p = np.array([m.probabilities[class_name] for m in marks])  # type: ignore[index]
    outvoted = outvoted_probes(xy, [bool(v >= 0.5) for v in p])
    if outvoted:  # misreadings a probe beside them contradicted, as the boundary does
        dropped = set(outvoted)
        marks = [m for k, m in enumerate(marks) if k not in dropped]
        keep = np.setdiff1d(np.arange(p.size), outvoted)
        xy, p = xy[keep], p[keep]
    z = np.array([m.z_mm for m in marks])
    grid, method = None, "linear"
    if plan is not None and plan.kind == "spokes":
        grid = _radial(plan, marks, p, step_mm)
        method = "radial"
    try:
        tri = triangulate(xy)
        if grid is None:
            grid, method = interpolated_map(xy, p, step_mm=step_mm, triangulation=tri), "linear"
        heights = _heights_on(grid, tri, xy, z)
    except MapError:
        return None
    lines = []
    for line in level_lines(grid, 0.5):
        lz = _sample(grid.x_mm, grid.y_mm, heights, line)
        lines.append(np.column_stack([line, lz]))
    return ProbabilityMap(class_name, grid, heights, lines, method)


def _radial(plan: Plan, marks: list[ProbeMark], p: np.ndarray, step_mm: float) -> GridMap | None:
    params: dict[str, Any] = plan.params
    try:
        spoke_of = [int(params["spoke_of_target"][m.index]) for m in marks]
        radius_of = [float(params["radius_of_target_mm"][m.index]) for m in marks]
        angles = list(params["spoke_angles_deg"])
        center = tuple(params["center_xy_mm"])
    except (KeyError, IndexError, TypeError):
        return None
    spokes = [
        s for s in spokes_from_plan(spoke_of, radius_of, angles, p.tolist()) if s.radii_mm.size >= 2
    ]
    if len(spokes) < 2:
        return None
    return radial_grid_map((float(center[0]), float(center[1])), spokes, step_mm=step_mm)


def _heights_on(grid: GridMap, tri: Any, xy: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Probed surface height on the grid: linear inside the probes' hull, nearest outside."""
    from scipy.interpolate import NearestNDInterpolator

    gx, gy = np.meshgrid(grid.x_mm, grid.y_mm)
    inside = interpolate_on(tri, z, grid.x_mm, grid.y_mm)
    if np.isfinite(inside).all():
        return inside
    nearest = NearestNDInterpolator(xy, z)(gx, gy)
    return np.where(np.isfinite(inside), inside, nearest)


def _sample(x: np.ndarray, y: np.ndarray, values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (H, W) grid at points (N, 2); NaN outside it."""
    from scipy.interpolate import RegularGridInterpolator

    if x.size < 2 or y.size < 2:
        return np.full(points.shape[0], float(np.nanmean(values)))
    interpolator = RegularGridInterpolator((y, x), values, bounds_error=False, fill_value=np.nan)
    return interpolator(np.column_stack([points[:, 1], points[:, 0]]))
