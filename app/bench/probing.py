"""One palpation from the command line: move, probe, retract, compute features."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from analysis.features import audio_window, force_features, probe_features
from app.bench.build import Bench
from hardware.interfaces import AudioClip, ProbeSettings, ProbeTrace
from hardware.sim.bench import SimBench


@dataclass(frozen=True)
class ProbeResult:
    """A finished probe with its recordings and features."""

    trace: ProbeTrace
    clip: AudioClip | None
    features: dict[str, float]
    sample: str | None


def resolve_target(
    bench: Bench, sample: str | None, x_mm: float | None, y_mm: float | None
) -> tuple[float, float, str | None]:
    """Where to probe: the centre of ``sample`` (simulated bench) or the given (x, y), mm."""
    if (x_mm is None) != (y_mm is None):
        raise ValueError("give both --x and --y, or neither")
    if x_mm is not None and y_mm is not None:
        if sample is not None:
            raise ValueError("give either --sample or --x/--y, not both")
        return x_mm, y_mm, None
    if not isinstance(bench.motion, SimBench):
        raise ValueError("the real bench has no named samples: give --x and --y in mm")
    sim = bench.motion
    if sample is None:
        sample = sim.scene.samples[0].name
    cx, cy = sim.scene.sample(sample).center_xy_mm
    return cx, cy, sample


def probe_once(
    bench: Bench,
    x_mm: float,
    y_mm: float,
    settings: ProbeSettings,
    *,
    sample: str | None = None,
) -> ProbeResult:
    """Home if needed, probe at (x, y) mm, retract, and compute every feature."""
    motion = bench.motion
    if not motion.homed:
        motion.home()
    motion.move_to(x_mm, y_mm, bench.safe_z_mm)
    try:
        trace = motion.probe(settings)
    finally:
        if motion.alarm() is None:
            motion.retract()
    clip = None
    if bench.audio is not None:
        t0, t1 = audio_window(trace)
        clip = bench.audio.clip(min(t0, float(trace.time_s[0])), max(t1, float(trace.time_s[-1])))
    if trace.contact_index is None:
        features: dict[str, float] = {"peak_force_n": trace.peak_force_n}
    else:
        features = probe_features(trace, clip)
    return ProbeResult(trace=trace, clip=clip, features=features, sample=sample)


def result_summary(result: ProbeResult, scene: str) -> dict[str, Any]:
    """The JSON object ``delineate probe --json`` prints."""
    trace = result.trace
    out: dict[str, Any] = {
        "scene": scene,
        "sample": result.sample,
        "x_mm": round(trace.x_mm, 4),
        "y_mm": round(trace.y_mm, 4),
        "stop_reason": trace.stop_reason.value,
        "peak_force_n": round(trace.peak_force_n, 5),
        "n_samples": int(trace.time_s.size),
        "duration_s": round(trace.duration_s, 4),
    }
    if trace.contact_index is not None:
        force = force_features(trace)
        out.update(
            stiffness_n_per_mm=round(force.stiffness_n_per_mm, 5),
            indentation_mm=round(force.indentation_mm, 5),
            smoothness=round(force.smoothness, 6),
            contact_z_mm=round(float(trace.tool_z_mm[trace.contact_index]), 4),
        )
        for name in result.clip.channel_names if result.clip is not None else ():
            prefix = f"mic_{name}_mfcc_"
            out[f"mfcc_{name}"] = [
                round(v, 4) for k, v in result.features.items() if k.startswith(prefix)
            ]
    else:
        out.update(stiffness_n_per_mm=None, indentation_mm=None, smoothness=None)
    if result.clip is not None:
        rms = np.sqrt(np.mean(result.clip.samples.astype(np.float64) ** 2, axis=0))
        out["audio_rms"] = {n: float(f"{r:.4g}") for n, r in zip(result.clip.channel_names, rms)}
    return out
