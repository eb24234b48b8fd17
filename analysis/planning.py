"""Probe plans: where the bench probes, in what order, and how long it will take.

Frame and units: the stage frame, millimetres, X and Y along the stages. A target is
an (x, y) point in mm; a plan's targets are an (N, 2) array in probing order. The
default workspace is 0..200 mm in X and Y with a resolution of one X/Y step
(1/320 mm).

Plan kinds (each builder validates its geometry and the workspace, raising
``PlanError``, and records its arguments in ``Plan.params``):

* ``raster``: an n x m grid centred on a point, probed row by row in alternating
  direction (boustrophedon). The paper's default is 10 x 10 at 1 mm.
* ``spokes``: the paper's vision-guided boundary search. Rays at equal angles from
  the centre of a region of interest (ROI) polygon, sampled every step out to the
  ROI edge plus a margin.
* ``polyline``: stations at equal arc length along a polyline, optionally as a pair
  of points straddling it at +/- an offset along the local normal.

New kinds register with ``@register_plan("name")`` and are built by name with
``build_plan(kind, **params)``. A kind whose targets are not fixed in advance (an adaptive
plan, like ``active`` in ``analysis.active``) is a ``Plan`` subclass with its own
``steps()``, registered with ``@register_plan_class("name")`` so that ``Plan.from_dict``
rebuilds a saved plan of that kind as its class. Plan modules outside this package are
found by ``load_plugins``: the modules named by the ``delineate.plans`` entry point group
of any installed distribution, and those listed in the ``DELINEATE_PLUGINS`` environment
variable (comma-separated module names); see docs/EXTENDING.md.

The step protocol (what the worker runs)::

    gen = plan.steps()
    target = next(gen)                  # the first (x, y) target, mm
    while True:
        result = probe_at(target)       # whatever the worker records for one probe
        try:
            target = gen.send(result)   # the next target, chosen after seeing the result
        except StopIteration:
            break                       # the plan is complete

The worker calls ``next(gen)`` for the first target, then ``gen.send(result)`` after
every probe, and stops at ``StopIteration``. Static plans ignore the results; an
adaptive plan may choose its next target from them, so the worker must always send
the result of the probe it just made. To resume a saved job, rebuild the plan with
``Plan.from_dict`` and replay the recorded results the same way (``next``, then one
``send`` per finished probe): the generator then yields the first target not yet
probed.

One module because the plan kinds, their registry and the step protocol are the one
contract a plan plug-in is written against (docs/EXTENDING.md).
"""

from __future__ import annotations

import copy
import importlib
import inspect
import logging
import math
import os
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import LineString, MultiPoint, Point, Polygon

MIN_ROI_AREA_MM2 = 1e-6
_LENGTH_TOL_MM = 1e-9


class PlanError(ValueError):
    """A plan cannot be built or run as asked (the message says what and where)."""


@dataclass(frozen=True)
class Workspace:
    """Where the X/Y stages can probe: inclusive ranges (mm) and one stage step (mm)."""

    x_mm: tuple[float, float] = (0.0, 200.0)
    y_mm: tuple[float, float] = (0.0, 200.0)
    resolution_mm: float = 1.0 / 320.0

    def __post_init__(self) -> None:
        for name, (lo, hi) in (("X", self.x_mm), ("Y", self.y_mm)):
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
                raise PlanError(f"workspace: {name} range {lo:g}..{hi:g} mm is empty")
        if not math.isfinite(self.resolution_mm) or self.resolution_mm <= 0:
            raise PlanError(
                f"workspace: resolution {self.resolution_mm:g} mm must be a positive number"
            )

    def outside(self, x_mm: float, y_mm: float) -> str | None:
        """Why (x, y) mm is not a reachable target, or ``None`` when it is inside."""
        if not (math.isfinite(x_mm) and math.isfinite(y_mm)):
            return "is not a finite point"
        ranges = []
        for name, value, (lo, hi) in (("X", x_mm, self.x_mm), ("Y", y_mm, self.y_mm)):
            if value < lo - _LENGTH_TOL_MM or value > hi + _LENGTH_TOL_MM:
                ranges.append(f"{name} {lo:g}..{hi:g} mm")
        if ranges:
            return "is outside the workspace " + " and ".join(ranges)
        return None


def _axis_times_s(distance_mm: np.ndarray, rate_mm_s: float, accel_mm_s2: float) -> np.ndarray:
    """Trapezoidal (triangular when short) profile time of one axis per distance, s."""
    d = np.abs(distance_mm)
    full = d / rate_mm_s + rate_mm_s / accel_mm_s2
    short = 2.0 * np.sqrt(d / accel_mm_s2)
    return np.where(d >= rate_mm_s * rate_mm_s / accel_mm_s2, full, short)


SiteLookup = Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]]
"""A per-target expectation: stage-frame (x, y) targets (N, 2) mm -> (N,) values."""

NOMINAL_SURFACE_Z_MM = 10.0
"""The surface a probe cycle expects when nothing better is known: a 10 mm sample, mm."""
NOMINAL_STIFFNESS_N_PER_MM = 10.0
"""The stiffness a probe cycle expects when nothing better is known (a printed lattice
through the bench), N/mm."""


def _axis_time_s(distance_mm: float, rate_mm_s: float, accel_mm_s2: float) -> float:
    """``_axis_times_s`` for one distance, s."""
    d = abs(distance_mm)
    if d >= rate_mm_s * rate_mm_s / accel_mm_s2:
        return d / rate_mm_s + rate_mm_s / accel_mm_s2
    return 2.0 * math.sqrt(d / accel_mm_s2)


def _site_values(value: float | SiteLookup, targets: np.ndarray, name: str) -> np.ndarray:
    if not callable(value):
        return np.full(targets.shape[0], float(value))
    out = np.asarray(value(targets), dtype=np.float64).reshape(-1)
    if out.shape != (targets.shape[0],):
        raise PlanError(
            f"motion model: the {name} lookup returned {out.shape[0]} values "
            f"for {targets.shape[0]} targets"
        )
    return out


@dataclass(frozen=True)
class ProbeCycle:
    """What the bench's Z axis does at each target, for timing (mm, mm/s, mm/s², N, s).

    It follows the worker and the guarded probe (``hardware.interfaces.ProbeSettings``):
    lift to the travel height if the next target needs a higher one; after the X/Y move,
    seek the surface at ``seek_feed_mm_s`` (stopping ``stop_lag_s`` of travel plus the
    deceleration past the contact), back off ``backoff_mm`` at the Z rate, descend again
    at ``feed_mm_s`` until the force reaches ``force_threshold_n`` (``force_threshold_n``
    / stiffness below the surface) or ``depth_limit_mm`` below the contact, decelerate,
    dwell ``dwell_s``, wait for the audio window (``audio_after_stop_s`` past the stop)
    and retract to the travel height. The first probe of a job starts from the safe
    height; afterwards the tool travels ``travel_clearance_mm`` above the highest contact
    so far (never above ``safe_z_mm``). A target whose surface is below ``min_z_mm`` is
    not reached: the seek ends there without contact.

    ``surface_z_mm`` (the height the tool meets at a target, stage frame) and
    ``stiffness_n_per_mm`` (what it presses, the bench's compliance included) are the
    expectation at every target: one number, or a ``SiteLookup`` from targets to values
    (the simulated scene's surface, say).
    """

    seek_feed_mm_s: float = 4.0
    feed_mm_s: float = 1.0
    backoff_mm: float = 1.0
    depth_limit_mm: float = 10.0
    dwell_s: float = 0.2
    contact_threshold_n: float = 0.05
    force_threshold_n: float = 1.0
    travel_clearance_mm: float = 5.0
    z_rate_mm_s: float = 10.0
    z_accel_mm_s2: float = 200.0
    safe_z_mm: float = 60.0
    min_z_mm: float = 0.5
    stop_lag_s: float = 1.0 / (2.0 * math.pi * 42.2) + 1e-3
    """Time from the force crossing a threshold to the stop command (the sensor's filter
    and one sample), s."""
    audio_after_stop_s: float = 0.0
    """The audio window ends this long after the descent's stop; the worker waits for
    it when that is later than the end of the dwell (0: the audio is there at once)."""
    surface_z_mm: float | SiteLookup = NOMINAL_SURFACE_Z_MM
    stiffness_n_per_mm: float | SiteLookup = NOMINAL_STIFFNESS_N_PER_MM

    def __post_init__(self) -> None:
        positive = (
            "seek_feed_mm_s",
            "feed_mm_s",
            "depth_limit_mm",
            "force_threshold_n",
            "contact_threshold_n",
            "z_rate_mm_s",
            "z_accel_mm_s2",
            "safe_z_mm",
        )
        for name in positive:
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise PlanError(f"probe cycle: {name} must be a positive number, got {value:g}")
        for name in ("backoff_mm", "dwell_s", "travel_clearance_mm", "min_z_mm"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise PlanError(f"probe cycle: {name} must be >= 0, got {value:g}")
        for name in ("stop_lag_s", "audio_after_stop_s"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise PlanError(f"probe cycle: {name} must be >= 0 s, got {value:g}")
        for name in ("surface_z_mm", "stiffness_n_per_mm"):
            value = getattr(self, name)
            if not callable(value) and not math.isfinite(value):
                raise PlanError(f"probe cycle: {name} must be finite or a lookup, got {value}")
        stiffness = self.stiffness_n_per_mm
        if not callable(stiffness) and stiffness <= 0:
            raise PlanError(f"probe cycle: stiffness_n_per_mm must be > 0, got {stiffness:g}")

    def z_feed_s(self, distance_mm: float, feed_mm_s: float) -> float:
        """A guarded Z segment (seek, back-off) of ``distance_mm`` at ``feed_mm_s``: cruise
        plus one ramp (as the bench times it), s."""
        if distance_mm <= 0:
            return 0.0
        v = min(feed_mm_s, self.z_rate_mm_s)
        return distance_mm / v + v / self.z_accel_mm_s2

    def z_move_s(self, distance_mm: float) -> float:
        """A Z move at the Z rate (trapezoidal, triangular when short), s."""
        return _axis_time_s(distance_mm, self.z_rate_mm_s, self.z_accel_mm_s2)

    def probe_s(self, start_z_mm: float, surface_z_mm: float, stiffness_n_per_mm: float) -> float:
        """One guarded probe from ``start_z_mm`` over a surface at ``surface_z_mm`` of
        ``stiffness_n_per_mm``, until the tool stops (seek, back-off, recorded descent,
        dwell, the wait for the audio), s."""
        return self._probe(start_z_mm, surface_z_mm, stiffness_n_per_mm)[0]

    def recorded_s(
        self, start_z_mm: float, surface_z_mm: float, stiffness_n_per_mm: float
    ) -> float:
        """How long the probe's recorded descent lasts (the trace: from the back-off to
        the end of the dwell; 0 without contact), s."""
        return self._probe(start_z_mm, surface_z_mm, stiffness_n_per_mm)[3]

    def _probe(
        self, start_z_mm: float, surface_z_mm: float, stiffness_n_per_mm: float
    ) -> tuple[float, float | None, float, float]:
        """(time s, contact height mm or ``None``, height where the tool stops mm,
        recorded time s)."""
        a = self.z_accel_mm_s2
        v_seek = min(self.seek_feed_mm_s, self.z_rate_mm_s)
        contact = surface_z_mm - self.contact_threshold_n / stiffness_n_per_mm
        if contact < self.min_z_mm:
            bottom = self.min_z_mm
            return self.z_feed_s(start_z_mm - bottom, v_seek), None, bottom, 0.0
        contact = min(contact, start_z_mm)  # already touching: no seek
        overshoot = v_seek * self.stop_lag_s + v_seek * v_seek / (2.0 * a)
        seek = self.z_feed_s(start_z_mm - (contact - overshoot), v_seek)
        start = contact + self.backoff_mm
        backoff = self.z_feed_s(start - (contact - overshoot), self.z_rate_mm_s)
        v = min(self.feed_mm_s, self.z_rate_mm_s)
        press = (self.force_threshold_n - self.contact_threshold_n) / stiffness_n_per_mm
        press = min(press, self.depth_limit_mm, contact - self.min_z_mm)
        travel = start - contact + press + v * self.stop_lag_s
        ramp = v / a
        if travel >= 0.5 * v * ramp:
            to_stop = travel / v + 0.5 * ramp
        else:
            to_stop = math.sqrt(2.0 * travel / a)
        decel = ramp
        wait = max(0.0, self.audio_after_stop_s - decel - self.dwell_s)
        stop_z = contact - press - v * self.stop_lag_s - 0.5 * v * ramp
        recorded = to_stop + decel + self.dwell_s
        return seek + backoff + recorded + wait, contact, stop_z, recorded

    def overshoot_mm(self, feed_mm_s: float) -> float:
        """How far the tool goes past a force threshold at ``feed_mm_s`` before it stops:
        ``stop_lag_s`` of travel, then the deceleration, mm."""
        v = min(feed_mm_s, self.z_rate_mm_s)
        return v * self.stop_lag_s + v * v / (2.0 * self.z_accel_mm_s2)

    def seek_peak_force_n(self, stiffness_n_per_mm: float) -> float:
        """The force at the end of the seek into ``stiffness_n_per_mm``: the contact
        threshold plus the overshoot at the seek feed, N."""
        overshoot = self.overshoot_mm(self.seek_feed_mm_s)
        return self.contact_threshold_n + stiffness_n_per_mm * overshoot

    def peak_force_n(self, stiffness_n_per_mm: float) -> float:
        """The highest force of a probe into ``stiffness_n_per_mm``: the threshold it
        stops at plus the overshoot's share (the seek's, stopping at the contact
        threshold, or the descent's), N."""
        press = self.force_threshold_n + stiffness_n_per_mm * self.overshoot_mm(self.feed_mm_s)
        return max(self.seek_peak_force_n(stiffness_n_per_mm), press)

    def safe_feed_mm_s(self, stiffness_n_per_mm: float, limit_n: float) -> float:
        """The fastest descent feed whose peak force into ``stiffness_n_per_mm`` stays
        under ``limit_n``, mm/s (0: the threshold alone reaches it)."""
        room_mm = (limit_n - self.force_threshold_n) / stiffness_n_per_mm
        if room_mm <= 0:
            return 0.0
        a, lag = self.z_accel_mm_s2, self.stop_lag_s
        # v lag + v^2 / (2 a) = room
        return float(a * (-lag + math.sqrt(lag * lag + 2.0 * room_mm / a)))

    def steady_s(self) -> float:
        """One cycle from the travel height back to it, without the X/Y move, over the
        expected surface and stiffness (``NOMINAL_SURFACE_Z_MM`` and
        ``NOMINAL_STIFFNESS_N_PER_MM`` in place of a lookup), s."""
        surface = self.surface_z_mm if not callable(self.surface_z_mm) else NOMINAL_SURFACE_Z_MM
        stiffness = self.stiffness_n_per_mm
        if callable(stiffness):
            stiffness = NOMINAL_STIFFNESS_N_PER_MM
        travel = min(self.safe_z_mm, surface + self.travel_clearance_mm)
        seconds, _contact, stop, _recorded = self._probe(travel, surface, stiffness)
        return seconds + self.z_move_s(travel - stop)


@dataclass(frozen=True)
class MotionModel:
    """Time model of a job on a bench: the X/Y stages, the probe cycle and the clock.

    Each X/Y axis follows its own trapezoidal velocity profile (rate mm/s, acceleration
    mm/s²); the axes start together and the slower one sets the move time.

    Without a ``cycle`` every probe costs ``probe_s`` (bench seconds) and the moves are
    the straight ones between consecutive targets. With a ``cycle`` (``ProbeCycle``:
    the probe settings, the Z axis and what the tool is expected to meet), a job is
    timed as the worker runs it: ``setup_s`` (homing, when the stage is not homed), the
    move from ``start_xy_mm`` at the safe height to the first target, at each target the
    lift, the X/Y move at the travel height (with the Z axis, on a coordinated move) and
    the probe cycle; after the last one the lift to the safe height and the move to
    ``park_xy_mm``. ``probe_s`` is then derived: the cycle at a typical target
    (``ProbeCycle.steady_s``), and a value given with a cycle is replaced.

    The clock: a bench's own time (``bench_duration_s``) passes ``speed`` times faster
    than the wall clock (a simulated bench in real time at ``speed``; 1 for a real bench
    and for a headless simulator, whose estimate is in simulated seconds), and each probe
    costs the host wall time on top that no motion overlaps (features, classification,
    the session's commit; on a simulated bench, the simulation itself): ``host_s`` per
    probe and ``host_s_per_recorded_s`` per second of its recorded descent (with a
    cycle), so a job takes ``bench_duration_s / speed + probes * host_s + recorded *
    host_s_per_recorded_s`` wall seconds (``plan_duration_s``).
    """

    xy_rate_mm_s: float = 25.0
    xy_accel_mm_s2: float = 200.0
    probe_s: float = 3.7
    cycle: ProbeCycle | None = None
    speed: float = 1.0
    """Bench seconds per wall second."""
    host_s: float = 0.0
    """Wall seconds of host work per probe, not overlapped with motion."""
    host_s_per_recorded_s: float = 0.0
    """Wall seconds of host work per second of recorded descent (the trace and its audio
    to compute, store and, on a simulated bench, simulate)."""
    setup_s: float = 0.0
    """Bench seconds before the first move (homing an unhomed stage)."""
    start_xy_mm: tuple[float, float] | None = None
    """Where the tool is (at the safe height) when the job starts; ``None``: above the
    first target."""
    park_xy_mm: tuple[float, float] | None = None
    """Where the tool goes (at the safe height) after the last probe; ``None``: it stays
    above the last target."""

    def __post_init__(self) -> None:
        for name in ("xy_rate_mm_s", "xy_accel_mm_s2", "speed"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise PlanError(f"motion model: {name} must be a positive number, got {value:g}")
        for name in ("probe_s", "host_s", "host_s_per_recorded_s", "setup_s"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise PlanError(f"motion model: {name} must be >= 0 s, got {value:g}")
        for name in ("start_xy_mm", "park_xy_mm"):
            point = getattr(self, name)
            if point is not None:
                xy = tuple(float(v) for v in point)
                if len(xy) != 2 or not all(math.isfinite(v) for v in xy):
                    raise PlanError(f"motion model: {name} must be an (x, y) point, got {point}")
                object.__setattr__(self, name, xy)
        if self.cycle is not None:
            object.__setattr__(self, "probe_s", self.cycle.steady_s())

    def move_time_s(self, a: npt.ArrayLike, b: npt.ArrayLike) -> float:
        """Time of the straight move from (x, y) ``a`` to (x, y) ``b`` (mm), s."""
        delta = np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64)
        if delta.shape != (2,):
            raise PlanError(
                f"motion model: a move needs two (x, y) points, got shape {delta.shape}"
            )
        return float(_axis_times_s(delta, self.xy_rate_mm_s, self.xy_accel_mm_s2).max())

    def plan_duration_s(
        self, targets: npt.ArrayLike, *, moves_s: npt.ArrayLike | None = None
    ) -> float:
        """Wall time of a job probing ``targets`` ((N, 2) mm, in order), s:
        ``bench_duration_s / speed`` plus the host's share (see the class)."""
        points = _as_points("motion model", "targets", targets, allow_empty=True)
        if points.shape[0] == 0:
            return 0.0
        bench, recorded = self._timeline(points, moves_s)
        host = self.host_s * points.shape[0] + self.host_s_per_recorded_s * recorded
        return bench / self.speed + host

    def bench_duration_s(
        self, targets: npt.ArrayLike, *, moves_s: npt.ArrayLike | None = None
    ) -> float:
        """The bench's own time for a job probing ``targets`` ((N, 2) mm, in order), s.

        ``moves_s``: the X/Y move time before each target but the first ((N - 1,) s),
        instead of the straight moves between consecutive targets (an adaptive plan's
        typical move). Without a ``cycle``: the moves plus ``probe_s`` per target."""
        points = _as_points("motion model", "targets", targets, allow_empty=True)
        if points.shape[0] == 0:
            return 0.0
        return self._timeline(points, moves_s)[0]

    def probe_end_times_s(self, targets: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """(N,) wall seconds from a job's start (homing included) at which each of its
        probes at ``targets`` ((N, 2) mm, in order) ends; the lift and the park after the
        last one are not included (``plan_duration_s`` includes them)."""
        points = _as_points("motion model", "targets", targets, allow_empty=True)
        n = points.shape[0]
        if n == 0:
            return np.zeros(0)
        times = _axis_times_s(np.diff(points, axis=0), self.xy_rate_mm_s, self.xy_accel_mm_s2)
        xy = times.max(axis=1) if times.size else np.zeros(0)
        if self.cycle is None:
            bench = np.cumsum(np.concatenate([[0.0], xy]) + self.probe_s)
            return bench / self.speed + self.host_s * np.arange(1, n + 1)
        ends: list[float] = []
        self._cycle_duration_s(points, xy, ends=ends)
        return np.asarray(ends, dtype=np.float64)

    def _timeline(self, points: np.ndarray, moves_s: npt.ArrayLike | None) -> tuple[float, float]:
        """(the bench's time s, the recorded descents' time s) of a job at ``points``."""
        n = points.shape[0]
        if moves_s is None:
            times = _axis_times_s(np.diff(points, axis=0), self.xy_rate_mm_s, self.xy_accel_mm_s2)
            xy = times.max(axis=1) if times.size else np.zeros(0)
        else:
            xy = np.asarray(moves_s, dtype=np.float64).reshape(-1)
            if xy.shape != (n - 1,) or not np.all(np.isfinite(xy)) or np.any(xy < 0):
                raise PlanError(
                    f"motion model: moves_s must be {n - 1} non-negative move times, "
                    f"got {np.asarray(moves_s).shape}"
                )
        if self.cycle is None:
            return float(xy.sum()) + self.probe_s * n, 0.0
        return self._cycle_duration_s(points, xy)

    def _cycle_duration_s(
        self, points: np.ndarray, xy_s: np.ndarray, *, ends: list[float] | None = None
    ) -> tuple[float, float]:
        """(bench s, recorded s) of the job; ``ends`` gets each probe's end in wall s."""
        cycle = self.cycle
        assert cycle is not None
        surface = _site_values(cycle.surface_z_mm, points, "surface_z_mm")
        stiffness = _site_values(cycle.stiffness_n_per_mm, points, "stiffness_n_per_mm")
        if np.any(~np.isfinite(stiffness) | (stiffness <= 0)):
            raise PlanError("motion model: the stiffness lookup returned a value <= 0")
        safe = cycle.safe_z_mm
        total = self.setup_s
        if self.start_xy_mm is not None:
            total += self.move_time_s(self.start_xy_mm, points[0])
        z = safe
        highest: float | None = None
        recorded = 0.0
        for i in range(points.shape[0]):
            travel = safe if highest is None else min(safe, highest + cycle.travel_clearance_mm)
            if travel > z:
                total += cycle.z_move_s(travel - z)
                z = travel
            if i > 0:
                total += max(float(xy_s[i - 1]), cycle.z_move_s(z - travel))
            seconds, contact, stop, trace_s = cycle._probe(
                travel, float(surface[i]), float(stiffness[i])
            )
            total += seconds + cycle.z_move_s(travel - stop)
            recorded += trace_s
            if ends is not None:
                host = self.host_s * (i + 1) + self.host_s_per_recorded_s * recorded
                ends.append(total / self.speed + host)
            z = travel
            if contact is not None:
                highest = contact if highest is None else max(highest, contact)
        total += cycle.z_move_s(safe - z)
        if self.park_xy_mm is not None:
            total += self.move_time_s(points[-1], self.park_xy_mm)
        return total, recorded


@dataclass(frozen=True, eq=False, repr=False)
class Plan:
    """A probe plan: its kind, how it was made, and its targets in probing order.

    ``params`` is JSON-serialisable (floats, ints, strings, lists, dicts) and records the
    builder's arguments plus per-target bookkeeping. ``targets`` is a read-only (N, 2)
    float array of (x, y) mm in the stage frame. Plans compare equal when kind, params
    and targets are equal.
    """

    kind: str
    params: dict[str, Any] = field(default_factory=dict)
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        points = _as_points(self.kind, "targets", self.targets, allow_empty=True).copy()
        points.flags.writeable = False
        object.__setattr__(self, "targets", points)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Plan):
            return NotImplemented
        return (
            self.kind == other.kind
            and self.params == other.params
            and np.array_equal(self.targets, other.targets)
        )

    def __repr__(self) -> str:
        return f"Plan(kind={self.kind!r}, probe_count={self.probe_count})"

    @property
    def probe_count(self) -> int:
        """Number of targets (one probe each)."""
        return int(self.targets.shape[0])

    def estimated_duration_s(self, model: MotionModel = MotionModel()) -> float:
        """Wall time of the job with ``model`` (``MotionModel.plan_duration_s``), s."""
        return model.plan_duration_s(self.targets)

    def travel_mm(self) -> float:
        """Length of the straight path through the targets in order, mm."""
        if self.probe_count < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.targets, axis=0), axis=1).sum())

    def validate(self, workspace: Workspace = Workspace()) -> None:
        """Raise ``PlanError`` naming the first target (index, x, y) outside ``workspace``."""
        for index, (x, y) in enumerate(self.targets):
            why = workspace.outside(float(x), float(y))
            if why is not None:
                raise PlanError(f"{self.kind}: target {index} at ({x:.2f}, {y:.2f}) mm {why}")

    def steps(self) -> Generator[tuple[float, float], object, None]:
        """Targets one at a time as (x, y) mm; accepts each probe's result via ``send``.

        See the module docstring for the protocol. A static plan ignores the results.
        """
        for x, y in self.targets:
            _ = yield (float(x), float(y))

    def to_dict(self) -> dict[str, Any]:
        """``{"kind", "params", "targets"}`` with targets as nested lists of floats (JSON-ready)."""
        return {
            "kind": self.kind,
            "params": copy.deepcopy(self.params),
            "targets": self.targets.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Plan:
        """The plan saved by ``to_dict`` (also after a JSON round trip)."""
        if not isinstance(d, dict):
            raise PlanError(f"plan: a saved plan is a dict, got {type(d).__name__}")
        missing = [key for key in ("kind", "params", "targets") if key not in d]
        if missing:
            raise PlanError(f"plan: saved plan is missing {', '.join(missing)}")
        kind, params = d["kind"], d["params"]
        if not isinstance(kind, str) or not kind:
            raise PlanError(f"plan: saved kind must be a non-empty string, got {kind!r}")
        if not isinstance(params, dict):
            raise PlanError(f"{kind}: saved params must be a dict, got {type(params).__name__}")
        klass = plan_class(kind)
        targets = np.asarray(d["targets"])
        if klass is None:
            if kind not in PLAN_BUILDERS and targets.size == 0:
                raise PlanError(_unknown_kind_message(kind, "saved plan"))
            klass = Plan  # a static plan: its targets say everything
        return klass(kind=kind, params=copy.deepcopy(params), targets=targets)


PlanBuilder = TypeVar("PlanBuilder", bound=Callable[..., Plan])

PLAN_BUILDERS: dict[str, Callable[..., Plan]] = {}
"""Plan kinds by name; add to it with ``register_plan``."""


def register_plan(name: str) -> Callable[[PlanBuilder], PlanBuilder]:
    """Decorator registering a plan builder under ``name`` (refuses a name already taken)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a plan kind needs a non-empty string name, got {name!r}")

    def decorate(builder: PlanBuilder) -> PlanBuilder:
        if name in PLAN_BUILDERS:
            existing = PLAN_BUILDERS[name]
            owner = f"{existing.__module__}.{getattr(existing, '__qualname__', existing)}"
            raise ValueError(f"plan kind {name!r} is already registered (by {owner})")
        PLAN_BUILDERS[name] = builder
        return builder

    return decorate


def build_plan(kind: str, **params: Any) -> Plan:
    """Build a plan of a registered ``kind`` from keyword arguments of its builder
    (plug-in kinds are loaded on first use, see ``load_plugins``)."""
    builder = PLAN_BUILDERS.get(kind)
    if builder is None:
        load_plugins()
        builder = PLAN_BUILDERS.get(kind)
    if builder is None:
        raise PlanError(_unknown_kind_message(kind, "plan kind"))
    try:
        inspect.signature(builder).bind(**params)
    except TypeError as exc:
        raise PlanError(f"{kind}: {exc}") from None
    return builder(**params)


PlanClass = TypeVar("PlanClass", bound=type[Plan])

PLAN_CLASSES: dict[str, type[Plan]] = {}
"""Plan subclasses by kind (adaptive plans); ``Plan.from_dict`` rebuilds saved plans of
these kinds as their class. Add to it with ``register_plan_class``."""

PLUGIN_GROUP = "delineate.plans"
"""Entry point group naming modules that register plan kinds (or surrogates) on import."""

PLUGIN_ENV = "DELINEATE_PLUGINS"
"""Environment variable: comma-separated module names imported by ``load_plugins``."""

BUILTIN_PLUGINS = ("analysis.active",)
"""The project's own plug-in modules, loaded through the same door as a lab's."""

PLUGIN_ERRORS: dict[str, str] = {}
"""Plug-ins that failed to load: name -> error, shown when a kind is not found."""

_loaded_plugins: set[str] = set()
log = logging.getLogger(__name__)


def register_plan_class(name: str) -> Callable[[PlanClass], PlanClass]:
    """Decorator registering a ``Plan`` subclass for kind ``name`` (refuses a taken name).

    ``Plan.from_dict`` then rebuilds a saved plan of that kind as the class, with the saved
    ``kind``, ``params`` and ``targets``, so its own ``steps()`` (e.g. an adaptive search)
    runs when the job is resumed. The builder is registered separately with
    ``register_plan``.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a plan kind needs a non-empty string name, got {name!r}")

    def decorate(klass: PlanClass) -> PlanClass:
        if not (isinstance(klass, type) and issubclass(klass, Plan)):
            raise ValueError(f"plan kind {name!r}: {klass!r} is not a Plan subclass")
        if name in PLAN_CLASSES:
            existing = PLAN_CLASSES[name]
            raise ValueError(
                f"plan class for kind {name!r} is already registered "
                f"(by {existing.__module__}.{existing.__qualname__})"
            )
        PLAN_CLASSES[name] = klass
        return klass

    return decorate


def plan_class(kind: str) -> type[Plan] | None:
    """The registered class of ``kind`` (loading plug-ins if needed), or ``None`` for a
    static kind whose targets are fixed (``Plan`` itself runs those)."""
    klass = PLAN_CLASSES.get(kind)
    if klass is None and kind not in PLAN_BUILDERS:
        load_plugins()
        klass = PLAN_CLASSES.get(kind)
    return klass


def load_plugins() -> list[str]:
    """Import the plan plug-in modules not imported yet; returns the names just loaded.

    In order: ``BUILTIN_PLUGINS``, every entry point of the ``delineate.plans`` group
    (``[project.entry-points."delineate.plans"] name = "package.module"``), and the
    modules in ``$DELINEATE_PLUGINS``. Importing a module runs its ``register_plan`` /
    ``register_plan_class`` decorators. A plug-in that fails to import is logged and
    recorded in ``PLUGIN_ERRORS``; it does not stop the others.
    """
    from importlib.metadata import entry_points

    sources: list[tuple[str, Callable[[], object]]] = []
    for module in BUILTIN_PLUGINS:
        sources.append((module, lambda module=module: importlib.import_module(module)))
    try:
        found = list(entry_points(group=PLUGIN_GROUP))
    except Exception as error:  # a broken installed distribution's metadata
        PLUGIN_ERRORS["entry points"] = f"{type(error).__name__}: {error}"
        found = []
    for point in found:
        sources.append((f"{point.name} = {point.value}", point.load))
    for module in os.environ.get(PLUGIN_ENV, "").split(","):
        module = module.strip()
        if module:
            sources.append((module, lambda module=module: importlib.import_module(module)))
    loaded = []
    for name, load in sources:
        if name in _loaded_plugins:
            continue
        _loaded_plugins.add(name)
        try:
            load()
        except Exception as error:
            PLUGIN_ERRORS[name] = f"{type(error).__name__}: {error}"
            log.warning("plan plug-in %s did not load: %s", name, error)
            continue
        loaded.append(name)
    return loaded


def _unknown_kind_message(kind: str, what: str) -> str:
    """Why ``kind`` was not found: the known kinds, where plug-ins come from, and any
    plug-in that failed to load. ``what`` is ``plan kind`` or ``saved plan``."""
    known = ", ".join(sorted(set(PLAN_BUILDERS) | set(PLAN_CLASSES))) or "none"
    subject = (
        f"unknown plan kind {kind!r}" if what == "plan kind" else f"{what} of unknown kind {kind!r}"
    )
    message = (
        f"{subject}; known kinds: {known} (plug-ins come from the {PLUGIN_GROUP!r} "
        f"entry points or ${PLUGIN_ENV})"
    )
    if PLUGIN_ERRORS:
        failed = "; ".join(f"{k}: {v}" for k, v in sorted(PLUGIN_ERRORS.items()))
        message += f"; plug-ins that failed to load: {failed}"
    return message


# -- validation helpers ---------------------------------------------------------------------


def _as_points(
    where: str, name: str, value: npt.ArrayLike, *, allow_empty: bool = False
) -> np.ndarray:
    """``value`` as a finite (K, 2) float array, mm, or ``PlanError``."""
    try:
        points = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise PlanError(f"{where}: {name} must be (x, y) points in mm") from None
    if allow_empty and points.size == 0:
        return points.reshape(0, 2)
    if points.ndim != 2 or points.shape[1] != 2:
        raise PlanError(f"{where}: {name} must have shape (N, 2), got {points.shape}")
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    if bad.size:
        raise PlanError(f"{where}: {name} point {bad[0]} is not finite: {points[bad[0]].tolist()}")
    return points


def _as_xy(where: str, name: str, value: npt.ArrayLike) -> tuple[float, float]:
    """``value`` as one finite (x, y) point in mm."""
    try:
        point = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        point = np.zeros(0)
    if point.shape != (2,) or not np.isfinite(point).all():
        raise PlanError(f"{where}: {name} must be a finite (x, y) point in mm, got {value!r}")
    return float(point[0]), float(point[1])


def _count(where: str, name: str, value: object, minimum: int) -> int:
    """``value`` as an integer >= ``minimum`` (integral floats accepted)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PlanError(f"{where}: {name} must be an integer >= {minimum}, got {value!r}")
    if isinstance(value, (float, np.floating)) and not float(value).is_integer():
        raise PlanError(f"{where}: {name} must be an integer >= {minimum}, got {value!r}")
    count = int(value)
    if count < minimum:
        raise PlanError(f"{where}: {name} must be an integer >= {minimum}, got {count}")
    return count


def _length(where: str, label: str, value: object, *, minimum: float, reason: str) -> float:
    """``value`` as a finite length in mm that is at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PlanError(f"{where}: {label} must be a number of mm, got {value!r}")
    length = float(value)
    if not math.isfinite(length):
        raise PlanError(f"{where}: {label} must be a finite number of mm, got {length}")
    if length < minimum:
        raise PlanError(f"{where}: {label} {length:g} mm is {reason}")
    return length


def _step(where: str, label: str, value: object, workspace: Workspace) -> float:
    """A sampling step in mm no finer than the stage resolution."""
    res = workspace.resolution_mm
    return _length(
        where, label, value, minimum=res, reason=f"below the stage resolution {res:g} mm"
    )


# -- builders ---------------------------------------------------------------------------------


@register_plan("raster")
def raster(
    center_xy_mm: npt.ArrayLike,
    n: int = 10,
    m: int = 10,
    step_mm: float = 1.0,
    *,
    workspace: Workspace = Workspace(),
) -> Plan:
    """An n x m grid (n columns along X, m rows along Y) centred on ``center_xy_mm``.

    Targets are ``step_mm`` apart and visited row by row from low Y, the first row from
    low X and each following row in the opposite direction, so consecutive targets are
    always neighbours. The paper's default is 10 x 10 at 1 mm.
    """
    where = "raster"
    cx, cy = _as_xy(where, "center_xy_mm", center_xy_mm)
    n = _count(where, "n", n, 1)
    m = _count(where, "m", m, 1)
    step = _step(where, "step", step_mm, workspace)
    xs = cx + (np.arange(n) - (n - 1) / 2.0) * step
    ys = cy + (np.arange(m) - (m - 1) / 2.0) * step
    rows = [
        np.column_stack([xs if j % 2 == 0 else xs[::-1], np.full(n, y)]) for j, y in enumerate(ys)
    ]
    plan = Plan(
        kind=where,
        params={"center_xy_mm": [cx, cy], "n": n, "m": m, "step_mm": step},
        targets=np.concatenate(rows),
    )
    plan.validate(workspace)
    return plan


def _roi_polygon(where: str, roi: np.ndarray) -> Polygon:
    """A simple polygon with non-zero area from (K, 2) vertices, or ``PlanError``."""
    vertices = roi[:-1] if roi.shape[0] > 1 and np.array_equal(roi[0], roi[-1]) else roi
    if vertices.shape[0] < 3:
        raise PlanError(f"{where}: ROI polygon needs at least 3 vertices, got {vertices.shape[0]}")
    if MultiPoint([tuple(p) for p in vertices]).convex_hull.area <= MIN_ROI_AREA_MM2:
        raise PlanError(f"{where}: ROI polygon has zero area (collinear vertices)")
    polygon = Polygon(vertices)
    reason = shapely.is_valid_reason(polygon)
    if not shapely.is_valid(polygon):
        if "self-intersection" in reason.lower():
            location = reason[reason.find("[") :] if "[" in reason else ""
            near = ""
            if location:
                x, y = (float(v) for v in location.strip("[]").split()[:2])
                near = f" near ({x:.2f}, {y:.2f}) mm"
            raise PlanError(f"{where}: ROI polygon is self-intersecting{near}")
        raise PlanError(f"{where}: ROI polygon is not a simple polygon ({reason})")
    if polygon.area <= MIN_ROI_AREA_MM2:
        raise PlanError(
            f"{where}: ROI polygon area {polygon.area:g} mm² is not above {MIN_ROI_AREA_MM2:g} mm²"
        )
    return polygon


def _farthest_crossing_mm(polygon: Polygon, center: np.ndarray, direction: np.ndarray) -> float:
    """Distance from ``center`` along ``direction`` to the ray's last boundary crossing, mm."""
    minx, miny, maxx, maxy = polygon.bounds
    reach = 2.0 * math.hypot(maxx - minx, maxy - miny) + 1.0
    ray = LineString([tuple(center), tuple(center + reach * direction)])
    crossings = shapely.get_coordinates(ray.intersection(polygon.boundary))
    if crossings.shape[0] == 0:
        return 0.0
    return float(((crossings - center) @ direction).max())


@register_plan("spokes")
def spokes(
    roi_xy_mm: npt.ArrayLike,
    n_spokes: int = 8,
    step_mm: float = 1.0,
    margin_mm: float = 2.0,
    *,
    workspace: Workspace = Workspace(),
) -> Plan:
    """The paper's boundary search: rays from the centre of an ROI polygon ((K, 2) mm).

    The ROI must be simple (not self-intersecting) with non-zero area; it may be
    non-convex. The centre is its centroid or, when the centroid falls outside the
    polygon, shapely's ``representative_point()`` (``params["center_kind"]`` says which).
    ``n_spokes`` rays leave the centre at equal angles, the first along +X and the rest
    counter-clockwise. Along each ray targets lie every ``step_mm`` from the centre out
    to the ray's farthest boundary crossing plus ``margin_mm``.

    Order: the centre first, then the spokes in angular order, alternately outward and
    inward (spoke 0 outward, spoke 1 inward, ...) so travel stays short.

    ``params`` also holds ``center_xy_mm``, ``spoke_angles_deg``, ``spoke_edge_mm`` (the
    farthest crossing per spoke, mm) and, per target, ``spoke_of_target`` (-1 for the
    centre) and ``radius_of_target_mm`` (distance from the centre along its spoke).
    """
    where = "spokes"
    roi = _as_points(where, "ROI polygon", roi_xy_mm)
    n_spokes = _count(where, "n_spokes", n_spokes, 1)
    step = _step(where, "step", step_mm, workspace)
    margin = _length(where, "margin", margin_mm, minimum=0.0, reason="negative")
    polygon = _roi_polygon(where, roi)

    center_point: Point = polygon.centroid
    center_kind = "centroid"
    if not polygon.contains(center_point):
        center_point = polygon.representative_point()
        center_kind = "representative_point"
    center = np.array([center_point.x, center_point.y])

    targets = [center]
    spoke_of_target = [-1]
    radius_of_target = [0.0]
    angles_deg: list[float] = []
    edges_mm: list[float] = []
    for k in range(n_spokes):
        angle = 2.0 * math.pi * k / n_spokes
        direction = np.array([math.cos(angle), math.sin(angle)])
        edge = _farthest_crossing_mm(polygon, center, direction)
        count = math.floor((edge + margin) / step + 1e-9)
        if count < 1:
            raise PlanError(
                f"{where}: spoke {k} at {math.degrees(angle):.1f}° reaches only "
                f"{edge + margin:.3f} mm (edge {edge:.3f} mm + margin {margin:g} mm), "
                f"less than one step of {step:g} mm"
            )
        radii = step * np.arange(1, count + 1)
        if k % 2 == 1:
            radii = radii[::-1]
        targets.extend(center + radii[:, None] * direction)
        spoke_of_target.extend([k] * count)
        radius_of_target.extend(float(r) for r in radii)
        angles_deg.append(math.degrees(angle))
        edges_mm.append(edge)

    plan = Plan(
        kind=where,
        params={
            "roi_xy_mm": roi.tolist(),
            "n_spokes": n_spokes,
            "step_mm": step,
            "margin_mm": margin,
            "center_xy_mm": center.tolist(),
            "center_kind": center_kind,
            "spoke_angles_deg": angles_deg,
            "spoke_edge_mm": edges_mm,
            "spoke_of_target": spoke_of_target,
            "radius_of_target_mm": radius_of_target,
        },
        targets=np.array(targets),
    )
    plan.validate(workspace)
    return plan


@register_plan("polyline")
def polyline(
    vertices_xy_mm: npt.ArrayLike,
    spacing_mm: float = 1.0,
    offset_mm: float = 0.0,
    *,
    workspace: Workspace = Workspace(),
) -> Plan:
    """Stations every ``spacing_mm`` of arc length along a polyline ((K, 2) vertices, mm).

    Stations start at the first vertex and include the last vertex when the length is a
    whole number of spacings. With ``offset_mm`` > 0 each station becomes two targets at
    +/- ``offset_mm`` along the local normal, left of the direction of travel first, then
    right, so each pair straddles the line; at a vertex the normal bisects the two
    segments' normals. Targets keep the order along the line.

    ``params`` also holds ``length_mm`` and, per target, ``station_of_target``,
    ``arc_length_of_target_mm`` and ``side_of_target`` (+1 left, -1 right, 0 on the line).
    """
    where = "polyline"
    vertices = _as_points(where, "vertices", vertices_xy_mm, allow_empty=True)
    spacing = _step(where, "spacing", spacing_mm, workspace)
    offset = _length(where, "offset", offset_mm, minimum=0.0, reason="negative")
    if vertices.shape[0] < 2 or np.unique(vertices, axis=0).shape[0] < 2:
        raise PlanError(f"{where}: needs at least 2 distinct vertices")
    segments = np.diff(vertices, axis=0)
    lengths = np.linalg.norm(segments, axis=1)
    short = np.flatnonzero(lengths <= _LENGTH_TOL_MM)
    if short.size:
        i = int(short[0])
        x, y = vertices[i]
        raise PlanError(
            f"{where}: vertices {i} and {i + 1} coincide at ({x:.2f}, {y:.2f}) mm "
            "(zero-length segment)"
        )
    directions = segments / lengths[:, None]
    normals = np.column_stack([-directions[:, 1], directions[:, 0]])
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    total = float(cumulative[-1])

    count = math.floor(total / spacing + 1e-9) + 1
    arc = np.minimum(np.arange(count) * spacing, total)
    segment = np.clip(np.searchsorted(cumulative, arc, side="right") - 1, 0, lengths.size - 1)
    stations = vertices[segment] + (arc - cumulative[segment])[:, None] * directions[segment]
    station_normals = normals[segment].copy()
    for s, (a, i) in enumerate(zip(arc, segment)):
        if i > 0 and abs(a - cumulative[i]) <= _LENGTH_TOL_MM:
            bisector = normals[i - 1] + normals[i]
            norm = float(np.linalg.norm(bisector))
            station_normals[s] = bisector / norm if norm > 1e-12 else normals[i - 1]

    if offset > 0:
        left = stations + offset * station_normals
        right = stations - offset * station_normals
        targets = np.stack([left, right], axis=1).reshape(-1, 2)
        station_of_target = np.repeat(np.arange(count), 2)
        side_of_target = [1, -1] * count
    else:
        targets = stations
        station_of_target = np.arange(count)
        side_of_target = [0] * count

    plan = Plan(
        kind=where,
        params={
            "vertices_xy_mm": vertices.tolist(),
            "spacing_mm": spacing,
            "offset_mm": offset,
            "length_mm": total,
            "station_of_target": station_of_target.tolist(),
            "arc_length_of_target_mm": arc[station_of_target].tolist(),
            "side_of_target": side_of_target,
        },
        targets=targets,
    )
    plan.validate(workspace)
    return plan
