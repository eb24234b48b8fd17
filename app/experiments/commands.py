"""The commands of the paper's experiments: ``train`` (a classifier from recorded
sessions) and ``report`` (the paper's experiments re-run on the simulated bench)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import tyro


def train(
    sessions: tuple[Path, ...],
    out: Path,
    model: str = "svm",
    sensors: Literal["force", "mic_left", "mic_right", "audio", "all"] = "all",
    seed: int = 0,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    force: bool = False,
) -> None:
    """Train a material classifier from recorded sessions and print its metrics.

    Args:
        sessions: Session directories to train on (labels: the job's --label, else the
            simulator's ground truth).
        out: Where to save the model (.skops).
        model: svm, mlp or a kind a plug-in registers (docs/EXTENDING.md).
        sensors: Which features: force, mic_left, mic_right, audio or all.
        seed: Seed of the split and the fit.
        json_output: Print the metrics as JSON.
        force: Replace a model file an earlier train wrote (nothing else is ever replaced).
    """
    from analysis.models import make_pipeline, save
    from analysis.models import train as fit
    from app.bench.outputs import check_output, is_model_file
    from app.experiments.training import labelled_rows

    out = check_output(out, what="model", is_own=is_model_file, force=force)
    make_pipeline(model)  # an unknown kind is refused before any session is read
    rows, labels = labelled_rows(list(sessions))
    trained, metrics = fit(rows, labels, kind=model, sensors=sensors, seed=seed)
    save(trained, out)
    summary = {"model": model, "sensors": sensors, "out": str(out), **metrics.as_dict()}
    if json_output:
        print(json.dumps(summary))
        return
    print(
        f"{model}/{sensors}: held-out accuracy {metrics.accuracy:.3f} on {metrics.n_test} "
        f"probes; cross-validation {metrics.cv_accuracy_mean:.3f} +/- {metrics.cv_accuracy_sd:.3f}"
    )
    for name, recall in metrics.per_class_recall.items():
        print(f"  recall {name:<10} {recall:.3f}")
    print(f"  confusion (rows true, columns predicted: {', '.join(metrics.classes)})")
    for name, row in zip(metrics.classes, metrics.confusion):
        print(f"    {name:<10} {row}")
    print(f"saved {out}")


def report(
    out: Path,
    quick: bool = False,
    seed: int = 0,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    force: bool = False,
    noise: Literal["evidence", "ideal"] = "evidence",
) -> None:
    """Re-run the paper's experiments on the simulated bench: figures, report.md, metrics.

    Args:
        out: Directory for the PNG figures, report.md and metrics.json.
        quick: Smaller rasters and fewer spokes (about a minute).
        seed: Simulator and model seed.
        noise: The simulated sensors' noise profile (hardware/sim/noise.toml).
        json_output: Print metrics.json to stdout as well.
        force: Replace a folder an earlier report wrote (nothing else is ever replaced).
    """
    from app.bench.outputs import (
        check_output,
        is_report_folder,
        record_in_manifest,
        report_strangers,
        write_directory_atomically,
    )
    from app.experiments.report import run_report
    from hardware.sim.noise import noise_profile

    target = check_output(
        out,
        what="report",
        is_own=is_report_folder,
        force=force,
        directory=True,
        foreign=report_strangers,
    )
    with write_directory_atomically(target) as folder:
        metrics = run_report(folder, quick=quick, seed=seed, noise=noise_profile(noise))
        record_in_manifest(folder, [p.name for p in folder.iterdir()], command="report")
    if json_output:
        print(json.dumps(metrics))
    else:
        print(f"report written to {out / 'report.md'} ({metrics['runtime_s']} s)")
