"""A sweep's spec file (TOML): scenes x noise profiles x seeds x plans, as tasks.

::

    seeds = [0, 1, 2]                # every plan runs at each (a plan may set its own)
    profiles = ["evidence"]          # bundled noise profiles (hardware/sim/noise.toml)
    training = [12, 36]              # the classifier's whole contacts per material and
                                     # edge probes per outline (app.classifiers.scene_model)

    [[profile]]                      # a profile of its own: a bundled one, changed
    name = "loud-room"
    base = "evidence"
    audio = { hum_db = -48.0 }

    [[scene]]
    name = "concentric"              # a bundled scene ...
    class = "tpu"                    # the class whose boundary is sought
    circle = { center = [100.0, 100.0], radius = 18.0 }   # the ROI, stage mm, or
    # roi = [[80, 94], [120, 94], [120, 118], [80, 118]]

    [[scene]]
    file = "phantoms/flush.toml"     # ... or a scene file (relative to this spec)
    # without class and roi: the last sample's material, in its footprint's bounding
    # box grown by 4 mm (clipped to the stage)

    [[plan]]
    kind = "raster"                  # the 1 mm raster (params.step_mm)
    seeds = [0]

    [[plan]]
    kind = "spokes"
    counts = [4, 8, 12, 16]          # params: step_mm (1), margin_mm (0)

    [[plan]]
    kind = "active"                  # any registered plan kind (docs/EXTENDING.md)
    budgets = "auto"                 # a list, or "auto" (app.experiments.delineation.auto_budgets)
    params = { initial_probes = 12 }

A plan's builder gets ``params`` plus, where it takes them, the task's ``roi_xy_mm``,
``class_name``, ``seed``, ``budget`` (the largest) and ``workspace``. Errors name the
file and the field (``SceneError``); nothing runs until the whole spec is valid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import Polygon, box

from analysis.planning import PLAN_BUILDERS, PlanError, build_plan, load_plugins
from app.experiments.delineation import (
    CONTEXT_ARGUMENTS,
    DelineationTask,
    PlanSpec,
    auto_budgets,
    builder_arguments,
    raster_points,
    spokes_plans,
    stage_roi,
)
from hardware.errors import SceneError
from hardware.sim.fields import Fields, load_toml
from hardware.sim.noise import DEFAULT_PROFILE, NoiseProfile, bundled_profiles, noise_profile
from hardware.sim.scene import Scene, load_scene

ROI_GROWTH_MM = 4.0
"""A scene file without an ROI: its last sample's bounding box grown by this, mm."""
CIRCLE_VERTICES = 32
"""A circular ROI is this regular polygon."""
BUILT_IN_KINDS = ("raster", "spokes")


@dataclass(frozen=True)
class SceneSpec:
    """One scene of a sweep, resolved: its label, the scene, class and ROI (stage mm)."""

    label: str
    scene: Scene
    class_name: str
    roi: tuple[tuple[float, float], ...]
    training: tuple[int, int]


@dataclass(frozen=True)
class PlanEntry:
    """One ``[[plan]]``: the plan, its seeds, and how its budgets are chosen."""

    plan: PlanSpec
    seeds: tuple[int, ...]
    auto_budgets: bool
    auto_tenths: float


@dataclass(frozen=True)
class SweepSpec:
    """A parsed spec: what to sweep. ``tasks()`` expands it."""

    source: Path | None
    scenes: tuple[SceneSpec, ...]
    profiles: tuple[NoiseProfile, ...]
    plans: tuple[PlanEntry, ...]

    def tasks(self) -> list[DelineationTask]:
        """One task per (scene, profile, plan, seed), in that nesting order."""
        out: list[DelineationTask] = []
        for scene in self.scenes:
            plans = [(entry, self._resolved(entry, scene)) for entry in self.plans]
            for profile in self.profiles:
                for entry, plan in plans:
                    for seed in entry.seeds:
                        out.append(
                            DelineationTask(
                                scene_label=scene.label,
                                scene=scene.scene,
                                class_name=scene.class_name,
                                roi=scene.roi,
                                profile=profile.name,
                                noise=profile,
                                seed=seed,
                                plan=plan,
                                training=scene.training,
                            )
                        )
        return out

    def _resolved(self, entry: PlanEntry, scene: SceneSpec) -> PlanSpec:
        """The entry's plan with ``budgets = "auto"`` worked out on ``scene``."""
        if not entry.auto_budgets:
            return entry.plan
        roi, _ = stage_roi(_probe_task(scene, entry.plan))
        spoke_probes = [
            built.probe_count
            for other in self.plans
            if other.plan.kind == "spokes"
            for _, built in spokes_plans(_probe_task(scene, other.plan))
        ]
        initial = int(entry.plan.params.get("initial_probes", 0))
        budgets = auto_budgets(
            int(raster_points(roi).shape[0]), sorted(set(spoke_probes)), initial, entry.auto_tenths
        )
        return replace(entry.plan, budgets=budgets)


def load_spec(path: Path) -> SweepSpec:
    """Parse and check the spec file ``path`` (``SceneError`` naming file and field)."""
    return parse_spec(load_toml(path), source=path)


def parse_spec(table: dict[str, Any], *, source: Path | None = None) -> SweepSpec:
    """Parse a spec table; scene files are relative to ``source``'s folder."""
    prefix = f"{source.name}: " if source is not None else ""
    root = Fields(table, "", source=prefix)
    base = source.parent if source is not None else Path.cwd()
    seeds = _seeds(root, "seeds", (0,))
    training = _training(root, (12, 36))
    profiles = _profiles(root)
    scenes = tuple(_scene(f, base, training) for f in root.tables("scene", min_count=1))
    labels = [s.label for s in scenes]
    if len(set(labels)) != len(labels):
        raise root.error("scene", f"two scenes share a label ({labels}); give each a label")
    plans = tuple(
        _plan(f, index, seeds) for index, f in enumerate(root.tables("plan", min_count=1))
    )
    plan_labels = [p.plan.label for p in plans]
    if len(set(plan_labels)) != len(plan_labels):
        raise root.error("plan", f"two plans share a label ({plan_labels}); give each a label")
    root.reject_unknown()
    spec = SweepSpec(source, scenes, profiles, plans)
    for scene in scenes:
        for entry in plans:
            _check_plan_on(scene, entry, prefix)
    return spec


def _seeds(fields: Fields, key: str, default: tuple[int, ...]) -> tuple[int, ...]:
    value = fields.raw(key)
    if value is None:
        return default
    if not isinstance(value, list) or not value:
        raise fields.error(key, f"expected a non-empty list of seeds, got {value!r}")
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value):
        raise fields.error(key, f"seeds are whole numbers >= 0, got {value!r}")
    if len(set(value)) != len(value):
        raise fields.error(key, f"a seed appears twice in {value!r}")
    return tuple(int(v) for v in value)


def _training(fields: Fields, default: tuple[int, int]) -> tuple[int, int]:
    if fields.raw("training") is None:
        return default
    values = fields.floats("training", length=2)
    if not all(v == int(v) and v >= 0 for v in values) or values[0] < 2:
        raise fields.error(
            "training",
            "expected [whole contacts per material (>= 2), edge probes per outline (>= 0)]",
        )
    return int(values[0]), int(values[1])


def _profiles(root: Fields) -> tuple[NoiseProfile, ...]:
    names = root.raw("profiles")
    out: list[NoiseProfile] = []
    if names is not None:
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names) or not names:
            raise root.error("profiles", f"expected a list of profile names, got {names!r}")
        known = bundled_profiles()
        for name in names:
            if name not in known:
                raise root.error(
                    "profiles", f"no bundled profile {name!r}; bundled: {', '.join(sorted(known))}"
                )
            out.append(known[name])
    for fields in root.tables("profile"):
        name = fields.str("name")
        base_name = fields.str("base", DEFAULT_PROFILE)
        overrides = {
            device: fields.raw(device)
            for device in ("force", "audio", "camera")
            if fields.has(device)
        }
        fields.reject_unknown()
        profile = noise_profile(base_name, overrides, source=fields.where() + ".")
        out.append(replace(profile, name=name))
    if not out:
        out.append(noise_profile())
    names_seen = [p.name for p in out]
    if len(set(names_seen)) != len(names_seen):
        raise root.error("profile", f"two profiles share a name ({names_seen})")
    return tuple(out)


def _scene(fields: Fields, base: Path, training: tuple[int, int]) -> SceneSpec:
    has_name, has_file = fields.has("name"), fields.has("file")
    if has_name == has_file:
        raise fields.error("name", "give either name (a bundled scene) or file (a scene file)")
    if has_name:
        scene = load_scene(fields.str("name"))
        default_label = scene.name
    else:
        path = Path(fields.str("file"))
        path = path if path.is_absolute() else base / path
        if path.suffix != ".toml":
            raise fields.error("file", f"a scene file ends in .toml, got {path.name!r}")
        scene = load_scene(path)
        default_label = path.stem
    label = fields.str("label", default_label)
    materials = sorted({s.material for s in scene.samples})
    last = scene.samples[-1] if scene.samples else None
    class_name = fields.str("class", last.material if last is not None else None)
    if class_name not in materials:
        raise fields.error(
            "class", f"{class_name!r} is not a material of {label} ({', '.join(materials)})"
        )
    roi = _roi(fields, scene)
    scene_training = _training(fields, training)
    fields.reject_unknown()
    return SceneSpec(label, scene, class_name, roi, scene_training)


def _roi(fields: Fields, scene: Scene) -> tuple[tuple[float, float], ...]:
    travel = scene.stage.travel_mm
    stage = box(0.0, 0.0, float(travel[0]), float(travel[1]))
    if fields.has("roi") and fields.has("circle"):
        raise fields.error("roi", "give roi or circle, not both")
    if fields.has("roi"):
        vertices = tuple((p[0], p[1]) for p in fields.points("roi", dims=2, min_count=3))
        key = "roi"
    elif fields.has("circle"):
        circle = fields.table("circle")
        assert circle is not None
        cx, cy = circle.floats("center", length=2)
        radius = circle.float("radius", positive=True)
        circle.reject_unknown()
        vertices = tuple(
            (cx + radius * math.cos(a), cy + radius * math.sin(a))
            for a in np.linspace(0.0, 2 * math.pi, CIRCLE_VERTICES, endpoint=False)
        )
        key = "circle"
    else:
        if not scene.samples:
            raise fields.error("roi", "the scene has no sample to take a default ROI from")
        footprint = np.asarray(scene.samples[-1].footprint_xy_mm, dtype=np.float64)
        lo = np.maximum(footprint.min(axis=0) - ROI_GROWTH_MM, 0.5)
        hi = np.minimum(footprint.max(axis=0) + ROI_GROWTH_MM, np.asarray(travel[:2]) - 0.5)
        vertices = ((lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1]))
        key = "roi"
    polygon = Polygon(vertices)
    if not polygon.is_valid or polygon.area <= 0:
        raise fields.error(key, "the ROI must be a simple polygon with an area")
    if polygon.intersection(stage).area < 0.5 * polygon.area:
        raise fields.error(key, "the ROI lies (mostly) outside the stage travel")
    return tuple((float(x), float(y)) for x, y in vertices)


def _plan(fields: Fields, index: int, seeds: tuple[int, ...]) -> PlanEntry:
    kind = fields.str("kind")
    if kind not in BUILT_IN_KINDS and kind not in PLAN_BUILDERS:
        load_plugins()
        if kind not in PLAN_BUILDERS:
            known = sorted({*BUILT_IN_KINDS, *PLAN_BUILDERS})
            raise fields.error("kind", f"no plan kind {kind!r}; known: {', '.join(known)}")
    label = fields.str("label", kind)
    raw_params = fields.raw("params")
    if raw_params is not None and not isinstance(raw_params, dict):
        raise fields.error(
            "params", f"expected a table of the plan's parameters, got {raw_params!r}"
        )
    params = dict(raw_params or {})
    counts: tuple[int, ...] = ()
    if kind == "spokes":
        values = fields.floats("counts", min_length=1)
        if not all(v == int(v) and v >= 1 for v in values):
            raise fields.error("counts", f"spoke counts are whole numbers >= 1, got {values}")
        counts = tuple(int(v) for v in values)
    budgets: tuple[int, ...] = ()
    auto = False
    tenths = 2.0
    if kind not in BUILT_IN_KINDS:
        raw = fields.raw("budgets")
        if raw == "auto":
            auto = True
            tenths = fields.float("auto_tenths", 2.0, positive=True)
        elif raw is not None:
            values = fields.floats("budgets", min_length=1)
            if not all(v == int(v) and v >= 1 for v in values):
                raise fields.error("budgets", f"budgets are whole numbers >= 1, got {values}")
            budgets = tuple(sorted({int(v) for v in values}))
    for forbidden in CONTEXT_ARGUMENTS:
        if forbidden in params:
            raise fields.error(
                f"params.{forbidden}", "is set by the sweep for each task; leave it out"
            )
    plan_seeds = _seeds(fields, "seeds", seeds)
    fields.reject_unknown()
    return PlanEntry(PlanSpec(kind, label, params, counts, budgets), plan_seeds, auto, tenths)


MIN_STEP_MM = 0.1
"""The finest raster step a sweep takes, mm: the simulated indenter is a flat punch of
1 mm radius (``hardware.sim.contact.TIP_RADIUS_MM``), so probes a tenth of a millimetre
apart press on 95 % the same material, and a finer step is a typo (0.01 for 1.0)."""
MAX_RASTER_PROBES = 10_000
"""The most probes one raster task may have (a 1 mm raster of a 100 × 100 mm ROI)."""


def _check_plan_on(scene: SceneSpec, entry: PlanEntry, prefix: str) -> None:
    """Build the plan once on ``scene`` (targets only, nothing probed), so a bad
    parameter stops the sweep before it starts."""
    plan = entry.plan
    where = f"{prefix}plan {plan.label!r} on scene {scene.label!r}"
    try:
        if plan.kind == "raster":
            step = float(plan.params.get("step_mm", 1.0))
            unknown = set(plan.params) - {"step_mm"}
            if unknown or not step > 0:
                raise PlanError(f"raster takes params.step_mm > 0 only (got {plan.params})")
            if step < MIN_STEP_MM:
                raise PlanError(
                    f"params.step_mm = {step:g} mm is finer than the {MIN_STEP_MM:g} mm a probe "
                    "can tell apart (the paper's raster is 1 mm; is it a typo?)"
                )
            roi, _ = stage_roi(_probe_task(scene, plan))
            count = raster_points(roi, step).shape[0]
            if count < 3:
                raise PlanError("fewer than 3 raster points in the ROI")
            if count > MAX_RASTER_PROBES:
                raise PlanError(
                    f"params.step_mm = {step:g} mm makes a raster of {count:,} probes, over "
                    f"the {MAX_RASTER_PROBES:,} a sweep task may take; use a coarser step"
                )
        elif plan.kind == "spokes":
            unknown = set(plan.params) - {"step_mm", "margin_mm"}
            if unknown:
                raise PlanError(f"spokes takes params step_mm and margin_mm, not {unknown}")
            spokes_plans(_probe_task(scene, plan))
        else:
            task = _probe_task(scene, plan)
            _, workspace = stage_roi(task)
            budget = 100 if entry.auto_budgets else max(plan.budgets, default=None)
            build_plan(plan.kind, **builder_arguments(task, workspace, budget))
    except (PlanError, TypeError, ValueError) as error:
        raise SceneError(f"{where}: {error}") from None


def _probe_task(scene: SceneSpec, plan: PlanSpec) -> DelineationTask:
    return DelineationTask(
        scene.label, scene.scene, scene.class_name, scene.roi, "", noise_profile(), 0, plan
    )
