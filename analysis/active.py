"""Active boundary search: an adaptive plan that probes where the boundary is least certain.

Frame and units: the stage frame, millimetres, seconds. The plan works inside a region of
interest (ROI) polygon, like the spokes plan, and looks for the border of one class (the
*class of interest*, e.g. ``tpu`` or ``porcine``) against everything else.

How it chooses (after Garg et al., CASE 2016, GP adaptive sampling, and the straddle /
level-set heuristics of Bryan et al., NeurIPS 2005):

1. Candidates: a square grid of ``grid_mm`` over the ROI clipped to the workspace, every
   point snapped to the stage resolution. Targets are only ever candidates, so the plan
   never leaves the ROI or the workspace, and a probed candidate (and every candidate
   closer than ``min_spacing_mm`` to a probed point) is never offered again.
2. Initial design: ``initial_probes`` points, a third along the ROI's edge (so the
   probes' hull covers the ROI) and the rest space-filling (a Halton sequence with a
   seeded shift), snapped to candidates and visited in nearest-neighbour order.
3. After every probe a *surrogate* (by default a Gaussian process, Matérn 5/2, on the
   probe's P(class of interest)) is refitted; it gives a mean ``mu`` and a standard
   deviation ``sigma`` of the probability at every candidate.
4. The next target. With acquisition ``trace`` (the default) the plan follows the
   boundary once it has found it (stations of a boundary tracer, below); with
   ``bisect`` it always takes whichever of two moves promises more, both measured in
   mm of possible boundary error, less ``travel_weight_per_s`` times the stage's move
   time (``MotionModel``) from the last probe:

   * *bisect a bracket*: a bracket is an edge of the classified probes' Delaunay
     triangulation whose ends lie on either side of the 0.5 level (where the boundary
     estimate of ``analysis.maps.estimate_boundary`` crosses it). The widest bracket
     longer than ``bracket_mm`` scores half its length, and is split at the free
     candidate nearest its 0.5 crossing;
   * *explore*: a candidate where the surrogate finds the boundary plausible
     (``|mu - level| <= kappa*sigma``) scores its distance to the nearest probe times
     ``2*Phi(-|mu - level| / sigma)`` (1 on the surrogate's level line, towards 0 where
     it is sure). This follows the boundary into unprobed stretches and finds parts
     that no bracket spans yet.

   ``trace``: the shortest bracket (after the initial design) is bisected down to
   ``TRACE_START_WIDTHS`` trace widths w (``trace_width_mm``); from its crossing the
   plan walks along the boundary in *stations* every s mm (``trace_step_mm``; coarser
   when the budget left could not go all the way round at that spacing, judged from the
   length of the surrogate's level line). Each station predicts the next crossing from
   the last few (a curve fitted through them, its curvature shrunk towards a straight
   line; at the start the normal is down the surrogate's slope), probes there, then w
   further out if that probe was inside or w further in if it was outside, and keeps
   stepping (then bisecting) until the class flips: the crossing is where P crosses the
   level linearly between the last two probes either side. The walk goes both ways from
   the first crossing and ends where it comes back within s/2 of a crossing found
   before (the boundary closed), at the region's edge (with a last station along the
   edge itself, so that the estimate is pinned where the boundary leaves the region),
   or after two stations in a row found no flip (a misclassified or unclassified
   probe, or a wrong turn). Then the next bracket farther than s from every crossing
   starts another trace (another part of the boundary). When there is none, a
   *refinement pass* puts a station halfway between each two neighbouring crossings of
   every trace (on the chord's midpoint, across the chord), so that the boundary
   estimate between stations is measured, not bridged by a chord that cuts a curved
   boundary short. After that the plan bisects and explores as ``bisect`` does,
   exploring only farther than s from the traced crossings. So most probes lie within
   w of the boundary, about two per station, and a closed boundary of length L costs
   about 2.4 L / s probes to trace and as many again to refine.

   With acquisition ``straddle`` the target maximises the straddle score
   ``kappa*sigma - |mu - level|`` less the travel cost (probability units).
   Whatever the acquisition, once the initial design is done and between traces, a
   *lone reading* (a classified probe whose every Delaunay neighbour reads the other
   side of the level) is probed again beside it (within
   ``analysis.maps.OUTVOTE_RADIUS_MM``), and if that probe sides with the neighbours,
   once more on its other side. Two such re-probes outvote it: it is left out of the
   surrogate and the brackets, as ``analysis.maps.estimate_boundary`` leaves it out of
   the boundary; a re-probe that sides with it confirms it (a small feature). A
   misreading far from the boundary costs two probes instead of a traced island.
5. Stopping: the budget, or the boundary uncertainty falling to ``tolerance_mm``. That
   uncertainty is the expected area on the wrong side of the estimated boundary,
   ``sum over candidates of Phi(-|mu - level| / sigma) * grid_mm²``, divided by the
   length of the estimated boundary (the ``level`` line of ``mu``): a mean displacement
   of the boundary in mm. Also when no candidate is left.

The plan receives each probe's result through the step protocol of
``analysis.planning`` (``next`` then ``send`` per probe). It reads ``result
["probabilities"]`` (``{class: p}``, ``None`` when the probe was not classified) and,
when present, ``result["x_mm"]``/``["y_mm"]`` (where the probe really was; on a resume
these come from the session). Unclassified probes still count towards the budget and are
never repeated, but do not enter the surrogate. Everything is deterministic for a seed:
the same results give the same targets, so a saved plan (``to_dict``/``Plan.from_dict``)
replayed with the recorded results continues exactly where it stopped.

Surrogates are pluggable: register a class with ``@register_surrogate("name")`` that has
``fit(points_xy_mm (N, 2), values (N,))`` and ``predict(points_xy_mm (M, 2)) -> (mean (M,),
std (M,))``, then build the plan with ``surrogate="name"`` (see docs/EXTENDING.md).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import Polygon, box

from analysis.maps import OUTVOTE_RADIUS_MM, lone_probes, outvoted_probes
from analysis.planning import (
    MotionModel,
    Plan,
    PlanError,
    Workspace,
    _as_points,
    _count,
    _length,
    _roi_polygon,
    register_plan,
    register_plan_class,
)

KIND = "active"
_WORKSPACE = Workspace()
_MOTION = MotionModel()
DEFAULT_LEVEL = 0.5
DEFAULT_KAPPA = 1.96
MAX_CANDIDATES = 250_000


# -- surrogates ---------------------------------------------------------------------------------


@runtime_checkable
class Surrogate(Protocol):
    """A model of the class probability over the plane, refitted after every probe."""

    def fit(self, points_xy_mm: npt.NDArray[np.float64], values: npt.NDArray[np.float64]) -> None:
        """Fit to probabilities ``values`` (N,) at ``points_xy_mm`` (N, 2), mm (N may be 0)."""
        ...

    def predict(
        self, points_xy_mm: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Mean and standard deviation (both (M,)) of the probability at (M, 2) points."""
        ...


SurrogateFactory = TypeVar("SurrogateFactory", bound=Callable[..., Surrogate])

SURROGATES: dict[str, Callable[..., Surrogate]] = {}
"""Surrogate models by name; add to it with ``register_surrogate``."""


def register_surrogate(name: str) -> Callable[[SurrogateFactory], SurrogateFactory]:
    """Decorator registering a surrogate class (or factory) under ``name``.

    It is called with the plan's ``surrogate_params`` as keyword arguments and must
    return an object with ``fit`` and ``predict`` (see ``Surrogate``). Refuses a name
    already taken.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a surrogate needs a non-empty string name, got {name!r}")

    def decorate(factory: SurrogateFactory) -> SurrogateFactory:
        if name in SURROGATES:
            raise ValueError(f"surrogate {name!r} is already registered")
        SURROGATES[name] = factory
        return factory

    return decorate


def make_surrogate(name: str, params: Mapping[str, Any] | None = None) -> Surrogate:
    """A new surrogate of a registered ``name`` built with ``params``; ``PlanError`` if
    the name is unknown or the parameters do not fit."""
    factory = SURROGATES.get(name)
    if factory is None:
        known = ", ".join(sorted(SURROGATES)) or "none"
        raise PlanError(f"{KIND}: unknown surrogate {name!r}; known: {known}")
    try:
        model = factory(**dict(params or {}))
    except (TypeError, ValueError) as error:
        raise PlanError(f"{KIND}: surrogate {name!r}: {error}") from None
    if not isinstance(model, Surrogate):
        raise PlanError(f"{KIND}: surrogate {name!r} has no fit/predict methods")
    return model


def _matern52(distance_mm: np.ndarray, length_mm: float) -> np.ndarray:
    scaled = math.sqrt(5.0) * distance_mm / length_mm
    return (1.0 + scaled + scaled * scaled / 3.0) * np.exp(-scaled)


def _distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise Euclidean distances (A, B) between (A, 2) and (B, 2) points."""
    squared = (a * a).sum(axis=1)[:, None] + (b * b).sum(axis=1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(squared, 0.0))


@register_surrogate("gp")
class GaussianProcessSurrogate:
    """Gaussian-process regression of the class probability (Matérn 5/2 kernel).

    Prior: mean ``prior_mean`` (0.5: unknown ground is on the boundary level), amplitude
    ``amplitude`` (SD of the probability, 0.5), observation noise ``noise`` (SD of a
    classifier's probability at one point, 0.05). The length scale (mm) is the one of
    ``length_scales_mm`` with the highest log marginal likelihood, chosen at every fit;
    a fixed list keeps the fit deterministic and cheap (N ≤ a few hundred probes).
    ``predict`` returns the latent function's mean and SD (noise excluded).
    """

    def __init__(
        self,
        *,
        length_scales_mm: Sequence[float] = (4.0, 6.0, 8.0),
        noise: float = 0.05,
        amplitude: float = 0.5,
        prior_mean: float = 0.5,
    ) -> None:
        scales = [float(s) for s in length_scales_mm]
        if not scales or not all(math.isfinite(s) and s > 0 for s in scales):
            raise ValueError(f"length_scales_mm must be positive mm, got {length_scales_mm!r}")
        for name, value in (("noise", noise), ("amplitude", amplitude)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        self.length_scales_mm = scales
        self.noise = float(noise)
        self.amplitude = float(amplitude)
        self.prior_mean = float(prior_mean)
        self.length_mm = scales[len(scales) // 2]
        """The length scale chosen at the last fit, mm."""
        self._x = np.zeros((0, 2))
        self._alpha = np.zeros(0)
        self._chol: np.ndarray | None = None
        self._cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def fit(self, points_xy_mm: npt.NDArray[np.float64], values: npt.NDArray[np.float64]) -> None:
        """Fit to ``values`` (N,) at ``points_xy_mm`` (N, 2) mm; N = 0 leaves the prior."""
        from scipy.linalg import cho_factor, cho_solve

        x = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
        y = np.asarray(values, dtype=np.float64).reshape(-1) - self.prior_mean
        self._x = x
        if x.shape[0] == 0:
            self._chol, self._alpha = None, np.zeros(0)
            return
        distance = _distances(x, x)
        best: tuple[float, float, Any, np.ndarray] | None = None
        for length in self.length_scales_mm:
            k = self.amplitude**2 * _matern52(distance, length)
            k[np.diag_indices_from(k)] += self.noise**2
            factor = cho_factor(k, lower=True)
            alpha = cho_solve(factor, y)
            log_det = 2.0 * float(np.log(np.diag(factor[0])).sum())
            evidence = -0.5 * float(y @ alpha) - 0.5 * log_det
            if best is None or evidence > best[0] + 1e-9:
                best = (evidence, length, factor, alpha)
        assert best is not None
        _, self.length_mm, factor, self._alpha = best
        self._chol = factor[0]

    def _cross_distances(self, points: np.ndarray) -> np.ndarray:
        """Distances (N, M) from the training points to ``points``; rows for training
        points already seen with the same query points are reused (an active search
        asks about the same candidates after every probe)."""
        cached = self._cache
        if (
            cached is not None
            and cached[0].shape == points.shape
            and np.array_equal(cached[0], points)
            and cached[1].shape[0] <= self._x.shape[0]
            and np.array_equal(cached[1], self._x[: cached[1].shape[0]])
        ):
            known = cached[1].shape[0]
            rows = np.vstack([cached[2], _distances(self._x[known:], points)])
        else:
            rows = _distances(self._x, points)
        self._cache = (points.copy(), self._x.copy(), rows)
        return rows

    def predict(
        self, points_xy_mm: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Posterior mean and SD of the probability at (M, 2) points, mm; both (M,)."""
        from scipy.linalg import solve_triangular

        points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
        if self._chol is None or self._x.shape[0] == 0:
            return (
                np.full(points.shape[0], self.prior_mean),
                np.full(points.shape[0], self.amplitude),
            )
        cross = self.amplitude**2 * _matern52(self._cross_distances(points), self.length_mm)
        mean = self.prior_mean + cross.T @ self._alpha
        v = solve_triangular(self._chol, cross, lower=True, check_finite=False)
        variance = self.amplitude**2 - (v * v).sum(axis=0)
        return mean, np.sqrt(np.maximum(variance, 1e-12))


# -- the plan ------------------------------------------------------------------------------------


def _radical_inverse(n: int, base: int) -> float:
    """The van der Corput radical inverse of ``n`` in ``base`` (one Halton coordinate)."""
    value, scale = 0.0, 1.0 / base
    while n:
        n, digit = divmod(n, base)
        value += digit * scale
        scale /= base
    return value


def _normal_cdf(z: np.ndarray) -> np.ndarray:
    from scipy.special import ndtr

    return np.asarray(ndtr(z), dtype=np.float64)


def _move_times_s(start: np.ndarray, ends: np.ndarray, motion: MotionModel) -> np.ndarray:
    """Stage move time (s) from ``start`` (2,) to each of ``ends`` (M, 2), mm: each axis's
    trapezoidal profile, the slower axis sets the time (as ``MotionModel.move_time_s``)."""
    d = np.abs(ends - start[None, :])
    rate, accel = motion.xy_rate_mm_s, motion.xy_accel_mm_s2
    full = d / rate + rate / accel
    short = 2.0 * np.sqrt(d / accel)
    return np.where(d >= rate * rate / accel, full, short).max(axis=1)


def _number(where: str, name: str, value: object, *, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PlanError(f"{where}: {name} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise PlanError(f"{where}: {name} must be finite, got {number}")
    if minimum is not None and number < minimum:
        raise PlanError(f"{where}: {name} must be >= {minimum:g}, got {number:g}")
    return number


@dataclass(frozen=True)
class _Config:
    """The plan's parameters, parsed and checked (see ``active`` for their meaning)."""

    roi: np.ndarray
    class_name: str
    budget: int
    tolerance_mm: float
    seed: int
    travel_weight_per_s: float
    initial_probes: int
    grid_mm: float
    min_spacing_mm: float
    level: float
    kappa: float
    acquisition: str
    bracket_mm: float
    trace_step_mm: float
    trace_width_mm: float
    surrogate: str
    surrogate_params: dict[str, Any]
    workspace: Workspace
    motion: MotionModel


ACQUISITIONS = ("trace", "bisect", "straddle")
DEFAULT_TRACE_STEP_MM = 2.5
DEFAULT_TRACE_WIDTH_MM = 0.7
TRACE_PROBES_PER_STATION = 2.4
"""Probes a traced station takes on average (two when the prediction is within w/2)."""
TRACE_START_PROBES = 3
"""Probes a trace takes to start (narrowing its first bracket), kept from its budget."""
TRACE_LENGTH_MARGIN = 1.2
"""The boundary is taken as this much longer than the surrogate's (smooth) level line."""
TRACE_MAX_COARSENING = 3.0
"""A short budget coarsens the stations' spacing at most this many times."""
TRACE_START_WIDTHS = 3.0
"""A trace starts from a bracket at most this many trace widths long."""
TRACE_EDGE_MARGIN_MM = 0.25
"""A station predicted past the region's edge is moved back to this far inside it, mm,
when the boundary runs along the edge (see ``TRACE_EDGE_MIN_COS``)."""
TRACE_EDGE_MIN_COS = 0.35
"""A trace that reaches the region's edge ends with a station along the edge itself
(its probes on the edge) when the edge crosses the boundary's normal at least this
steeply (the cosine between edge and normal); else with a station just inside it."""
TRACE_FIRST_STEP_MM = 1.5
"""A trace's first station is this far from where it starts, the second twice as far
(both at most the station spacing), mm: a path of one or two crossings cannot tell how
the boundary bends."""
TRACE_PLAIN_STEPS = 2
"""Steps of one width a station takes before it doubles them."""
TRACE_MAX_STEPS = 6
"""Most steps (and most bisections) of one station."""
TRACE_REACH_MM = 3.0
"""A station looks at most this far from its predicted crossing, mm."""
TRACE_SNAP = 0.6
"""A station's probe is the candidate (or earlier probe) nearest the wanted point within
this many trace widths (at least 0.75 of the candidate grid)."""
TRACE_FIT_POINTS = 5
"""Crossings the curve predicting the next station is fitted to."""
TRACE_PRIOR_RADIUS_MM = 10.0
"""The prior SD of the traced boundary's curvature is one over this, 1/mm."""


def _acquisition(value: object) -> str:
    if value not in ACQUISITIONS:
        raise PlanError(
            f"{KIND}: acquisition must be one of {', '.join(ACQUISITIONS)}, got {value!r}"
        )
    return str(value)


def _config(params: Mapping[str, Any]) -> _Config:
    where = KIND
    required = ("roi_xy_mm", "class_name", "budget")
    missing = [k for k in required if k not in params]
    if missing:
        raise PlanError(f"{where}: saved params are missing {', '.join(missing)}")
    roi = _as_points(where, "ROI polygon", params["roi_xy_mm"])
    class_name = params["class_name"]
    if not isinstance(class_name, str) or not class_name:
        raise PlanError(f"{where}: class_name must be a class of the model, got {class_name!r}")
    space = params.get("workspace") or {}
    try:
        workspace = Workspace(
            x_mm=tuple(space.get("x_mm", (0.0, 200.0))),  # pyright: ignore[reportArgumentType]
            y_mm=tuple(space.get("y_mm", (0.0, 200.0))),  # pyright: ignore[reportArgumentType]
            resolution_mm=float(space.get("resolution_mm", 1.0 / 320.0)),
        )
        motion = MotionModel(**(params.get("motion") or {}))
    except TypeError as error:
        raise PlanError(f"{where}: bad workspace or motion model: {error}") from None
    resolution = workspace.resolution_mm
    grid = _length(
        where,
        "grid",
        params.get("grid_mm", 0.5),
        minimum=resolution,
        reason=f"below the stage resolution {resolution:g} mm",
    )
    grid = max(1, round(grid / resolution)) * resolution
    budget = _count(where, "budget", params["budget"], 1)
    initial = _count(where, "initial_probes", params.get("initial_probes", 1), 1)
    surrogate_params = params.get("surrogate_params") or {}
    if not isinstance(surrogate_params, dict):
        raise PlanError(f"{where}: surrogate_params must be a dict")
    level = _number(where, "level", params.get("level", DEFAULT_LEVEL))
    if not 0.0 < level < 1.0:
        raise PlanError(f"{where}: level must be between 0 and 1, got {level:g}")

    def at_least_a_step(name: str, key: str, default: float) -> float:
        return _length(
            where,
            name,
            params.get(key, default),
            minimum=resolution,
            reason=f"below the stage resolution {resolution:g} mm",
        )

    min_spacing = at_least_a_step("min_spacing", "min_spacing_mm", grid)
    width = at_least_a_step("trace width", "trace_width_mm", DEFAULT_TRACE_WIDTH_MM)
    trace_step = at_least_a_step("trace step", "trace_step_mm", DEFAULT_TRACE_STEP_MM)
    return _Config(
        roi=roi,
        class_name=class_name,
        budget=budget,
        tolerance_mm=_number(where, "tolerance_mm", params.get("tolerance_mm", 0.0), minimum=0),
        seed=_count(where, "seed", params.get("seed", 0), 0),
        travel_weight_per_s=_number(
            where, "travel_weight_per_s", params.get("travel_weight_per_s", 0.0), minimum=0
        ),
        initial_probes=min(initial, budget),
        grid_mm=grid,
        min_spacing_mm=min_spacing,
        level=level,
        kappa=_number(where, "kappa", params.get("kappa", DEFAULT_KAPPA), minimum=0),
        acquisition=_acquisition(params.get("acquisition", "bisect")),
        bracket_mm=_length(
            where,
            "bracket",
            params.get("bracket_mm", 2.0 * grid),
            minimum=grid,
            reason=f"below the candidate grid {grid:g} mm",
        ),
        trace_step_mm=trace_step,
        trace_width_mm=width,
        surrogate=str(params.get("surrogate", "gp")),
        surrogate_params=dict(surrogate_params),
        workspace=workspace,
        motion=motion,
    )


@dataclass(frozen=True)
class _Candidates:
    """The candidate grid: points (M, 2) mm, their (row, column) in the bounding grid of
    ``shape`` (H, W) with axes ``x_mm`` (W,), ``y_mm`` (H,); the search region polygon."""

    points: np.ndarray
    rows: np.ndarray
    columns: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    region: Polygon


def _candidates(config: _Config) -> _Candidates:
    where = KIND
    roi = _roi_polygon(where, config.roi)
    space = config.workspace
    region = shapely.intersection(
        roi, box(space.x_mm[0], space.y_mm[0], space.x_mm[1], space.y_mm[1])
    )
    if region.is_empty or region.area <= 0:
        raise PlanError(f"{where}: the ROI lies outside the workspace")
    if not isinstance(region, Polygon):  # a non-convex ROI cut by the workspace edge
        region = max(getattr(region, "geoms", []), key=lambda g: g.area)
    res, grid = space.resolution_mm, config.grid_mm
    minx, miny, maxx, maxy = region.bounds
    x0 = math.ceil(minx / res - 1e-9) * res
    y0 = math.ceil(miny / res - 1e-9) * res
    nx = math.floor((maxx - x0) / grid + 1e-9) + 1
    ny = math.floor((maxy - y0) / grid + 1e-9) + 1
    if nx * ny > MAX_CANDIDATES:
        raise PlanError(
            f"{where}: a {nx} x {ny} candidate grid is too fine; use a grid above {grid:g} mm"
        )
    steps_per_cell = round(grid / res)
    xs = (round(x0 / res) + steps_per_cell * np.arange(nx)) * res
    ys = (round(y0 / res) + steps_per_cell * np.arange(ny)) * res
    gx, gy = np.meshgrid(xs, ys)
    inside = shapely.intersects_xy(region, gx, gy)
    rows, columns = np.nonzero(inside)
    if rows.size == 0:
        raise PlanError(f"{where}: the ROI holds no point of a {grid:g} mm grid; draw it larger")
    points = np.column_stack([xs[columns], ys[rows]])
    return _Candidates(points, rows, columns, xs, ys, region)


@register_plan_class(KIND)
@dataclass(frozen=True, eq=False, repr=False)
class ActivePlan(Plan):
    """An adaptive boundary search (see the module docstring); built by ``active``.

    It has no fixed targets (``targets`` is empty): ``steps()`` chooses each one from the
    results so far. ``probe_count`` is the budget (an upper bound: the tolerance can stop
    it earlier); ``estimated_duration_s`` and ``travel_mm`` are estimates for a preview.
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.targets.shape[0]:
            raise PlanError(f"{KIND}: an adaptive plan has no fixed targets")
        config = _config(self.params)
        object.__setattr__(self, "_config", config)
        object.__setattr__(self, "_grid", _candidates(config))

    @property
    def config(self) -> _Config:
        """The parsed parameters."""
        return self.__dict__["_config"]

    @property
    def candidates_xy_mm(self) -> npt.NDArray[np.float64]:
        """Every point the plan may probe, (M, 2) mm (inside the ROI and the workspace,
        on the stage resolution)."""
        return self.__dict__["_grid"].points

    @property
    def region(self) -> Polygon:
        """The search region: the ROI clipped to the workspace (shapely polygon, mm)."""
        return self.__dict__["_grid"].region

    @property
    def probe_count(self) -> int:
        """The budget: the most probes the plan will make."""
        return self.config.budget

    def _typical_move_mm(self) -> float:
        return math.sqrt(self.region.area / max(1, self.config.budget))

    def estimated_duration_s(self, model: MotionModel = _MOTION) -> float:
        """An estimate, s: the budget's probes at candidates spread over the region (in
        their grid order, for the surface they meet), each but the first after a move
        of sqrt(ROI area / budget) mm along both axes (``MotionModel.plan_duration_s``)."""
        budget = self.config.budget
        step = self._typical_move_mm() / math.sqrt(2.0)
        move = model.move_time_s((0.0, 0.0), (step, step))
        candidates = self.candidates_xy_mm
        spread = np.round(np.linspace(0, candidates.shape[0] - 1, budget)).astype(np.int64)
        return model.plan_duration_s(candidates[spread], moves_s=np.full(budget - 1, move))

    def travel_mm(self) -> float:
        """An estimate, mm: budget − 1 moves of sqrt(ROI area / budget) mm."""
        return (self.config.budget - 1) * self._typical_move_mm()

    def validate(self, workspace: Workspace = _WORKSPACE) -> None:
        """``PlanError`` naming the first candidate outside ``workspace`` (the bench's)."""
        for index, (x, y) in enumerate(self.candidates_xy_mm):
            why = workspace.outside(float(x), float(y))
            if why is not None:
                raise PlanError(f"{KIND}: candidate {index} at ({x:.2f}, {y:.2f}) mm {why}")

    def search(self) -> ActiveSearch:
        """A fresh search: its ``steps()`` is this plan's generator, and its attributes
        show the state (points so far, the surrogate's map, uncertainty, why it stopped)."""
        return ActiveSearch(self)

    def steps(self) -> Generator[tuple[float, float], object, None]:
        """Targets one at a time as (x, y) mm, each chosen after the previous result."""
        return self.search().steps()


class ActiveSearch:
    """The running state of one ``ActivePlan`` search (one per ``steps()`` call).

    Attributes after each probe: ``points_xy_mm`` (probed points, (n, 2) mm), ``values``
    (their P(class), ``None`` when unclassified), ``mean`` and ``std`` (the surrogate at
    every candidate, (M,)), ``uncertainty_mm`` (the stopping figure, mm) and
    ``stop_reason`` (``budget``, ``tolerance`` or ``exhausted`` once it has stopped).
    """

    def __init__(self, plan: ActivePlan) -> None:
        self.plan = plan
        self.config = plan.config
        self._grid: _Candidates = plan.__dict__["_grid"]
        self.candidates = self._grid.points
        count = self.candidates.shape[0]
        self.available = np.ones(count, dtype=bool)
        self.points: list[tuple[float, float]] = []
        self.values: list[float | None] = []
        self.mean = np.full(count, self.config.level)
        self.std = np.full(count, 1.0)
        self.uncertainty_mm = math.inf
        self.stop_reason: str | None = None
        self.level_length_mm = 0.0
        self.crossings: list[tuple[float, float]] = []
        """Where the traced stations found the boundary (``trace``), mm, in the order found."""
        self.station_probes: list[int] = []
        """Probes each traced station spent (0 when it reused earlier probes only)."""
        self._dead: list[np.ndarray] = []  # bracket crossings a trace could not start from
        self._paths: list[tuple[list[int], bool]] = []  # traces: crossings in order, closed?
        self.refined_from: int | None = None
        """Probes made when the refinement pass began (``trace``; ``None``: not yet)."""
        self._trace_spacing_mm = 0.0  # the station spacing of the last trace, mm
        self.confirmations: list[int] = []
        """Probes (indices) made to check a lone reading beside it (``_confirmations``)."""
        self._checked: set[int] = set()  # lone readings checked (or that could not be)
        self._usable_cache: tuple[int, list[int], list[int]] = (-1, [], [])
        self.surrogate = make_surrogate(self.config.surrogate, self.config.surrogate_params)
        rng = np.random.default_rng(self.config.seed)
        self._jitter = rng.uniform(0.0, 1e-9, count)  # a seeded tie-break, far below any score
        self._design_rng = rng

    @property
    def points_xy_mm(self) -> npt.NDArray[np.float64]:
        """Probed points so far, (n, 2) mm."""
        return np.array(self.points, dtype=np.float64).reshape(-1, 2)

    # -- the generator -------------------------------------------------------------------

    def steps(self) -> Generator[tuple[float, float], object, None]:
        """The step protocol: yields (x, y) mm, receives each probe's result."""
        config = self.config
        design = self._initial_design()
        chooser = self._chooser(design)
        for k in range(config.budget):
            index = next(chooser)
            if index is None:
                self.stop_reason = "exhausted"
                return
            x, y = (float(v) for v in self.candidates[index])
            result = yield (x, y)
            self._record(index, result)
            if k + 1 >= len(design):
                self._fit()
                if self.uncertainty_mm <= config.tolerance_mm and k + 1 < config.budget:
                    self.stop_reason = "tolerance"
                    return
        self.stop_reason = "budget"

    # -- pieces --------------------------------------------------------------------------

    def _chooser(self, design: list[int]) -> Generator[int | None, None, None]:
        """Candidate indices, one per probe (``None``: nothing left to probe): the initial
        design, then the acquisition's choices. It is advanced once per probe, after the
        previous probe is recorded (and the surrogate refitted), so it reads the results
        from the search's state."""
        for index in design:
            yield index if self.available[index] else self._choose()
        if self.config.acquisition == "trace":
            yield from self._trace_moves()
        while True:
            yield from self._confirmations()
            yield self._choose()

    def _usable(self) -> list[int]:
        """Probes (indices) that enter the surrogate and the brackets: the classified ones
        less the outvoted (``analysis.maps.outvoted_probes``, as the boundary estimate
        leaves them out)."""
        return self._sorted_probes()[0]

    def outvoted(self) -> list[int]:
        """Probes (indices) whose reading two re-probes beside them contradicted, as every
        neighbour did: left out as misreadings."""
        return self._sorted_probes()[1]

    def _sorted_probes(self) -> tuple[list[int], list[int]]:
        count, usable, outvoted = self._usable_cache
        if count != len(self.values):
            known = [i for i, v in enumerate(self.values) if v is not None]
            sides = [self.values[i] >= self.config.level for i in known]  # type: ignore[operator]
            dropped = {known[k] for k in outvoted_probes(self.points_xy_mm[known], sides)}
            usable = [i for i in known if i not in dropped]
            outvoted = sorted(dropped)
            self._usable_cache = (len(self.values), usable, outvoted)
        return usable, outvoted

    def _confirmations(self) -> Generator[int, None, None]:
        """Probes beside each lone reading not checked yet (``analysis.maps.lone_probes``:
        a classified probe whose side of the level every Delaunay neighbour contradicts):
        the free candidate nearest it within ``OUTVOTE_RADIUS_MM``, and if that one
        contradicts it too, the free candidate within the radius on its other side. Two
        contradicting re-probes outvote it (``analysis.maps.outvoted_probes``: left out of
        the surrogate, the brackets and the boundary estimate); a re-probe that agrees
        ends the check, the reading stands (a small feature, now confirmed). Two probes
        on either side keep a true reading close to a boundary (one of them falls on its
        side); a misreading far from the boundary costs two probes instead of a traced
        island."""
        while self.available.any():
            usable = self._usable()
            sides = [self.values[i] >= self.config.level for i in usable]  # type: ignore[operator]
            lone = [usable[k] for k in lone_probes(self.points_xy_mm[usable], sides)]
            lone = [i for i in lone if i not in self._checked]
            if not lone:
                return
            probe = lone[0]
            self._checked.add(probe)
            here = self.points_xy_mm[probe]
            first = self._beside(here, None)
            if first is None:
                continue  # nowhere free beside it: the reading stands
            self.confirmations.append(len(self.points))
            yield first
            again = self.values[-1]
            inside = self.values[probe] >= self.config.level  # type: ignore[operator]
            if again is None or (again >= self.config.level) == inside:
                continue  # unclassified, or it agrees: the reading stands
            second = self._beside(here, self.points_xy_mm[-1] - here)
            if second is None or not self.available.any():
                continue
            self.confirmations.append(len(self.points))
            yield second

    def _beside(self, point: np.ndarray, away: np.ndarray | None) -> int | None:
        """The free candidate within ``OUTVOTE_RADIUS_MM`` of ``point`` (mm): the nearest,
        or with ``away`` (a direction, mm) the one farthest along its opposite; ``None``
        if none is free there."""
        free = np.flatnonzero(self.available)
        offsets = self.candidates[free] - point
        gaps = np.hypot(*offsets.T)
        near = gaps <= OUTVOTE_RADIUS_MM
        if not near.any():
            return None
        free, offsets, gaps = free[near], offsets[near], gaps[near]
        score = gaps if away is None else offsets @ away  # most negative: the other side
        return int(free[int(np.argmin(score + self._jitter[free]))])

    def _initial_design(self) -> list[int]:
        """``initial_probes`` candidates spread over the region, in nearest-neighbour order.

        A third at equal arc length along the region's edge (from a seeded start), so the
        probes' hull covers the region; the rest from a Halton sequence (bases 2 and 3)
        shifted by a seeded random offset (a Cranley-Patterson rotation) over the region's
        bounding box, those inside it. Each point is snapped to the nearest candidate not
        within ``min_spacing_mm`` of one already chosen.
        """
        count = self.config.initial_probes
        region = self._grid.region
        minx, miny, maxx, maxy = region.bounds
        offset = self._design_rng.uniform(0.0, 1.0, 3)
        spacing = self.config.min_spacing_mm - 1e-9
        chosen: list[int] = []
        free = np.ones(self.candidates.shape[0], dtype=bool)

        def take(point: np.ndarray) -> None:
            nonlocal free
            d = np.hypot(*(self.candidates - point).T)
            d[~free] = np.inf
            index = int(np.argmin(d))
            chosen.append(index)
            free &= np.hypot(*(self.candidates - self.candidates[index]).T) >= spacing

        # a third on the region's edge, so the probes' hull covers it ...
        edge = region.exterior
        on_edge = count // 3
        for k in range(on_edge):
            if free.any():
                at = (k + offset[2]) / on_edge * edge.length
                take(np.asarray(edge.interpolate(at).coords[0]))
        # ... the rest spread over it
        n = 0
        while len(chosen) < count and free.any() and n < 10_000 + 100 * count:
            n += 1
            u = (np.array([_radical_inverse(n, 2), _radical_inverse(n, 3)]) + offset[:2]) % 1.0
            point = np.array([minx + u[0] * (maxx - minx), miny + u[1] * (maxy - miny)])
            if shapely.intersects_xy(region, point[0], point[1]):
                take(point)
        if not chosen:
            return []
        order = [chosen[0]]
        rest = chosen[1:]
        while rest:
            last = self.candidates[order[-1]]
            gaps = [float(np.hypot(*(self.candidates[i] - last))) for i in rest]
            order.append(rest.pop(int(np.argmin(gaps))))
        return order

    def _record(self, index: int, result: object) -> None:
        """Keep the probe (where it really was, and its P(class)); retire its neighbours."""
        point = self.candidates[index]
        value: float | None = None
        if isinstance(result, Mapping):
            x, y = result.get("x_mm"), result.get("y_mm")
            if isinstance(x, (int, float)) and isinstance(y, (int, float)):
                recorded = np.array([float(x), float(y)])
                # where the stage really was: the candidate itself unless it is off by
                # more than a stage step (then the recorded point is what was probed)
                if float(np.hypot(*(recorded - point))) > self.config.workspace.resolution_mm:
                    point = recorded
            probabilities = result.get("probabilities")
            if isinstance(probabilities, Mapping) and probabilities:
                if self.config.class_name not in probabilities:
                    raise PlanError(
                        f"{KIND}: the model has no class {self.config.class_name!r} "
                        f"(its classes: {', '.join(sorted(map(str, probabilities)))})"
                    )
                value = float(probabilities[self.config.class_name])
        self.points.append((float(point[0]), float(point[1])))
        self.values.append(value)
        self.available[index] = False
        near = np.hypot(*(self.candidates - point).T) < self.config.min_spacing_mm - 1e-9
        self.available &= ~near

    def _fit(self) -> None:
        """Refit the surrogate and update the map and the uncertainty."""
        config = self.config
        known = self._usable()
        if not known and len(self.values) >= config.initial_probes:
            raise PlanError(
                f"{KIND}: none of the first {len(self.values)} probes was classified; an "
                "active search needs a model (give the scan one)"
            )
        x = self.points_xy_mm[known]
        y = np.array([self.values[i] for i in known], dtype=np.float64)
        self.surrogate.fit(x, y)
        self.mean, self.std = self.surrogate.predict(self.candidates)
        self.uncertainty_mm = self._uncertainty_mm()

    def _uncertainty_mm(self) -> float:
        """Expected misplaced area (mm²) over the estimated boundary's length (mm)."""
        import contourpy

        config = self.config
        gap = np.abs(self.mean - config.level)
        wrong = _normal_cdf(-gap / np.maximum(self.std, 1e-12))
        area = float(wrong.sum()) * config.grid_mm**2
        grid = self._grid
        field = np.full((grid.y_mm.size, grid.x_mm.size), np.nan)
        field[grid.rows, grid.columns] = self.mean
        length = 0.0
        if grid.x_mm.size >= 2 and grid.y_mm.size >= 2:
            generator = contourpy.contour_generator(
                grid.x_mm, grid.y_mm, np.ma.masked_invalid(field)
            )
            for line in generator.lines(config.level):
                line = np.asarray(line)
                if line.shape[0] >= 2:
                    length += float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        self.level_length_mm = length
        return area / max(length, config.grid_mm)

    def _choose(self) -> int | None:
        """The next candidate (see the module docstring): with ``bisect``, whichever is
        wider, the widest bracket (half its length) or the largest gap (distance to the
        nearest probe) among candidates where the surrogate finds the boundary plausible;
        with ``straddle``, the best straddle score."""
        if not self.available.any():
            return None
        if self.config.acquisition in ("bisect", "trace"):
            return self._bisect_or_explore()
        return self._straddle()

    def _straddle(self) -> int:
        """The available candidate with the best straddle score net of travel cost."""
        config = self.config
        score = config.kappa * self.std - np.abs(self.mean - config.level) + self._jitter
        if self.points and config.travel_weight_per_s > 0:
            here = np.asarray(self.points[-1])
            score = score - config.travel_weight_per_s * _move_times_s(
                here, self.candidates, config.motion
            )
        score = np.where(self.available, score, -np.inf)
        return int(np.argmax(score))

    def _brackets(self) -> tuple[np.ndarray, np.ndarray]:
        """Edges of the classified probes' Delaunay triangulation whose ends lie on
        opposite sides of ``level``: their lengths (E,) mm and the ``level`` crossing
        (E, 2) mm of the probability linear along each (where the boundary estimate of
        ``analysis.maps.estimate_boundary`` crosses them)."""
        lengths, crossings, _, _ = self._bracket_edges()
        return lengths, crossings

    def _bracket_edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """As ``_brackets``, and each bracket's end at or above the level and its end
        below it ((E, 2) mm each)."""
        from scipy.spatial import Delaunay, QhullError

        known = self._usable()
        empty = (np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)))
        if len(known) < 3:
            return empty
        points = self.points_xy_mm[known]
        values = np.array([self.values[i] for i in known], dtype=np.float64)
        try:
            triangles = Delaunay(points).simplices
        except QhullError:
            return empty  # all on one line so far
        edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
        edges = np.unique(np.sort(edges, axis=1), axis=0)
        above = values >= self.config.level
        edges = edges[above[edges[:, 0]] != above[edges[:, 1]]]
        if edges.shape[0] == 0:
            return empty
        a, b = points[edges[:, 0]], points[edges[:, 1]]
        va, vb = values[edges[:, 0]], values[edges[:, 1]]
        t = np.clip((self.config.level - va) / (vb - va), 0.0, 1.0)
        a_above = (va >= self.config.level)[:, None]
        return (
            np.hypot(*(b - a).T),
            a + t[:, None] * (b - a),
            np.where(a_above, a, b),
            np.where(a_above, b, a),
        )

    def _bisect_or_explore(self) -> int:
        """Bisection of the widest boundary bracket, or exploration of the widest gap
        where the boundary may pass, both scored in mm (how far the boundary could be
        from where the probes put it) less the travel cost."""
        config = self.config
        free = np.flatnonzero(self.available)
        here = np.asarray(self.points[-1]) if self.points else None
        unclassified = self.points_xy_mm[[v is None for v in self.values]]

        def travel(points: np.ndarray) -> np.ndarray:
            if here is None or config.travel_weight_per_s <= 0:
                return np.zeros(points.shape[0])
            return config.travel_weight_per_s * _move_times_s(here, points, config.motion)

        best_index, best_score = None, -np.inf
        lengths, crossings = self._brackets()
        wide = np.flatnonzero(lengths > config.bracket_mm + 1e-9)
        if wide.size:
            score = lengths[wide] / 2.0 - travel(crossings[wide])
            for edge, value in zip(wide[np.argsort(-score, kind="stable")], np.sort(score)[::-1]):
                if unclassified.shape[0] and (
                    np.hypot(*(unclassified - crossings[edge]).T).min() < lengths[edge] / 2.0
                ):
                    continue  # a probe there told nothing (no contact): leave this bracket
                gaps = np.hypot(*(self.candidates[free] - crossings[edge]).T)
                nearest = int(np.argmin(gaps + self._jitter[free]))
                if gaps[nearest] < lengths[edge] / 2.0 - 1e-9:  # strictly inside the bracket
                    best_index, best_score = int(free[nearest]), float(value)
                    break
        plausible = free[np.abs(self.mean[free] - config.level) <= config.kappa * self.std[free]]
        if plausible.size and self.crossings:
            # the traced stretches are bracketed already: explore only away from them
            away = _distances(self.candidates[plausible], np.array(self.crossings)).min(axis=1)
            plausible = plausible[away > self._trace_spacing_mm]
        if plausible.size:
            probed = self.points_xy_mm
            gap = np.full(plausible.size, np.inf)
            for start in range(0, probed.shape[0], 256):
                chunk = probed[start : start + 256]
                d = np.hypot(
                    self.candidates[plausible, None, 0] - chunk[None, :, 0],
                    self.candidates[plausible, None, 1] - chunk[None, :, 1],
                ).min(axis=1)
                gap = np.minimum(gap, d)
            doubt = 2.0 * _normal_cdf(
                -np.abs(self.mean[plausible] - config.level)
                / np.maximum(self.std[plausible], 1e-12)
            )  # 1 on the surrogate's level line, towards 0 where it is sure
            score = gap * doubt - travel(self.candidates[plausible]) + self._jitter[plausible]
            k = int(np.argmax(score))
            if best_index is None or score[k] > best_score:
                best_index = int(plausible[k])
        return best_index if best_index is not None else self._straddle()

    # -- tracing -------------------------------------------------------------------------

    def _trace_width_mm(self) -> float:
        """The stations' bracket width, mm: ``trace_width_mm``, at least the candidate grid
        and the minimum spacing (two probes of a bracket must both be allowed)."""
        config = self.config
        return max(config.trace_width_mm, config.grid_mm, config.min_spacing_mm)

    def _trace_step_mm(self) -> float:
        """The spacing of the stations along the boundary, mm: ``trace_step_mm`` (at least
        twice the width), coarser when the budget left cannot trace the boundary at that
        spacing (``TRACE_PROBES_PER_STATION`` probes a station; the boundary's length taken
        as ``TRACE_LENGTH_MARGIN`` times the surrogate's level line, which smooths it), at
        most ``TRACE_MAX_COARSENING`` times coarser."""
        base = max(self.config.trace_step_mm, 2.0 * self._trace_width_mm())
        remaining = self.config.budget - len(self.points) - TRACE_START_PROBES
        if remaining <= 0:
            return TRACE_MAX_COARSENING * base
        length = TRACE_LENGTH_MARGIN * self.level_length_mm
        needed = length * TRACE_PROBES_PER_STATION / remaining
        return min(max(base, needed), TRACE_MAX_COARSENING * base)

    def _trace_moves(self) -> Generator[int | None, None, None]:
        """The ``trace`` acquisition after the initial design (see the module docstring):
        find a bracket away from the boundary traced so far and narrow it, trace the
        boundary from it both ways, again for every other part found; when there is
        none, one refinement pass (``_refine``), then bisect or explore."""
        refined = False
        while True:
            yield from self._confirmations()
            if not self.available.any():
                yield None
                return
            start = self._trace_start()
            if start is None and not refined:
                refined = True
                yield from self._refine()
                continue
            if start is None:
                yield self._bisect_or_explore()
            elif isinstance(start, int):
                yield start  # narrowing a bracket before tracing from it
            else:
                point, normal = start
                before = len(self.points)
                yield from self._trace(point, normal)
                if len(self.points) == before and not self.available.any():
                    yield None
                    return

    def _trace_start(self) -> int | tuple[np.ndarray, np.ndarray] | None:
        """Where to start a trace: the shortest bracket (see ``_brackets``) farther than a
        station spacing from every crossing traced (or tried) so far. If it is at most
        ``TRACE_START_WIDTHS`` trace widths long, its crossing (2,) mm and the boundary's
        normal there (2,) (unit, from inside to outside); if longer, the candidate that
        bisects it; ``None`` if there is no such bracket."""
        lengths, crossings, inside, outside = self._bracket_edges()
        if lengths.size == 0:
            return None
        known = [np.asarray(c) for c in self.crossings] + self._dead
        reach = self._trace_step_mm()
        eligible = np.ones(lengths.size, dtype=bool)
        if known:
            gaps = _distances(crossings, np.array(known)).min(axis=1)
            eligible &= gaps > reach
        unclassified = self.points_xy_mm[[v is None for v in self.values]]
        if unclassified.shape[0]:
            near = _distances(crossings, unclassified).min(axis=1)
            eligible &= near >= lengths / 2.0  # a probe there told nothing
        free = np.flatnonzero(self.available)
        short = TRACE_START_WIDTHS * self._trace_width_mm()
        for edge in np.flatnonzero(eligible)[np.argsort(lengths[eligible], kind="stable")]:
            if lengths[edge] <= short + 1e-9:
                return crossings[edge], self._normal_at(
                    crossings[edge], inside[edge], outside[edge]
                )
            if free.size:
                gaps = np.hypot(*(self.candidates[free] - crossings[edge]).T)
                nearest = int(np.argmin(gaps + self._jitter[free]))
                if gaps[nearest] < lengths[edge] / 2.0 - 1e-9:  # strictly inside it
                    return int(free[nearest])
            self._dead.append(crossings[edge].copy())  # cannot narrow it: leave it
        return None

    def _normal_at(self, point: np.ndarray, inside: np.ndarray, outside: np.ndarray) -> np.ndarray:
        """The boundary's unit normal (2,) at ``point`` (mm), from inside to outside: down
        the surrogate's mean (a plane fitted to it within 2 mm), or along the bracket from
        ``inside`` to ``outside`` when the surrogate is flat there or disagrees."""
        along = outside - inside
        along = along / max(float(np.hypot(*along)), 1e-12)
        offsets = self.candidates - point
        near = np.hypot(*offsets.T) <= 2.0
        if near.sum() >= 6:
            design = np.column_stack([offsets[near], np.ones(int(near.sum()))])
            coefficients = np.linalg.lstsq(design, self.mean[near], rcond=None)[0]
            gradient = coefficients[:2]
            size = float(np.hypot(*gradient))
            if size > 1e-9:
                normal = -gradient / size
                if float(normal @ along) >= 0.3:
                    return normal
        return along

    def _trace(self, point: np.ndarray, normal: np.ndarray) -> Generator[int, None, None]:
        """Trace the boundary from a bracket's crossing ``point`` (mm) with ``normal``:
        a station there, then stations along the boundary one way, then the other way
        from the first station (see ``_follow``)."""
        step = self._trace_step_mm()
        self._trace_spacing_mm = step
        self._dead.append(np.asarray(point, dtype=np.float64).copy())  # tried: not again
        first = yield from self._station(point, normal)
        if first is None:
            return
        self.crossings.append((float(first[0][0]), float(first[0][1])))
        path = [len(self.crossings) - 1]
        yield from self._follow(path, normal, 1.0, step)
        path.reverse()
        yield from self._follow(path, normal, -1.0, step)
        ends = np.array([self.crossings[path[0]], self.crossings[path[-1]]])
        closed = len(path) > 2 and float(np.hypot(*(ends[1] - ends[0]))) < 1.5 * step
        self._paths.append((path, closed))

    def _refine(self) -> Generator[int, None, None]:
        """The refinement pass, once every part of the boundary is traced: a station
        halfway between each two neighbouring crossings of every trace (on the chord's
        midpoint, across the chord), in order along the traces from the gap nearest the
        last probe, so that the boundary between stations is measured rather than bridged
        by the chord."""
        self.refined_from = len(self.points)
        gaps: list[tuple[float, np.ndarray, np.ndarray]] = []
        for path, closed in self._paths:
            order = path + path[:1] if closed else path
            for i, j in itertools.pairwise(order):
                a, b = np.asarray(self.crossings[i]), np.asarray(self.crossings[j])
                chord = b - a
                length = float(np.hypot(*chord))
                if length < 2.0 * self._trace_width_mm():
                    continue
                middle = (a + b) / 2.0
                normal = np.array([-chord[1], chord[0]]) / length
                nearest = int(np.argmin(np.hypot(*(self.candidates - middle).T)))
                ahead = int(np.argmin(np.hypot(*(self.candidates - middle - normal).T)))
                if self.mean[ahead] > self.mean[nearest]:
                    normal = -normal  # inside to outside: down the surrogate's mean
                gaps.append((length, middle, normal))
        if gaps and self.points:
            here = np.asarray(self.points[-1])
            first = int(np.argmin([np.hypot(*(g[1] - here)) for g in gaps]))
            gaps = gaps[first:] + gaps[:first]  # along the traces, from the nearest gap
        for _, middle, normal in gaps:
            found = yield from self._station(middle, normal)
            if found is not None:
                self.crossings.append((float(found[0][0]), float(found[0][1])))

    def _follow(
        self, path: list[int], normal: np.ndarray, sign: float, step: float
    ) -> Generator[int, None, None]:
        """Stations every ``step`` mm along the boundary beyond the last crossing of
        ``path`` (indices into ``crossings``, in travel order; extended in place).

        Each next crossing is predicted from the last ones (``_predict``) and found by a
        station there. It stops when the prediction comes back within half a step of a
        crossing found before (the trace has closed or met another), after a last
        station at the region's edge, or after two stations in a row found nothing (the
        next tries once more, twice as far ahead).
        """
        failures = 0
        inner = shapely.buffer(self._grid.region, -TRACE_EDGE_MARGIN_MM)
        while True:
            points = np.array([self.crossings[i] for i in path])
            # short steps while there are too few crossings to see the boundary bend
            ahead = min(step, TRACE_FIRST_STEP_MM * 2.0 ** (len(path) - 1)) * (failures + 1)
            target, normal = _predict(points, normal, sign, ahead, self._trace_width_mm())
            if self._joins(path, target, step):
                return
            last = points[-1]
            final = on_rim = False
            if not shapely.intersects_xy(inner, target[0], target[1]):
                edge = self._edge_station(last, target, normal, inner, step)
                if edge is None:
                    return
                target, normal, on_rim = edge
                final = True
            found = yield from self._station(target, normal, on_rim=on_rim)
            if found is None:
                failures += 1
                if failures >= 2 or final:
                    return
                continue
            failures = 0
            self.crossings.append((float(found[0][0]), float(found[0][1])))
            path.append(len(self.crossings) - 1)
            if final:
                return

    def _edge_station(
        self,
        last: np.ndarray,
        target: np.ndarray,
        normal: np.ndarray,
        inner: Any,
        step: float,
    ) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """The last station of a trace whose next crossing (``target``, mm) lies past the
        region's edge: where the move from the ``last`` crossing leaves the region, with
        the edge's direction as the station's line and its probes on the edge (the flag
        ``True``), so that the crossing is measured on the edge itself and the boundary
        estimate is pinned there rather than left to the sparse probes along the edge.
        When the boundary runs along the edge, a station just inside it across the
        boundary (``False``); ``None`` for none (``last`` is on the edge already, or
        the station just inside would be too close to it)."""
        region = self._grid.region
        rim = region.exterior
        if float(rim.distance(shapely.Point(*last))) <= 0.5 * self.config.workspace.resolution_mm:
            return None  # the last crossing is on the edge already
        end = _clip_to(region, last, target)
        if end is not None:
            at = float(rim.project(shapely.Point(*end)))
            ahead = np.asarray(rim.interpolate(min(at + 0.05, rim.length)).coords[0])
            behind = np.asarray(rim.interpolate(max(at - 0.05, 0.0)).coords[0])
            along = ahead - behind
            size = float(np.hypot(*along))
            if size > 1e-9:
                along = along / size
                cosine = float(along @ normal)
                if abs(cosine) >= TRACE_EDGE_MIN_COS:
                    return end, along if cosine > 0 else -along, True
        end = _clip_to(inner, last, target)
        if end is None or float(np.hypot(*(end - last))) < 0.4 * step:
            return None
        return end, normal, False

    def _joins(self, path: list[int], target: np.ndarray, step: float) -> bool:
        """Whether the move from the path's last crossing to ``target`` passes within half
        a ``step`` of a crossing other than the path's last three."""
        recent = set(path[-3:])
        others = [c for i, c in enumerate(self.crossings) if i not in recent]
        if not others:
            return False
        start = np.asarray(self.crossings[path[-1]])
        move = target - start
        length2 = float(move @ move)
        points = np.array(others)
        if length2 <= 0:
            gap = np.hypot(*(points - start).T)
        else:
            t = np.clip((points - start) @ move / length2, 0.0, 1.0)
            gap = np.hypot(*(points - (start + t[:, None] * move)).T)
        return bool(gap.min() < 0.5 * step)

    def _station(
        self, point: np.ndarray, normal: np.ndarray, *, on_rim: bool = False
    ) -> Generator[int, None, tuple[np.ndarray, bool] | None]:
        """Find where the boundary crosses the line through ``point`` along ``normal``
        (unit, inside to outside), both mm, to within the trace width w.

        The first probe is at ``point`` (the predicted crossing), the next one w further
        out if it was inside, w further in if it was outside; while the class has not
        flipped, further steps of w the same way (doubled after ``TRACE_PLAIN_STEPS``,
        at most ``TRACE_REACH_MM`` from ``point``), then bisection down to w. Steps are
        taken from where the last probe really was (the candidate grid moves it).
        Earlier probes close to a wanted point are reused. With ``on_rim`` (a station
        along the region's edge) only points on the edge are taken while there are any
        near. Returns the crossing (2,) mm,
        where P crosses the level linearly between the last probe on either side, and
        whether the last probe was inside; ``None`` if a probe was unclassified, no
        candidate was near a wanted point, or the class never flipped.
        """
        config = self.config
        width = self._trace_width_mm()
        tangent = np.array([-normal[1], normal[0]])
        used: list[int] = []
        spent = 0

        def sample(offset: float) -> Generator[int, None, tuple[float, int] | None]:
            """Probe (or reuse) near ``point + offset * normal``: its real offset and
            index among the probes, ``None`` if there is none or it was unclassified."""
            nonlocal spent
            wanted = point + offset * normal
            choice = on_rim and self._pick(wanted, normal, tangent, used, rim_only=True)
            choice = choice or self._pick(wanted, normal, tangent, used)
            if choice is None:
                return None
            kind, index = choice
            if kind == "candidate":
                yield index
                spent += 1
                index = len(self.points) - 1
            used.append(index)
            if self.values[index] is None:
                return None
            return float((self.points_xy_mm[index] - point) @ normal), index

        def inside(index: int) -> bool:
            value = self.values[index]
            return value is not None and value >= config.level

        near = yield from sample(0.0)
        far: tuple[float, int] | None = None
        if near is not None:
            same = inside(near[1])
            way = 1.0 if same else -1.0  # outwards from the inside, inwards from outside
            jump = width
            for count in range(TRACE_MAX_STEPS):
                if count >= TRACE_PLAIN_STEPS:
                    jump *= 2.0
                if abs(near[0] + way * jump) > TRACE_REACH_MM:
                    break
                probe = yield from sample(near[0] + way * jump)
                if probe is None:
                    break
                if inside(probe[1]) != same:
                    far = probe
                    break
                near = probe
            for _ in range(TRACE_MAX_STEPS):
                if far is None or abs(far[0] - near[0]) <= width * 1.05:
                    break
                probe = yield from sample((far[0] + near[0]) / 2.0)
                if probe is None:
                    break
                if inside(probe[1]) == same:
                    near = probe
                else:
                    far = probe
        self.station_probes.append(spent)
        if near is None or far is None:
            return None
        a, b = self.points_xy_mm[near[1]], self.points_xy_mm[far[1]]
        va, vb = self.values[near[1]], self.values[far[1]]
        assert va is not None and vb is not None
        t = min(max((config.level - va) / (vb - va), 0.0), 1.0) if vb != va else 0.5
        return a + t * (b - a), inside(used[-1])

    def _pick(
        self,
        wanted: np.ndarray,
        normal: np.ndarray,
        tangent: np.ndarray,
        used: list[int],
        *,
        rim_only: bool = False,
    ) -> tuple[str, int] | None:
        """The point to probe for ``wanted`` (mm): ``("probe", i)`` to reuse earlier
        classified probe i (not among ``used``), or ``("candidate", j)`` to probe free
        candidate j; whichever is closest within ``TRACE_SNAP`` trace widths (at least
        0.75 of the candidate grid), an offset along ``normal`` counting twice one along
        ``tangent``; with ``rim_only`` only points on the region's edge. ``None`` if
        neither is near (off the region, or crowded by unclassified probes)."""
        reach = max(TRACE_SNAP * self._trace_width_mm(), 0.75 * self.config.grid_mm)
        best: tuple[float, str, int] | None = None
        for kind, points, ids in (
            ("probe", self.points_xy_mm, None),
            ("candidate", self.candidates, np.flatnonzero(self.available)),
        ):
            if ids is None:
                ids = np.array(
                    [i for i in self._usable() if i not in used],
                    dtype=np.int64,
                )
            if ids.size == 0:
                continue
            offsets = points[ids] - wanted
            near = np.hypot(*offsets.T) <= reach
            ids, offsets = ids[near], offsets[near]
            if rim_only and ids.size:
                rim = self._grid.region.exterior
                gaps = shapely.distance(rim, shapely.points(points[ids]))
                on = gaps <= 0.5 * self.config.workspace.resolution_mm
                ids, offsets = ids[on], offsets[on]
            if ids.size == 0:
                continue
            score = (offsets @ normal) ** 2 + 0.25 * (offsets @ tangent) ** 2
            if kind == "candidate":
                score = score + self._jitter[ids]
            k = int(np.argmin(score))
            if best is None or float(score[k]) < best[0]:
                best = (float(score[k]), kind, int(ids[k]))
        return None if best is None else (best[1], best[2])


def _predict(
    points: np.ndarray, normal: np.ndarray, sign: float, ahead: float, width: float
) -> tuple[np.ndarray, np.ndarray]:
    """The next crossing ``ahead`` mm beyond the last of ``points`` ((K, 2) mm, in travel
    order) and the boundary's unit normal there, oriented like ``normal``.

    From one crossing: along the tangent, ``sign`` times ``normal`` turned a quarter turn
    anticlockwise. From two: along the line through them. From more: the last
    ``TRACE_FIT_POINTS`` crossings, in a frame along their chord, are fitted with
    ``y = a + b x + k x²/2`` by least squares (each crossing is only known to within a
    trace ``width``, SD about 0.3 width; the curvature k has a prior SD of
    ``1/TRACE_PRIOR_RADIUS_MM``, so that three noisy points do not bend the path), and
    the prediction follows the circle of curvature k (at most a radian ahead) from the
    fitted last point along the fitted heading.
    """
    last = points[-1]
    if points.shape[0] == 1:
        direction = sign * np.array([-normal[1], normal[0]])
        return last + ahead * direction, normal
    recent = points[-TRACE_FIT_POINTS:]
    chord = recent[-1] - recent[0]
    along = chord / max(float(np.hypot(*chord)), 1e-12)
    left = np.array([-along[1], along[0]])
    offset, slope, curvature = 0.0, 0.0, 0.0
    if recent.shape[0] >= 3:
        x = (recent - last) @ along
        y = (recent - last) @ left
        design = np.column_stack([np.ones_like(x), x, x * x / 2.0])
        noise = 0.3 * width
        prior = np.diag([0.0, 0.0, (noise * TRACE_PRIOR_RADIUS_MM) ** 2])
        offset, slope, curvature = np.linalg.solve(design.T @ design + prior, design.T @ y)
        curvature = float(np.clip(curvature, -1.0 / ahead, 1.0 / ahead))
    start = last + offset * left
    heading = along + slope * left
    heading = heading / float(np.hypot(*heading))
    side = np.array([-heading[1], heading[0]])
    turn = curvature * ahead
    if abs(turn) < 1e-9:
        target, tangent = start + ahead * heading, heading
    else:
        target = start + (heading * math.sin(turn) + side * (1.0 - math.cos(turn))) / curvature
        tangent = heading * math.cos(turn) + side * math.sin(turn)
    across = np.array([tangent[1], -tangent[0]])
    return target, across if float(across @ normal) >= 0 else -across


def _clip_to(region: Any, start: np.ndarray, end: np.ndarray) -> np.ndarray | None:
    """The last point of the segment from ``start`` towards ``end`` (mm) before it leaves
    ``region`` (a shapely polygon), or ``None`` if ``start`` is outside it."""
    from shapely.geometry import LineString, Point

    if not shapely.intersects_xy(region, start[0], start[1]):
        return None
    inside = shapely.intersection(LineString([tuple(start), tuple(end)]), region)
    if inside.is_empty:
        return None
    pieces = getattr(inside, "geoms", [inside])
    origin = Point(tuple(start))
    piece = min(pieces, key=lambda g: g.distance(origin))
    coordinates = shapely.get_coordinates(piece)
    far = coordinates[np.argmax(np.hypot(*(coordinates - start).T))]
    return np.asarray(far, dtype=np.float64)


@register_plan(KIND)
def active(
    roi_xy_mm: npt.ArrayLike,
    class_name: str,
    budget: int = 60,
    tolerance_mm: float = 0.0,
    seed: int = 0,
    travel_weight_per_s: float = 0.02,
    initial_probes: int | None = None,
    grid_mm: float = 0.5,
    min_spacing_mm: float | None = None,
    surrogate: str = "gp",
    surrogate_params: Mapping[str, Any] | None = None,
    kappa: float = DEFAULT_KAPPA,
    acquisition: str = "trace",
    bracket_mm: float | None = None,
    trace_step_mm: float = DEFAULT_TRACE_STEP_MM,
    trace_width_mm: float = DEFAULT_TRACE_WIDTH_MM,
    *,
    workspace: Workspace = _WORKSPACE,
    motion_model: MotionModel = _MOTION,
) -> ActivePlan:
    """An active boundary search for ``class_name`` inside an ROI polygon ((K, 2) mm).

    Args:
        roi_xy_mm: ROI vertices in the stage frame, mm (simple, non-zero area; as spokes).
        class_name: The class whose border is sought (a class of the scan's model).
        budget: At most this many probes.
        tolerance_mm: Stop early once the boundary uncertainty (the expected displacement
            of the estimated boundary, mm; see the module docstring) is at or below this
            (0: run to the budget).
        seed: Seed of the initial design and the tie-break: the same seed and results
            give the same targets.
        travel_weight_per_s: Score lost per second of stage move to a candidate (the
            straddle score is in probability units): 0 ignores travel.
        initial_probes: Space-filling probes before the first adaptive choice (default:
            a tenth of the budget, at least 6 and at most the budget).
        grid_mm: Spacing of the candidate grid, mm (rounded to the stage resolution).
        min_spacing_mm: Never probe closer than this to an earlier probe, mm (default:
            ``grid_mm``, so no point is probed twice).
        surrogate: Registered surrogate name (``gp``: ``GaussianProcessSurrogate``).
        surrogate_params: Keyword arguments of the surrogate (JSON-ready).
        kappa: Weight of the surrogate's SD in the straddle score (exploration).
        acquisition: ``trace`` (follow the boundary in stations once a bracket is
            found, then bisect and explore), ``bisect`` (split the widest boundary
            bracket or explore the widest plausible gap, whichever is wider) or
            ``straddle`` only; see the module docstring.
        bracket_mm: A bracket (a Delaunay edge between probes on either side of the
            level) this short or shorter is resolved, mm (default: twice ``grid_mm``).
        trace_step_mm: ``trace``: spacing of the stations along the boundary, mm (at
            least twice the trace width; coarser, up to 3 times, when the budget is too
            small to go round the boundary at this spacing).
        trace_width_mm: ``trace``: a station brackets the boundary between probes this
            far apart across it, mm (at least ``grid_mm`` and ``min_spacing_mm``).
        workspace: The bench's reachable XY range and resolution (candidates are clipped
            to it and saved with the plan).
        motion_model: Stage timing used for the travel cost.
    """
    if initial_probes is None:
        initial_probes = min(_count(KIND, "budget", budget, 1), max(6, round(budget / 10)))
    params: dict[str, Any] = {
        "roi_xy_mm": _as_points(KIND, "ROI polygon", roi_xy_mm).tolist(),
        "class_name": class_name,
        "budget": budget,
        "tolerance_mm": tolerance_mm,
        "seed": seed,
        "travel_weight_per_s": travel_weight_per_s,
        "initial_probes": initial_probes,
        "grid_mm": grid_mm,
        "surrogate": surrogate,
        "surrogate_params": dict(surrogate_params or {}),
        "workspace": {
            "x_mm": [float(v) for v in workspace.x_mm],
            "y_mm": [float(v) for v in workspace.y_mm],
            "resolution_mm": float(workspace.resolution_mm),
        },
        "motion": {
            "xy_rate_mm_s": float(motion_model.xy_rate_mm_s),
            "xy_accel_mm_s2": float(motion_model.xy_accel_mm_s2),
            "probe_s": float(motion_model.probe_s),
        },
        "level": DEFAULT_LEVEL,
        "kappa": kappa,
        "acquisition": acquisition,
        "trace_step_mm": trace_step_mm,
        "trace_width_mm": trace_width_mm,
    }
    if bracket_mm is not None:
        params["bracket_mm"] = bracket_mm
    if min_spacing_mm is not None:
        params["min_spacing_mm"] = min_spacing_mm
    config = _config(params)  # normalises numbers (and refuses bad ones) before saving
    params.update(
        budget=config.budget,
        tolerance_mm=config.tolerance_mm,
        seed=config.seed,
        travel_weight_per_s=config.travel_weight_per_s,
        initial_probes=config.initial_probes,
        grid_mm=config.grid_mm,
        kappa=config.kappa,
        bracket_mm=config.bracket_mm,
        min_spacing_mm=config.min_spacing_mm,
        trace_step_mm=config.trace_step_mm,
        trace_width_mm=config.trace_width_mm,
    )
    plan = ActivePlan(kind=KIND, params=params, targets=np.zeros((0, 2)))
    make_surrogate(plan.config.surrogate, plan.config.surrogate_params)  # refuse it now
    return plan
