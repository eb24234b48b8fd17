"""The paper's qualitative findings on material classification, checked one by one
against a report's figures: for each, whether the simulation reproduces it and, where it
does not, why (from the figures themselves, not from a script of excuses).

The findings (the paper, section on material classification):

1. Fusion is at least as accurate as any single sensor set.
2. All-sensor fusion reaches at least 90 % for both models (SVM 92 %, MLP 100 %).
3. Force alone separates TPU and porcine from the plastics.
4. Force alone confuses PLA 5 % and PLA 15 % (MLP, force only: 88.33 %).
5. The plastics overlap under the microphones.
6. A single microphone is clearly below the fused set.
7. The left microphone's MLP confuses TPU and PLA 5 %.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

SINGLE_SETS = ("force", "mic_left", "mic_right", "audio")
PLASTICS = ("pla15", "pla5")
SOFT = ("tpu", "porcine")
CLEARLY_BELOW = 0.05
"""How far (accuracy, 0–1) a single microphone must fall below fusion to count."""

Confusions = Mapping[tuple[str, str], tuple[Sequence[str], np.ndarray]]
"""(model kind, sensor set) -> (classes, held-out confusion matrix: rows true, columns
predicted)."""


@dataclass(frozen=True)
class Finding:
    """One of the paper's findings beside what the simulation shows."""

    claim: str
    simulated: str
    reproduced: bool
    reason: str
    """Why it is (not) reproduced, from the figures."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _confused(confusions: Confusions, kind: str, sensors: str, a: str, b: str) -> int:
    """Held-out probes of ``a`` predicted as ``b`` plus those of ``b`` predicted as ``a``."""
    classes, matrix = confusions[(kind, sensors)]
    classes = list(classes)
    if a not in classes or b not in classes:
        return 0
    i, j = classes.index(a), classes.index(b)
    return int(matrix[i, j] + matrix[j, i])


def _held_out(confusions: Confusions, kind: str, sensors: str) -> int:
    return int(np.asarray(confusions[(kind, sensors)][1]).sum())


def _pct(value: float) -> str:
    return f"{value * 100:.1f} %"


Separations = Mapping[tuple[str, str, str], tuple[str, float]]
"""(microphone set, material a, material b) -> (the feature that separates them best, by
how many pooled SDs its means lie apart)."""


def separations(
    rows: Sequence[Mapping[str, float]],
    labels: Sequence[str],
    pairs: Sequence[tuple[str, str]] = (("pla5", "pla15"), ("tpu", "pla5")),
) -> dict[tuple[str, str, str], tuple[str, float]]:
    """For each microphone and pair of materials, the MFCC whose per-material means lie
    the most pooled SDs apart (how well the best single coefficient tells them apart)."""
    from analysis.features import mfcc_names

    out: dict[tuple[str, str, str], tuple[str, float]] = {}
    labels_array = np.asarray(labels)
    for mic in ("left", "right"):
        names = mfcc_names(mic)
        x = np.array([[r[n] for n in names] for r in rows], dtype=np.float64)
        for a, b in pairs:
            xa, xb = x[labels_array == a], x[labels_array == b]
            if len(xa) < 2 or len(xb) < 2:
                continue
            pooled = np.sqrt((xa.var(axis=0, ddof=1) + xb.var(axis=0, ddof=1)) / 2)
            gap = np.abs(xa.mean(axis=0) - xb.mean(axis=0)) / np.maximum(pooled, 1e-12)
            best = int(np.argmax(gap))
            out[(f"mic_{mic}", a, b)] = (names[best], float(gap[best]))
    return out


def _separated(separation: Separations, mic: str, a: str, b: str) -> str:
    if (mic, a, b) not in separation:
        return ""
    name, gap = separation[(mic, a, b)]
    return f"{mic}'s best coefficient ({name}) puts their means {gap:.1f} pooled SDs apart"


def paper_findings(
    accuracy: Mapping[str, Mapping[str, Any]],
    confusions: Confusions,
    stiffness: Mapping[str, Mapping[str, float]],
    separation: Separations | None = None,
    first_modes_hz: Mapping[str, float] | None = None,
) -> list[Finding]:
    """The findings for a report's ``classification`` (``"kind/sensors"`` -> accuracy and
    cross-validation), its held-out ``confusions``, its ``stiffness`` table (material
    -> mean and sd, N/mm), the microphones' feature ``separation`` (``separations``) and
    each simulated material's lowest mode (Hz), which says why two sound apart."""
    separation = separation or {}
    first_modes_hz = first_modes_hz or {}

    def cv(kind: str, sensors: str) -> float:
        return float(accuracy[f"{kind}/{sensors}"]["cv_mean"])

    def cv_sd(kind: str, sensors: str) -> float:
        return float(accuracy[f"{kind}/{sensors}"]["cv_sd"])

    findings: list[Finding] = []

    # 1. fusion >= each single set (within the cross-validation's own spread)
    beaten = []
    parts = []
    for kind in ("svm", "mlp"):
        best = max(SINGLE_SETS, key=lambda s: cv(kind, s))
        fused, single = _pct(cv(kind, "all")), _pct(cv(kind, best))
        parts.append(f"{kind.upper()}: all {fused}, best single ({best}) {single}")
        if cv(kind, "all") + cv_sd(kind, "all") < cv(kind, best):
            beaten.append(f"{kind.upper()} with {best}")
    findings.append(
        Finding(
            "Fusion is at least as accurate as any single sensor set",
            "; ".join(parts) + " (cross-validated)",
            not beaten,
            "fusion is within its cross-validation SD of the best single set or above it"
            if not beaten
            else f"a single set beats fusion by more than fusion's SD: {', '.join(beaten)}; the "
            "fused features add the weaker sensors' noise dimensions to a small training set",
        )
    )

    # 2. all-sensor fusion >= 90 % for both models
    fused = {kind: cv(kind, "all") for kind in ("svm", "mlp")}
    findings.append(
        Finding(
            "All-sensor fusion reaches 90 % for both models (paper: SVM 92 %, MLP 100 %)",
            f"SVM {_pct(fused['svm'])}, MLP {_pct(fused['mlp'])}",
            min(fused.values()) >= 0.9,
            "both at or above 90 %"
            if min(fused.values()) >= 0.9
            else f"{', '.join(k.upper() for k, v in fused.items() if v < 0.9)} below 90 %",
        )
    )

    # 3. force separates TPU and porcine from the plastics
    crossed = sum(
        _confused(confusions, kind, "force", soft, plastic)
        for kind in ("svm", "mlp")
        for soft in SOFT
        for plastic in PLASTICS
    )
    total = sum(_held_out(confusions, kind, "force") for kind in ("svm", "mlp"))
    gap = _separation(stiffness, SOFT, PLASTICS)
    findings.append(
        Finding(
            "Force alone separates TPU and porcine from the plastics",
            f"{crossed} of {total} held-out force-only predictions (SVM and MLP) cross "
            "between {TPU, porcine} and the plastics",
            crossed == 0,
            f"the nearest soft and plastic stiffness means are {gap:.0f} pooled SDs apart"
            if crossed == 0
            else f"the stiffness means are {gap:.0f} SDs apart, yet {crossed} held-out probes "
            "crossed (the force-only confusion matrices show which)",
        )
    )

    # 4. force alone confuses PLA 5 % and PLA 15 %
    pla = _confused(confusions, "mlp", "force", "pla5", "pla15")
    apart = _separation(stiffness, ("pla5",), ("pla15",))
    mean5, mean15 = stiffness["pla5"]["mean"], stiffness["pla15"]["mean"]
    findings.append(
        Finding(
            "Force alone confuses PLA 5 % and PLA 15 % (paper: MLP force-only 88.33 %)",
            f"MLP force-only {_pct(cv('mlp', 'force'))}; {pla} PLA 5 %/15 % confusions held out",
            pla > 0,
            f"PLA 5 % and 15 % overlap in force features ({apart:.1f} pooled SDs apart)"
            if pla > 0
            else f"Table I's small SDs make them separable by stiffness alone: {mean5:.2f} and "
            f"{mean15:.2f} N/mm are {apart:.0f} pooled SDs apart, so a force-only confusion "
            "cannot come from stiffness; the paper's come from something this simulator "
            "does not model",
        )
    )

    # 5. plastics overlap under the microphones
    overlaps = {
        sensors: sum(
            _confused(confusions, kind, sensors, "pla5", "pla15") for kind in ("svm", "mlp")
        )
        for sensors in ("mic_left", "mic_right")
    }
    findings.append(
        Finding(
            "The plastics overlap under the microphones",
            ", ".join(f"{s}: {n} PLA 5 %/15 % confusions" for s, n in overlaps.items())
            + " (held out, SVM and MLP)",
            all(n > 0 for n in overlaps.values()),
            "; ".join(filter(None, (_separated(separation, m, "pla5", "pla15") for m in overlaps)))
            or "each microphone confuses them",
        )
    )

    # 6. a single microphone is clearly below fusion
    below = {
        (kind, mic): cv(kind, "all") - cv(kind, mic)
        for kind in ("svm", "mlp")
        for mic in ("mic_left", "mic_right")
    }
    clear = all(d >= CLEARLY_BELOW for d in below.values())
    findings.append(
        Finding(
            "A single microphone is clearly below the fused set",
            ", ".join(f"{k.upper()} {m} {_pct(cv(k, m))}" for k, m in below),
            clear,
            f"every single microphone is at least {CLEARLY_BELOW * 100:.0f} points below fusion"
            if clear
            else "some single microphone is within "
            f"{CLEARLY_BELOW * 100:.0f} points of fusion: "
            + ", ".join(f"{k.upper()} {m}" for (k, m), d in below.items() if d < CLEARLY_BELOW),
        )
    )

    # 7. the left microphone's MLP confuses TPU and PLA 5 %
    left = _confused(confusions, "mlp", "mic_left", "tpu", "pla5")
    findings.append(
        Finding(
            "The left microphone's MLP confuses TPU and PLA 5 %",
            f"{left} TPU/PLA 5 % confusions held out (MLP, mic_left)",
            left > 0,
            _tpu_and_pla5_apart(separation, first_modes_hz) if left == 0 else "they overlap",
        )
    )
    return findings


def _tpu_and_pla5_apart(separation: Separations, first_modes_hz: Mapping[str, float]) -> str:
    reason = _separated(separation, "mic_left", "tpu", "pla5") or "no feature figures"
    if "tpu" in first_modes_hz and "pla5" in first_modes_hz:
        tpu, pla5 = first_modes_hz["tpu"], first_modes_hz["pla5"]
        reason += (
            f"; the simulated TPU rings {pla5 / tpu:.1f} times lower than PLA 5 % (first modes "
            f"{tpu:.0f} and {pla5:.0f} Hz, `[E]` in materials.toml), and the stepper's noise is "
            "the same from probe to probe, so the spectrum's shape still tells them apart; "
            "the paper's confusion needs them to ring alike or its left microphone to hear "
            "less of the contact, neither modelled"
        )
    return reason


def _separation(
    stiffness: Mapping[str, Mapping[str, float]], one: Sequence[str], other: Sequence[str]
) -> float:
    """The smallest gap between the stiffness means of two groups of materials, in pooled
    SDs of the pair."""
    gaps = []
    for a in one:
        for b in other:
            if a in stiffness and b in stiffness:
                sa, sb = stiffness[a], stiffness[b]
                pooled = float(np.sqrt((sa["sd"] ** 2 + sb["sd"] ** 2) / 2))
                gaps.append(abs(sa["mean"] - sb["mean"]) / max(pooled, 1e-12))
    return min(gaps) if gaps else float("nan")


def findings_markdown(findings: Sequence[Finding]) -> list[str]:
    """The findings as a markdown table."""
    lines = [
        "| the paper's finding | simulated | reproduced | why |",
        "|---|---|---|---|",
    ]
    for f in findings:
        lines.append(
            f"| {f.claim} | {f.simulated} | {'yes' if f.reproduced else 'no'} | {f.reason} |"
        )
    return lines
