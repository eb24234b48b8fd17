"""How well a probe plan finds a boundary on the simulated bench: one task, scored.

A *delineation task* is one plan run on one simulated scene: a headless ``SimBench`` of
the scene under a noise profile and seed, a classifier trained on the simulator, a
region of interest (ROI) and the class whose boundary is sought. Every probe is a real
simulated probe (move, guarded descent, dwell, retract, the force trace and both
microphones synthesised), classified from its features alone
(``analysis.features.probe_features``): nothing about the boundary's position comes from
the ground truth, which only scores.

Scoring (the same for every plan): the probes' P(class) is turned into a boundary by
``analysis.maps.estimate_boundary`` (linear over the probes' Delaunay triangulation on
a 0.25 mm grid, its 0.5 line inside the ROI) and compared by
``analysis.maps.region_errors`` with the true region, the class's 0.5 line of
``World.material_at`` on a 0.1 mm grid: mean and Hausdorff boundary distance (mm) and
the symmetric-difference area (mm²) inside the ROI.

Plans and their rows (one row per budget):

* ``raster``: every point of a grid (1 mm by default, the paper's) inside the ROI, in
  boustrophedon order; one row.
* ``spokes``: the paper's method (``analysis.planning.spokes``) at each spoke count;
  one row per count. The counts share one task's probes (the points of 4 spokes are
  among those of 8), as if probed in one scan.
* any other registered plan (``active`` and plug-ins, ``analysis.planning.build_plan``):
  one run at the largest budget, driven through the step protocol; the row at budget B
  scores its first B probes.

Within a task a point is probed once (cached to the stage step). Scan time is the
``MotionModel`` estimate of the moves and probe cycles (``motion_s``); an adaptive plan's
own compute between probes is measured separately (``planner_s``), since it depends on
the machine, not on the plan.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import time
from collections.abc import Callable, Generator
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from shapely.geometry import Point, Polygon, box
from shapely.geometry.base import BaseGeometry

from analysis.features import audio_window, probe_features
from analysis.maps import GridMap, estimate_boundary, region_errors, region_from_grid
from analysis.models import Model
from analysis.planning import (
    PLAN_BUILDERS,
    MotionModel,
    Plan,
    Workspace,
    build_plan,
    load_plugins,
    raster,
    spokes,
)
from hardware.sim.bench import SimBench
from hardware.sim.noise import NoiseProfile
from hardware.sim.scene import Scene

MOTION = MotionModel()
"""Stage timing of every task's scan-time estimate (25 mm/s, 200 mm/s², 3.7 s per probe)."""
CACHE_STEPS_PER_MM = 320
"""A probe is cached by its position rounded to the stage step (1/320 mm)."""
CONTEXT_ARGUMENTS = ("roi_xy_mm", "class_name", "seed", "budget", "workspace")
"""What a task passes to a registered plan's builder when the builder takes it."""


class TaskError(ValueError):
    """A task that cannot be run as given (the message names the plan and the value)."""


@dataclass(frozen=True)
class PlanSpec:
    """One plan of a sweep: ``kind`` (``raster``, ``spokes`` or a registered kind),
    ``label`` (its name in the results) and its parameters.

    ``counts``: spokes only, the spoke counts. ``budgets``: an adaptive plan's probe
    budgets (the row at each scores that many first probes; empty: one row, the whole
    run). ``params``: passed to the builder (``step_mm`` of ``raster`` and ``spokes``,
    ``margin_mm`` of ``spokes``, anything ``build_plan(kind, ...)`` takes)."""

    kind: str
    label: str
    params: dict[str, Any] = field(default_factory=dict)
    counts: tuple[int, ...] = ()
    budgets: tuple[int, ...] = ()


@dataclass(frozen=True)
class DelineationTask:
    """Everything one task needs, resolved (picklable; a worker reads no file).

    Frames and units: stage frame, mm. ``roi``: the ROI polygon's vertices.
    ``training``: whole contacts per material and edge probes per sample outline of the
    classifier (``app.classifiers.scene_model.train_scene_model``, seed 0)."""

    scene_label: str
    scene: Scene
    class_name: str
    roi: tuple[tuple[float, float], ...]
    profile: str
    noise: NoiseProfile
    seed: int
    plan: PlanSpec
    training: tuple[int, int] = (12, 36)

    def identity(self) -> dict[str, Any]:
        """What the task's results depend on, JSON-ready (its ``task_id`` hashes it)."""
        return {
            "scene": self.scene_label,
            "scene_content": repr(replace(self.scene, source=None)),
            "class_name": self.class_name,
            "roi": [list(p) for p in self.roi],
            "profile": self.profile,
            "noise": repr(self.noise),
            "seed": self.seed,
            "plan": asdict(self.plan),
            "training": list(self.training),
        }

    @property
    def task_id(self) -> str:
        """16 hex digits naming the task; equal ids mean equal work."""
        text = json.dumps(self.identity(), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def model_key(self) -> tuple[str, str, tuple[int, int]]:
        """Tasks with equal keys share one classifier."""
        return (repr(replace(self.scene, source=None)), repr(self.noise), self.training)


class ProbeOracle:
    """Real probes on a headless ``SimBench``, classified by ``model``; cached by
    position (stage steps). ``__call__(x, y)`` (mm) gives ``{class: p}``, or ``None``
    where the tool made no contact."""

    def __init__(self, bench: SimBench, model: Model, roi: BaseGeometry) -> None:
        self.model = model
        self.bench = bench
        self.bench.home()
        minx, miny, maxx, maxy = roi.bounds
        xs, ys = np.meshgrid(np.linspace(minx, maxx, 41), np.linspace(miny, maxy, 41))
        top = float(
            self.bench.truth.surface(np.column_stack([xs.ravel(), ys.ravel()])).height_mm.max()
        )
        self.travel_z_mm = min(top + 3.0, self.bench.params.safe_z_mm)
        self.cache: dict[tuple[int, int], dict[str, float] | None] = {}
        self.probe_wall_s = 0.0

    def __call__(self, x: float, y: float) -> dict[str, float] | None:
        key = (round(x * CACHE_STEPS_PER_MM), round(y * CACHE_STEPS_PER_MM))
        if key in self.cache:
            return self.cache[key]
        started = time.perf_counter()
        bench = self.bench
        bench.move_to(x, y, self.travel_z_mm)
        trace = bench.probe()
        bench.retract(self.travel_z_mm)
        result = None
        if trace.contact_index is not None:
            t0, t1 = audio_window(trace)
            clip = bench.audio.clip(
                min(t0, float(trace.time_s[0])), max(t1, float(trace.time_s[-1]))
            )
            features = probe_features(trace, clip)
            row = self.model.predict_proba([features])[0]
            result = {c: float(p) for c, p in zip(self.model.classes, row)}
        self.cache[key] = result
        self.probe_wall_s += time.perf_counter() - started
        return result


def true_region(
    bench: SimBench, class_name: str, roi: BaseGeometry, step_mm: float = 0.1
) -> BaseGeometry:
    """Where ``class_name`` is on top inside the ROI (scoring only), from the ground
    truth's ``material_at`` on a ``step_mm`` grid."""
    minx, miny, maxx, maxy = roi.bounds
    x = np.arange(minx - step_mm, maxx + 2 * step_mm, step_mm)
    y = np.arange(miny - step_mm, maxy + 2 * step_mm, step_mm)
    gx, gy = np.meshgrid(x, y)
    materials = bench.truth.material_at(np.column_stack([gx.ravel(), gy.ravel()]))
    inside = np.array([m == class_name for m in materials], dtype=np.float64).reshape(gx.shape)
    return region_from_grid(GridMap(x, y, inside), roi, 0.5)


def score(
    points: np.ndarray,
    probabilities: list,
    class_name: str,
    roi_vertices: tuple[tuple[float, float], ...],
    roi: BaseGeometry,
    truth: BaseGeometry,
) -> dict[str, float]:
    """The boundary that probes at ``points`` ((N, 2) mm) with ``probabilities`` give,
    against ``truth``: ``mean_mm``, ``hausdorff_mm``, ``symmetric_difference_mm2``."""
    estimate = estimate_boundary(
        points, probabilities, class_name=class_name, roi_xy_mm=list(roi_vertices)
    )
    errors = region_errors(estimate.regions[class_name], truth, roi)
    return {
        "mean_mm": round(errors.mean_mm, 4),
        "hausdorff_mm": round(errors.hausdorff_mm, 4),
        "symmetric_difference_mm2": round(errors.symmetric_difference_mm2, 3),
    }


def raster_points(roi: BaseGeometry, step_mm: float = 1.0) -> np.ndarray:
    """The ``step_mm`` raster over the ROI's bounding box, on whole multiples of the step,
    the points inside the ROI ((N, 2) mm, boustrophedon order)."""
    minx, miny, maxx, maxy = roi.bounds
    x0, y0 = math.ceil(minx / step_mm) * step_mm, math.ceil(miny / step_mm) * step_mm
    n = math.floor((maxx - x0) / step_mm + 1e-9) + 1
    m = math.floor((maxy - y0) / step_mm + 1e-9) + 1
    centre = (x0 + (n - 1) * step_mm / 2, y0 + (m - 1) * step_mm / 2)
    plan = raster(centre, n, m, step_mm)
    inside = roi.buffer(1e-9)
    keep = [i for i, (x, y) in enumerate(plan.targets) if inside.covers(Point(x, y))]
    return plan.targets[keep]


def stage_roi(task: DelineationTask) -> tuple[BaseGeometry, Workspace]:
    """The task's ROI clipped to the stage travel, and the stage's workspace."""
    travel = task.scene.stage.travel_mm
    workspace = Workspace(x_mm=(0.0, float(travel[0])), y_mm=(0.0, float(travel[1])))
    roi = Polygon(task.roi).intersection(box(0.0, 0.0, float(travel[0]), float(travel[1])))
    return roi, workspace


def auto_budgets(
    raster_probes: int, spoke_probes: list[int], initial_probes: int, tenths: float = 2.0
) -> tuple[int, ...]:
    """Budgets at which to score an adaptive plan: every 10 from 20, a tenth of the 1 mm
    raster's probes (at least ``initial_probes + 1``), each spokes plan's probe count,
    up to the largest of those and ``tenths`` tenths of the raster."""
    tenth = max(initial_probes + 1, raster_probes // 10)
    top = max([*spoke_probes, math.ceil(tenths * tenth)])
    budgets = set(range(20, top + 1, 10)) | set(spoke_probes) | {tenth, top}
    return tuple(sorted(b for b in budgets if b > initial_probes))


def spokes_plans(task: DelineationTask) -> list[tuple[int, Plan]]:
    """The spokes plan of each of the task's spoke counts on its ROI (planning only):
    ``params.step_mm`` (default 1 mm) and ``params.margin_mm`` (default 0)."""
    _, workspace = stage_roi(task)
    step = float(task.plan.params.get("step_mm", 1.0))
    margin = float(task.plan.params.get("margin_mm", 0.0))
    return [
        (count, spokes(list(task.roi), count, step, margin, workspace=workspace))
        for count in task.plan.counts
    ]


def builder_arguments(task: DelineationTask, workspace: Workspace, budget: int | None) -> dict:
    """The plan's params plus the task's context (``CONTEXT_ARGUMENTS``), where its
    builder takes them."""
    builder = PLAN_BUILDERS.get(task.plan.kind)
    if builder is None:
        load_plugins()
        builder = PLAN_BUILDERS.get(task.plan.kind)
    if builder is None:  # build_plan says which kinds there are
        return dict(task.plan.params)
    accepted = inspect.signature(builder).parameters
    context: dict[str, Any] = {
        "roi_xy_mm": [list(p) for p in task.roi],
        "class_name": task.class_name,
        "seed": task.seed,
        "workspace": workspace,
    }
    if budget is not None:
        context["budget"] = budget
    chosen = {k: v for k, v in context.items() if k in accepted and k not in task.plan.params}
    return {**task.plan.params, **chosen}


@dataclass
class StepRun:
    """A plan driven through the step protocol: where it probed, what it was told, and
    the plan's own compute time (s) before each target."""

    points: np.ndarray
    probabilities: list
    compute_s: list[float] = field(default_factory=list)


def drive(plan: Plan, oracle: Callable[[float, float], dict[str, float] | None]) -> StepRun:
    """Run ``plan``'s steps against ``oracle``, timing the plan between probes."""
    steps: Generator = plan.steps()
    points: list[tuple[float, float]] = []
    probabilities: list = []
    compute: list[float] = []
    started = time.perf_counter()
    try:
        target = next(steps)
    except StopIteration:
        return StepRun(np.zeros((0, 2)), [], [time.perf_counter() - started])
    compute.append(time.perf_counter() - started)
    while True:
        x, y = float(target[0]), float(target[1])
        result = oracle(x, y)
        points.append((x, y))
        probabilities.append(result)
        started = time.perf_counter()
        try:
            target = steps.send({"probabilities": result, "x_mm": x, "y_mm": y})
        except StopIteration:
            break
        finally:
            compute.append(time.perf_counter() - started)
    return StepRun(np.array(points, dtype=np.float64).reshape(-1, 2), probabilities, compute)


def run_task(task: DelineationTask, model: Model) -> list[dict[str, Any]]:
    """Run ``task`` with the classifier ``model``: one dict per budget (probe count,
    errors in mm and mm², ``motion_s``, ``planner_s``), in budget order, each with the
    scene's ``roi_area_mm2`` and ``true_boundary_mm``. Raises ``TaskError`` for a plan
    that cannot run, and whatever the plan or the bench raise."""
    roi, workspace = stage_roi(task)
    if roi.is_empty or roi.area <= 0:
        raise TaskError(f"{task.scene_label}: the ROI lies outside the stage travel")
    bench = SimBench(task.scene, seed=task.seed, noise=task.noise)
    oracle = ProbeOracle(bench, model, roi)
    truth = true_region(bench, task.class_name, roi)

    def scored(points: np.ndarray, probabilities: list) -> dict[str, float]:
        return score(points, probabilities, task.class_name, task.roi, roi, truth)

    rows: list[dict[str, Any]] = []
    plan = task.plan
    if plan.kind == "raster":
        grid = raster_points(roi, float(plan.params.get("step_mm", 1.0)))
        probabilities = [oracle(float(x), float(y)) for x, y in grid]
        rows.append(
            {
                "probes": int(grid.shape[0]),
                **scored(grid, probabilities),
                "motion_s": round(MOTION.plan_duration_s(grid), 1),
                "planner_s": 0.0,
            }
        )
    elif plan.kind == "spokes":
        if not plan.counts:
            raise TaskError(f"{plan.label}: spokes needs counts (spokes per plan)")
        for count, built in spokes_plans(task):
            probabilities = [oracle(float(x), float(y)) for x, y in built.targets]
            rows.append(
                {
                    "n_spokes": count,
                    "probes": built.probe_count,
                    **scored(built.targets, probabilities),
                    "motion_s": round(built.estimated_duration_s(MOTION), 1),
                    "planner_s": 0.0,
                }
            )
    else:
        top = max(plan.budgets) if plan.budgets else None
        built = build_plan(plan.kind, **builder_arguments(task, workspace, top))
        run = drive(built, oracle)
        for budget in plan.budgets or (None,):
            n = run.points.shape[0] if budget is None else min(budget, run.points.shape[0])
            compute = float(sum(run.compute_s[: n + 1]))
            rows.append(
                {
                    "budget": budget,
                    "probes": n,
                    **scored(run.points[:n], run.probabilities[:n]),
                    "motion_s": round(MOTION.plan_duration_s(run.points[:n]), 1),
                    "planner_s": round(compute, 3),
                }
            )
    scene = {
        "roi_area_mm2": round(roi.area, 1),
        "true_boundary_mm": round(truth.boundary.difference(roi.boundary.buffer(1e-7)).length, 1),
        "distinct_probes": len(oracle.cache),
        "probe_wall_s": round(oracle.probe_wall_s, 2),
    }
    return [{**row, **scene} for row in rows]


def reach(rows: list[dict[str, Any]], mark: float) -> int | None:
    """Smallest probe count from which ``mean_mm`` stays <= ``mark`` (None: never)."""
    reached = None
    for row in sorted(rows, key=lambda r: r["probes"], reverse=True):
        if row["mean_mm"] <= mark:
            reached = row["probes"]
        else:
            break
    return reached
