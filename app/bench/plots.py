"""Figures people would rather look at than read."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from analysis.features import STIFFNESS_BAND, audio_window, force_features
from app.bench.probing import ProbeResult


def plot_probe(result: ProbeResult, path: Path) -> Path:
    """Save force vs displacement and both microphones' spectrograms as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trace = result.trace
    panels = 1 if result.clip is None else 3
    fig, axes = plt.subplots(
        1, panels, figsize=(5 * panels, 4.2), constrained_layout=True, squeeze=False
    )
    axes = axes[0]
    ax = axes[0]
    start = trace.contact_index if trace.contact_index is not None else 0
    displacement = trace.tool_z_mm[start] - trace.tool_z_mm
    ax.plot(displacement, trace.force_n, ".", ms=2, color="0.6", label="all samples")
    loading = slice(start, trace.stop_index + 1)
    ax.plot(displacement[loading], trace.force_n[loading], "-", color="C0", label="loading")
    title = f"stop: {trace.stop_reason.value}"
    if trace.contact_index is not None:
        features = force_features(trace)
        peak = float(trace.force_n[loading].max())
        lo, hi = STIFFNESS_BAND[0] * peak, STIFFNESS_BAND[1] * peak
        ax.axhspan(lo, hi, color="C1", alpha=0.12, label="fit band")
        d = displacement[loading]
        f = trace.force_n[loading]
        band = (f >= lo) & (f <= hi)
        if band.any():
            d0 = d[band].mean()
            f0 = f[band].mean()
            line = np.array([d[band].min(), d[band].max()])
            ax.plot(
                line,
                f0 + features.stiffness_n_per_mm * (line - d0),
                "C3-",
                lw=2,
                label=f"k = {features.stiffness_n_per_mm:.3f} N/mm",
            )
        title += f", indentation {features.indentation_mm:.3f} mm"
    ax.set_xlabel("displacement below contact (mm)")
    ax.set_ylabel("force (N)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)

    t0, t1 = audio_window(trace)
    clip = result.clip
    for column, name in enumerate(clip.channel_names if clip is not None else ()):
        assert clip is not None
        ax = axes[1 + column]
        signal = clip.samples[:, column].astype(np.float64)
        ax.specgram(
            signal,
            NFFT=1024,
            Fs=clip.rate_hz,
            noverlap=512,
            cmap="magma",
            vmin=-160,
            xextent=(clip.start_s, clip.start_s + clip.duration_s),
        )
        ax.axvline(t0, color="w", lw=0.8, ls="--")
        ax.axvline(t1, color="w", lw=0.8, ls="--")
        ax.set_ylim(0, 12000)
        ax.set_xlabel("host time (s)")
        ax.set_ylabel("frequency (Hz)")
        ax.set_title(f"microphone '{name}' (dashed: feature window)")
    where = result.sample or f"({trace.x_mm:.1f}, {trace.y_mm:.1f}) mm"
    fig.suptitle(f"Probe at {where}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
