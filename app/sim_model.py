"""A classifier for a simulated scene, trained on the simulator itself.

The console colours probes by a classifier's probabilities. On the simulated bench,
with no model given, ``delineate serve`` trains one the way a lab would on its own
samples: probes on every material of the scene (on a separate, headless copy of the
bench, so the watched bench does not move), labelled from where they were made.
"""

from __future__ import annotations

import logging

import numpy as np

from analysis.features import audio_window, probe_features
from analysis.models import Model, train
from hardware.sim.bench import SimBench
from hardware.sim.scene import Scene

log = logging.getLogger(__name__)


def exposed_points(
    bench: SimBench, material: str, count: int, *, clearance_mm: float = 2.5, seed: int = 0
) -> np.ndarray:
    """Up to ``count`` (x, y) mm where ``material`` is on top with ``clearance_mm`` of it
    all around (so a probe there hits only that material), spread over the samples."""
    rng = np.random.default_rng(seed)
    truth = bench.truth
    found: list[np.ndarray] = []
    ring = clearance_mm * np.array(
        [[np.cos(a), np.sin(a)] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    )
    for sample in bench.scene.samples:
        if sample.material != material:
            continue
        footprint = np.asarray(sample.footprint_xy_mm, dtype=np.float64)
        lo, hi = footprint.min(axis=0), footprint.max(axis=0)
        candidates = rng.uniform(lo, hi, size=(count * 40, 2))
        for point in candidates:
            around = np.vstack([point, point + ring])
            if all(m == material for m in truth.material_at(around)):
                found.append(point)
                if len(found) >= count:
                    return np.array(found)
    return np.array(found).reshape(-1, 2)


def train_scene_model(
    scene: Scene | str, *, per_material: int = 12, kind: str = "svm", seed: int = 0
) -> Model:
    """An SVM (or MLP) over all sensors, trained on ``per_material`` simulated probes of
    each material the scene has; raises ``ValueError`` for a scene with one material."""
    bench = SimBench(scene, seed=seed + 7)
    bench.home()
    rows: list[dict[str, float]] = []
    labels: list[str] = []
    materials = sorted({s.material for s in bench.scene.samples})
    if len(materials) < 2:
        raise ValueError(f"scene {bench.scene.name} has one material: nothing to tell apart")
    for material in materials:
        points = exposed_points(bench, material, per_material, seed=seed)
        for x, y in points:
            top = float(bench.truth.surface(np.array([[x, y]])).height_mm[0])
            travel = min(top + 3.0, bench.params.safe_z_mm)
            bench.move_to(float(x), float(y), travel)
            trace = bench.probe()
            bench.retract(travel)
            if trace.contact_index is None:
                continue
            t0, t1 = audio_window(trace)
            clip = bench.audio.clip(
                min(t0, float(trace.time_s[0])), max(t1, float(trace.time_s[-1]))
            )
            rows.append(probe_features(trace, clip))
            labels.append(material)
    model, metrics = train(rows, labels, kind=kind, sensors="all", seed=seed, cv_folds=3)
    log.info(
        "trained a %s on %d simulated probes of %s: held-out accuracy %.2f",
        kind,
        len(rows),
        ", ".join(materials),
        metrics.accuracy,
    )
    return model
