"""Beyond the paper: how classification accuracy per sensor set depends on the
microphones' signal-to-noise ratio and on the contact speed, so a lab can see where
fusion starts to pay and what a louder or faster contact would buy.

Each setting is a fresh simulated bench (``materials``), a small raster on each of the
paper's four materials, each alone in one fixture (``app.experiments.material_rasters``), and an SVM
per sensor set, cross-validated. The SNR is changed by moving every audio noise source
of the profile (floor, hum, vibration, stepper) by the same number of dB, and measured,
not assumed: in each probe's feature window, the power of the contact sounds alone (the
simulator keeps them apart) over the power of everything else the microphones heard
there (the stepper, the hum, the floor, the table).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from analysis.models import SENSOR_SETS, train
from app.experiments.material_rasters import fixture_rasters
from hardware.interfaces import AudioClip, ProbeSettings
from hardware.sim.bench import SimBench
from hardware.sim.noise import AudioNoise, NoiseProfile

MATERIALS = ("pla15", "pla5", "tpu", "porcine")
NOISE_OFFSETS_DB = (-30.0, -20.0, -10.0, 0.0, 10.0)
"""How far every audio noise source is moved from the profile's level, dB."""
CONTACT_SPEEDS_MM_S = (0.5, 1.0, 2.0, 4.0)
"""The recorded descent's feed (the contact speed), mm/s; the paper's is 1."""


def shifted(audio: AudioNoise, offset_db: float) -> AudioNoise:
    """``audio`` with every noise source moved by ``offset_db`` (kept at most 0 dB)."""

    def move(level: float | None) -> float | None:
        return None if level is None else min(0.0, level + offset_db)

    return dataclasses.replace(
        audio,
        floor_db=move(audio.floor_db),
        hum_db=move(audio.hum_db),
        vibration_db=move(audio.vibration_db),
        motor_tone_db=move(audio.motor_tone_db),
        motor_noise_db=move(audio.motor_noise_db),
    )


def _dataset(
    noise: NoiseProfile, settings: ProbeSettings, n: int, seed: int
) -> tuple[list[dict[str, float]], list[str], float]:
    """Features and labels of an n x n raster (2 mm) on each material, each in the same
    fixture (``app.experiments.material_rasters``), and the measured microphone SNR (dB, both
    channels' power together)."""
    bench = SimBench("materials", seed=seed, noise=noise)
    bench.home()
    rows, labels, signal, background = [], [], [], []
    microphones = bench.audio
    for probe in fixture_rasters(bench, MATERIALS, n, 2.0, settings):
        rows.append(probe.features)
        labels.append(probe.material)
        t0, t1 = probe.window_s
        heard = _cut(probe.clip, t0, t1).astype(np.float64)
        contact = microphones.contact_sounds(t0, t1).astype(np.float64)
        signal.append(float(np.mean(contact**2)))
        background.append(float(np.mean((heard - contact) ** 2)))
    return rows, labels, snr_db(float(np.mean(signal)), float(np.mean(background)))


def _cut(clip: AudioClip, t0_s: float, t1_s: float) -> np.ndarray:
    """The samples (N, 2) of ``clip`` between host times ``t0_s`` and ``t1_s``, cut as
    ``SimMicrophones.clip(t0_s, t1_s)`` would cut them, without synthesising them again."""
    start = int(round(clip.start_s * clip.rate_hz))
    first = int(round(t0_s * clip.rate_hz)) - start
    last = int(round(t1_s * clip.rate_hz)) - start
    return clip.samples[first:last]


def snr_db(signal_power: float, noise_power: float) -> float:
    """10 log10 of a power ratio; +inf without noise, -inf without signal."""
    if noise_power <= 0:
        return math.inf
    if signal_power <= 0:
        return -math.inf
    return 10.0 * math.log10(signal_power / noise_power)


def _accuracies(rows, labels, seed: int, folds: int) -> dict[str, Any]:
    """Cross-validated SVM accuracy per sensor set (0–1), and under ``"sd"`` each one's
    SD over the folds."""
    out: dict[str, Any] = {"sd": {}}
    for sensors in SENSOR_SETS:
        _, metrics = train(rows, labels, kind="svm", sensors=sensors, seed=seed, cv_folds=folds)
        out[sensors] = metrics.cv_accuracy_mean
        out["sd"][sensors] = metrics.cv_accuracy_sd
    return out


def sensitivity(
    noise: NoiseProfile,
    *,
    n: int = 4,
    seed: int = 0,
    folds: int = 3,
    offsets_db: Sequence[float] = NOISE_OFFSETS_DB,
    speeds_mm_s: Sequence[float] = CONTACT_SPEEDS_MM_S,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """SVM accuracy (cross-validated) per sensor set against the microphones' measured
    SNR (the profile's audio noise moved by each of ``offsets_db``) and against the
    contact speed (each of ``speeds_mm_s``, mm/s, at the profile's noise). Each row holds
    the setting, the measured ``snr_db``, the accuracy (0–1) per sensor set and, under
    ``"sd"``, its SD over the folds."""
    by_snr = []
    for offset in offsets_db:
        moved = dataclasses.replace(noise, audio=shifted(noise.audio, offset))
        rows, labels, snr = _dataset(moved, ProbeSettings(), n, seed)
        by_snr.append(
            {"offset_db": offset, "snr_db": snr, **_accuracies(rows, labels, seed, folds)}
        )
        if progress:
            progress(f"noise {offset:+.0f} dB: SNR {snr:.1f} dB")
    by_speed = []
    default_feed = ProbeSettings().feed_mm_s
    for speed in speeds_mm_s:
        same = [r for r in by_snr if r["offset_db"] == 0.0] if speed == default_feed else []
        if same:  # the profile's noise at the default feed: that dataset is measured already
            figures = {k: v for k, v in same[0].items() if k != "offset_db"}
            by_speed.append({"speed_mm_s": speed, **figures})
            continue
        rows, labels, snr = _dataset(noise, ProbeSettings(feed_mm_s=speed), n, seed)
        by_speed.append(
            {"speed_mm_s": speed, "snr_db": snr, **_accuracies(rows, labels, seed, folds)}
        )
        if progress:
            progress(f"contact at {speed:g} mm/s: SNR {snr:.1f} dB")
    return {"by_snr": by_snr, "by_speed": by_speed, "probes_per_material": n * n}


def sensitivity_figure(result: dict[str, Any], path) -> None:
    """Accuracy per sensor set against SNR (left) and contact speed (right), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    for sensors in SENSOR_SETS:
        for ax, rows, key in (
            (a, result["by_snr"], "snr_db"),
            (b, result["by_speed"], "speed_mm_s"),
        ):
            x = np.array([r[key] for r in rows])
            mean = np.array([r[sensors] for r in rows]) * 100
            sd = np.array([r.get("sd", {}).get(sensors, 0.0) for r in rows]) * 100
            (line,) = ax.plot(x, mean, "o-", label=sensors)
            ax.fill_between(
                x, mean - sd, np.minimum(mean + sd, 100), color=line.get_color(), alpha=0.12
            )
    a.set_xlabel("microphone SNR at contact (dB, measured)")
    b.set_xlabel("contact speed (mm/s)")
    b.set_xscale("log", base=2)
    for ax in (a, b):
        ax.set_ylabel("SVM accuracy, cross-validated (%)")
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
    a.set_title("Accuracy per sensor set against the microphones' SNR", fontsize=10)
    b.set_title("Accuracy per sensor set against the contact speed", fontsize=10)
    force = [r["force"] for r in (*result["by_snr"], *result["by_speed"]) if "force" in r]
    if force and min(force) >= 0.995:
        for ax in (a, b):
            ax.text(
                0.02,
                0.04,
                "force alone is at 100 % at every setting:\nfusion cannot pay off here",
                transform=ax.transAxes,
                fontsize=8,
                va="bottom",
            )
    a.legend(fontsize=8, loc="lower right", title="bands: ± SD over folds", title_fontsize=7)
    fig.savefig(path, dpi=90)
    plt.close(fig)
