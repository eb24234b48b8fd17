"""The active plan's settings: its constants, and its parameters parsed and checked.

Lengths are mm in the stage frame, times s. ``parse_config`` turns a plan's saved
``params`` (JSON-ready, see ``analysis.active.plan.active``) into a ``Config``, refusing
a bad value with a ``PlanError`` that names the setting.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from analysis.planning import MotionModel, PlanError, Workspace, _as_points, _count, _length

KIND = "active"
WORKSPACE = Workspace()
"""The default bench workspace (the builder's ``workspace``)."""
MOTION = MotionModel()
"""The default stage timing (the builder's ``motion_model``)."""
DEFAULT_LEVEL = 0.5
DEFAULT_KAPPA = 1.96
MAX_CANDIDATES = 250_000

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


@dataclass(frozen=True)
class Config:
    """The plan's parameters, parsed and checked (see ``active`` for their meaning).

    ``roi`` is the ROI polygon's vertices (K, 2) mm in the stage frame; every length is
    mm (``grid_mm`` a whole number of stage steps), ``travel_weight_per_s`` is score per
    second of stage move.
    """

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


def _number(where: str, name: str, value: object, *, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise PlanError(f"{where}: {name} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise PlanError(f"{where}: {name} must be finite, got {number}")
    if minimum is not None and number < minimum:
        raise PlanError(f"{where}: {name} must be >= {minimum:g}, got {number:g}")
    return number


def _acquisition(value: object) -> str:
    if value not in ACQUISITIONS:
        raise PlanError(
            f"{KIND}: acquisition must be one of {', '.join(ACQUISITIONS)}, got {value!r}"
        )
    return str(value)


def parse_config(params: Mapping[str, Any]) -> Config:
    """The checked ``Config`` of a plan's ``params``; ``PlanError`` naming the first bad
    or missing setting (``roi_xy_mm``, ``class_name`` and ``budget`` are required)."""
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
    return Config(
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


def trace_width_mm(config: Config) -> float:
    """The stations' bracket width, mm: ``trace_width_mm``, at least the candidate grid
    and the minimum spacing (two probes of a bracket must both be allowed)."""
    return max(config.trace_width_mm, config.grid_mm, config.min_spacing_mm)
