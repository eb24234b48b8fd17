"""The ``active`` plan kind: ``ActivePlan`` and its builder ``active``.

Importing this module registers the kind (``register_plan_class`` and
``register_plan``), so that ``build_plan("active", ...)`` builds it and
``Plan.from_dict`` rebuilds a saved one as an ``ActivePlan``. Stage frame, mm, s.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from shapely.geometry import Polygon

from analysis.active.config import (
    DEFAULT_KAPPA,
    DEFAULT_LEVEL,
    DEFAULT_TRACE_STEP_MM,
    DEFAULT_TRACE_WIDTH_MM,
    KIND,
    MOTION,
    WORKSPACE,
    Config,
    parse_config,
)
from analysis.active.design import Candidates, candidate_grid
from analysis.active.search import ActiveSearch
from analysis.active.surrogate import make_surrogate
from analysis.planning import (
    MotionModel,
    Plan,
    PlanError,
    Workspace,
    _as_points,
    _count,
    register_plan,
    register_plan_class,
)


@register_plan_class(KIND)
@dataclass(frozen=True, eq=False, repr=False)
class ActivePlan(Plan):
    """An adaptive boundary search (see ``analysis.active``); built by ``active``.

    It has no fixed targets (``targets`` is empty): ``steps()`` chooses each one from the
    results so far. ``probe_count`` is the budget (an upper bound: the tolerance can stop
    it earlier); ``estimated_duration_s`` and ``travel_mm`` are estimates for a preview.
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.targets.shape[0]:
            raise PlanError(f"{KIND}: an adaptive plan has no fixed targets")
        config = parse_config(self.params)
        object.__setattr__(self, "_config", config)
        object.__setattr__(self, "_grid", candidate_grid(config))

    @property
    def config(self) -> Config:
        """The parsed parameters."""
        return self.__dict__["_config"]

    @property
    def grid(self) -> Candidates:
        """The candidate grid (points, their grid rows and columns, the region)."""
        return self.__dict__["_grid"]

    @property
    def candidates_xy_mm(self) -> npt.NDArray[np.float64]:
        """Every point the plan may probe, (M, 2) mm (inside the ROI and the workspace,
        on the stage resolution)."""
        return self.grid.points

    @property
    def region(self) -> Polygon:
        """The search region: the ROI clipped to the workspace (shapely polygon, mm)."""
        return self.grid.region

    @property
    def probe_count(self) -> int:
        """The budget: the most probes the plan will make."""
        return self.config.budget

    def _typical_move_mm(self) -> float:
        return math.sqrt(self.region.area / max(1, self.config.budget))

    def estimated_duration_s(self, model: MotionModel = MOTION) -> float:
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

    def validate(self, workspace: Workspace = WORKSPACE) -> None:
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
    workspace: Workspace = WORKSPACE,
    motion_model: MotionModel = MOTION,
) -> ActivePlan:
    """An active boundary search for ``class_name`` inside an ROI polygon ((K, 2) mm).

    Args:
        roi_xy_mm: ROI vertices in the stage frame, mm (simple, non-zero area; as spokes).
        class_name: The class whose border is sought (a class of the scan's model).
        budget: At most this many probes.
        tolerance_mm: Stop early once the boundary uncertainty (the expected displacement
            of the estimated boundary, mm; see ``analysis.active``) is at or below this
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
            ``straddle`` only; see ``analysis.active``.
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
    config = parse_config(params)  # normalises numbers (and refuses bad ones) before saving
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
