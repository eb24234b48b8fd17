"""The ``sweep`` command: plans scored over scenes, noise profiles and seeds on Ray."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import tyro


def sweep(
    spec: Annotated[Path, tyro.conf.Positional],
    out: Path | None = None,
    workers: int | None = None,
    address: str | None = None,
    fresh: bool = False,
    ray_temp_dir: Path | None = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
) -> None:
    """Score plans on simulated scenes x noise profiles x seeds, one Ray task each.

    Args:
        spec: The sweep's TOML file (docs/SWEEPS.md). The end prints, per scene and plan,
            the probes needed to reach the raster's boundary error (median and worst
            seed) and saves plots in OUT/plots.
        out: The sweep's folder (default: SPEC-NAME-sweep in the current folder). Rows go
            to OUT/rows.parquet as tasks finish; the same command again skips what is
            done and retries what failed.
        workers: Ray workers on this machine (default: one per core); not with --address.
        address: HOST:PORT of a running Ray cluster's head (default: start Ray here,
            listening on loopback only).
        fresh: Set the folder's old table aside (rows.parquet.old) and run everything.
        ray_temp_dir: Ray's session folder for a local instance (default: Ray's own).
        json_output: Print summary.json to stdout instead of the table.
    """
    from app.experiments.sweep.run import SweepError, import_ray, prepare_folder, run_sweep
    from app.experiments.sweep.spec import load_spec

    import_ray()  # before anything is written: without Ray, say how to install it
    if address is not None and workers is not None:
        raise SweepError("--workers is for a local Ray; a cluster's workers are its nodes' CPUs")
    if workers is not None and workers < 1:
        raise SweepError(f"--workers must be at least 1, got {workers}")
    parsed = load_spec(spec)
    folder = out if out is not None else Path(f"{spec.stem}-sweep")
    note = prepare_folder(folder, spec, fresh=fresh)
    if note:
        print(f"note: {note}", file=sys.stderr)
    result = run_sweep(parsed, folder, workers=workers, address=address, ray_temp_dir=ray_temp_dir)
    if result.ray is not None:
        where = "a local instance on " if result.ray.local else "the cluster at "
        print(
            f"Ray: {where}{', '.join(result.ray.node_addresses)}, {result.ray.cpus:g} CPUs, "
            f"ready in {result.ray.start_s:.1f} s",
            file=sys.stderr,
        )
    print(
        f"{result.tasks} tasks: {result.skipped} done before, {result.ran} run now, "
        f"{result.failed} failed; {result.wall_s:.1f} s",
        file=sys.stderr,
    )
    if json_output:
        print((folder / "summary.json").read_text())
    else:
        from app.experiments.sweep.summary import summary_text

        print(summary_text(result.summary))
        print(f"rows: {result.table}")
        for plot in result.plots:
            print(f"plot: {plot}")
    if result.stopped:
        print(
            f"delineate: stopped; every finished task's rows are in {result.table}: run the "
            "same command again to go on",
            file=sys.stderr,
        )
        raise SystemExit(130)
    if result.failed:
        print(
            f"delineate: {result.failed} task(s) failed; the error is in each one's row "
            f"(the error column of {result.table}); the same command runs them again",
            file=sys.stderr,
        )
        raise SystemExit(1)
