"""Features of one probe: force (stiffness, indentation, smoothness) and audio (MFCCs).

Definitions (docs/SIMULATION.md, "Probe features", gives them with their parameters):

* **stiffness_n_per_mm**: least-squares slope of force over tool displacement on the
  loading part of the descent (contact to stop), restricted to samples between 20 %
  and 80 % of the peak loading force so the toe region and the stop transient do not
  bias it. Displacement is measured by the motor, so the bench's own compliance is
  part of it, as in the paper's Table I.
* **indentation_mm**: tool travel from the contact sample to the lowest point of the
  descent (the indenter displacement).
* **smoothness**: ``1 - rms(residual) / peak force``, where the residual is the
  loading force minus a cubic fit in displacement. 1.0 is a perfectly smooth curve;
  crushing infill walls or tearing fibres lower it.
* **peak_force_n**: the largest force recorded.
* **mic_<name>_mfcc_01..12**: for each microphone, 12 MFCCs (librosa, 40 mel bands,
  2048-sample frames with a 512 hop at 48 kHz) averaged over the frames from 50 ms
  before contact to 200 ms after the stop. Coefficient 01 is the log-energy term.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

STIFFNESS_BAND = (0.2, 0.8)
N_MFCC = 12
N_MELS = 40
N_FFT = 2048
HOP = 512
AUDIO_PRE_CONTACT_S = 0.05
AUDIO_POST_STOP_S = 0.2
FORCE_FEATURES = ("stiffness_n_per_mm", "indentation_mm", "smoothness")


class ProbeRecord(Protocol):
    """What the force features read from a probe (``hardware.interfaces.ProbeTrace`` fits).

    Arrays have shape (N,): host time s, tool height mm (stage frame), force N.
    """

    @property
    def x_mm(self) -> float: ...
    @property
    def y_mm(self) -> float: ...
    @property
    def time_s(self) -> npt.NDArray[np.floating]: ...
    @property
    def tool_z_mm(self) -> npt.NDArray[np.floating]: ...
    @property
    def force_n(self) -> npt.NDArray[np.floating]: ...
    @property
    def contact_index(self) -> int | None: ...
    @property
    def stop_index(self) -> int: ...
    @property
    def stop_reason(self) -> object: ...


class AudioRecord(Protocol):
    """What the audio features read (``hardware.interfaces.AudioClip`` fits).

    ``samples`` is (N, C) with one column per microphone, named by ``channel_names``.
    """

    @property
    def samples(self) -> npt.NDArray[np.float32]: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def start_s(self) -> float: ...
    @property
    def channel_names(self) -> tuple[str, ...]: ...
    @property
    def duration_s(self) -> float: ...


class FeatureError(ValueError):
    """A probe record cannot give the requested feature (the message says why)."""


@dataclass(frozen=True)
class ForceFeatures:
    """Force features of one probe (units in the names)."""

    stiffness_n_per_mm: float
    indentation_mm: float
    smoothness: float
    peak_force_n: float

    def as_dict(self) -> dict[str, float]:
        """``{name: value}`` of all force features."""
        return {
            "stiffness_n_per_mm": self.stiffness_n_per_mm,
            "indentation_mm": self.indentation_mm,
            "smoothness": self.smoothness,
            "peak_force_n": self.peak_force_n,
        }


def loading_segment(trace: ProbeRecord) -> tuple[np.ndarray, np.ndarray]:
    """Displacement below contact (mm) and force (N) from contact to stop, both (K,)."""
    if trace.contact_index is None:
        reason = getattr(trace.stop_reason, "value", trace.stop_reason)
        raise FeatureError(
            f"probe at ({trace.x_mm:.2f}, {trace.y_mm:.2f}) mm never made contact "
            f"(stop reason {reason}); it has no force features"
        )
    start, stop = trace.contact_index, trace.stop_index
    if stop - start < 3:
        raise FeatureError(
            f"probe at ({trace.x_mm:.2f}, {trace.y_mm:.2f}) mm has only {stop - start + 1} "
            "loading samples; lower the feed or raise the force threshold"
        )
    z = trace.tool_z_mm[start : stop + 1]
    force = trace.force_n[start : stop + 1]
    return trace.tool_z_mm[start] - z, force


def banded_slope(
    displacement_mm: npt.NDArray[np.floating],
    force_n: npt.NDArray[np.floating],
    band: tuple[float, float] = STIFFNESS_BAND,
) -> float:
    """Least-squares slope of force on displacement within a force band, N/mm."""
    peak = float(force_n.max())
    lo, hi = band
    mask = (force_n >= lo * peak) & (force_n <= hi * peak)
    if mask.sum() < 3 or np.ptp(displacement_mm[mask]) <= 0:
        mask = force_n > 0
    d = displacement_mm[mask]
    if d.size < 2 or np.ptp(d) <= 0:
        raise FeatureError("the loading curve has no displacement to fit a stiffness over")
    f = force_n[mask]
    d0 = d - d.mean()
    return float((d0 * (f - f.mean())).sum() / (d0 * d0).sum())


def force_features(trace: ProbeRecord) -> ForceFeatures:
    """Stiffness, indentation, smoothness and peak force of one probe."""
    displacement, force = loading_segment(trace)
    stiffness = banded_slope(displacement, force)
    after_contact = trace.tool_z_mm[trace.contact_index :]
    indentation = float(trace.tool_z_mm[trace.contact_index] - after_contact.min())
    peak = float(force.max())
    if displacement.size >= 8 and np.ptp(displacement) > 0:
        scale = float(np.ptp(displacement))
        coefficients = np.polyfit(displacement / scale, force, 3)
        residual = force - np.polyval(coefficients, displacement / scale)
        smoothness = 1.0 - float(np.sqrt(np.mean(residual**2))) / max(peak, 1e-9)
    else:
        smoothness = 1.0
    return ForceFeatures(
        stiffness_n_per_mm=stiffness,
        indentation_mm=indentation,
        smoothness=smoothness,
        peak_force_n=float(trace.force_n.max()),
    )


def audio_window(trace: ProbeRecord) -> tuple[float, float]:
    """Host-time window (s) over which audio features are taken for a probe."""
    start_index = trace.contact_index if trace.contact_index is not None else 0
    t_start = float(trace.time_s[start_index]) - AUDIO_PRE_CONTACT_S
    t_end = float(trace.time_s[trace.stop_index]) + AUDIO_POST_STOP_S
    return t_start, t_end


def mfcc_names(channel: str) -> list[str]:
    """Feature names ``mic_<channel>_mfcc_01`` .. ``_12``."""
    return [f"mic_{channel}_mfcc_{i + 1:02d}" for i in range(N_MFCC)]


def mfcc_means(
    signal: npt.NDArray[np.float32], rate_hz: float, *, n_mfcc: int = N_MFCC
) -> npt.NDArray[np.floating]:
    """MFCCs averaged over frames, shape (n_mfcc,)."""
    import librosa

    if signal.size < N_FFT:
        signal = np.pad(signal, (0, N_FFT - signal.size))
    mfcc = librosa.feature.mfcc(
        y=signal.astype(np.float32),
        sr=int(rate_hz),
        n_mfcc=n_mfcc,
        n_fft=N_FFT,
        hop_length=HOP,
        n_mels=N_MELS,
        center=False,
    )
    return mfcc.mean(axis=1).astype(np.float64)


def audio_features(
    clip: AudioRecord, window: tuple[float, float] | None = None
) -> dict[str, float]:
    """12 MFCCs per microphone over ``window`` (host times, s; default: the whole clip)."""
    samples = clip.samples
    if window is not None:
        first = int(round((window[0] - clip.start_s) * clip.rate_hz))
        last = int(round((window[1] - clip.start_s) * clip.rate_hz))
        if first < 0 or last > samples.shape[0] or last <= first:
            raise FeatureError(
                f"audio clip [{clip.start_s:.3f}, {clip.start_s + clip.duration_s:.3f}] s "
                f"does not cover the feature window [{window[0]:.3f}, {window[1]:.3f}] s"
            )
        samples = samples[first:last]
    out: dict[str, float] = {}
    for column, name in enumerate(clip.channel_names):
        values = mfcc_means(samples[:, column], clip.rate_hz)
        out.update(zip(mfcc_names(name), (float(v) for v in values)))
    return out


def probe_features(trace: ProbeRecord, clip: AudioRecord | None) -> dict[str, float]:
    """All features of one probe: the force ones plus, with a clip, the audio ones."""
    features = force_features(trace).as_dict()
    if clip is not None:
        features.update(audio_features(clip, audio_window(trace)))
    return features


def feature_matrix(rows: Sequence[dict[str, float]], names: Sequence[str]) -> np.ndarray:
    """Stack feature dicts into an (N, F) array in the order of ``names``."""
    missing = [n for n in names if rows and n not in rows[0]]
    if missing:
        raise FeatureError(f"features missing from the probes: {', '.join(missing)}")
    return np.array([[row[n] for n in names] for row in rows], dtype=np.float64)
