"""The commands of the recording path: ``scan`` (a plan run headless into a session),
``sessions`` (what is recorded) and ``export`` (a session in other formats)."""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Annotated, Literal

import tyro

from app.bench.options import attach_pose, bench_config_of, config_of, probe_settings_of
from app.recording.session import SessionError


def _plan_from_args(
    bench,
    plan: str,
    sample: str | None,
    center: tuple[float, float] | None,
    n: int,
    m: int,
    step_mm: float,
    vertices: tuple[float, ...] | None,
    spokes: int,
    margin_mm: float,
    spacing_mm: float,
    offset_mm: float,
    active_options: dict | None = None,
):
    from analysis import planning
    from app.recording.scan import workspace_of
    from hardware.sim.bench import SimBench

    workspace = workspace_of(bench)
    points = None
    if vertices is not None:
        if len(vertices) % 2:
            raise ValueError("--vertices takes x y pairs in mm (an even count of numbers)")
        points = [(vertices[i], vertices[i + 1]) for i in range(0, len(vertices), 2)]
    if plan == "raster":
        if center is None:
            if sample is None:
                raise ValueError("a raster needs --center X Y or --sample NAME")
            if not isinstance(bench.motion, SimBench):
                raise ValueError("the real bench has no named samples: give --center X Y")
            center = bench.motion.scene.sample(sample).center_xy_mm
        return planning.raster(center, n, m, step_mm, workspace=workspace)
    if points is None:
        raise ValueError(f"a {plan} plan needs --vertices x1 y1 x2 y2 ... (mm)")
    if plan == "spokes":
        return planning.spokes(points, spokes, step_mm, margin_mm, workspace=workspace)
    if plan == "active":
        return planning.build_plan(
            "active", roi_xy_mm=points, workspace=workspace, **(active_options or {})
        )
    return planning.polyline(points, spacing_mm, offset_mm, workspace=workspace)


def scan(
    plan: Literal["raster", "spokes", "polyline", "active"] = "raster",
    scene: str = "materials",
    sample: str | None = None,
    center: tuple[float, float] | None = None,
    n: int = 10,
    m: int = 10,
    step_mm: float = 1.0,
    vertices: tuple[float, ...] | None = None,
    spokes: int = 8,
    margin_mm: float = 2.0,
    spacing_mm: float = 1.0,
    offset_mm: float = 0.0,
    class_name: str | None = None,
    budget: int = 60,
    tolerance_mm: float = 0.0,
    travel_weight: float = 0.02,
    session: Path | None = None,
    resume: Path | None = None,
    model: Path | None = None,
    label: str | None = None,
    seed: int = 0,
    bench: Literal["sim", "twin", "serial"] | None = None,
    port: str | None = None,
    bench_file: Path | None = None,
    force_threshold_n: float | None = None,
    feed_mm_s: float | None = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    calibration: Path | None = None,
) -> None:
    """Run a probe plan headless (raster, spokes, polyline or active), recording a session.

    Args:
        plan: raster (by --center or --sample), spokes (ROI --vertices), polyline
            (--vertices), active (adaptive boundary search in the ROI --vertices; needs a
            model: --model, or on the simulated bench one trained on the scene).
        scene: Bundled scene name or scene file (simulated bench).
        sample: Centre the raster on this sample of the scene.
        center: Raster centre X Y, mm.
        n: Raster columns (along X).
        m: Raster rows (along Y).
        step_mm: Raster step, or step along each spoke, mm.
        vertices: ROI polygon (spokes) or polyline vertices: x1 y1 x2 y2 ..., mm.
        spokes: Number of spokes from the ROI centroid.
        margin_mm: How far spokes run past the ROI edge, mm.
        spacing_mm: Distance between polyline stations, mm.
        offset_mm: Probe +/- this far across the polyline at each station, mm.
        class_name: Active: the class whose boundary is sought (default: the model's
            last class in alphabetical order, said on stderr).
        budget: Active: at most this many probes.
        tolerance_mm: Active: stop early once the boundary uncertainty is at or below
            this, mm (0: use the whole budget).
        travel_weight: Active: score lost per second of stage move (0 ignores travel).
        session: Session directory (default: a new one in the per-user sessions folder).
        resume: Continue the interrupted job of this session instead of starting a new one.
        model: Trained model to classify each probe with.
        label: What was probed (e.g. tpu), stored with the job for training.
        seed: Simulator seed.
        bench: The simulated twin (default) or the real bench over serial.
        port: Serial port of the real bench.
        bench_file: TOML bench file.
        force_threshold_n: Stop each descent at this force, N.
        feed_mm_s: Descent feed while recording, mm/s.
        json_output: Print the session path, probe count and exit status as JSON.
        calibration: Camera calibration file; the session's keyframes use its pose.
    """
    from app.recording.jobs import JobSpec
    from app.recording.scan import motion_model_of, plan_summary, resume_scan, start_scan
    from app.recording.session import new_session_dir

    bench_config = bench_config_of(bench, port, scene, seed, bench_file)
    settings = probe_settings_of(config_of(bench_file), force_threshold_n, feed_mm_s)
    settings.validate(force_limit_n=4.5)
    from app.bench.build import build_bench

    device = build_bench(bench_config, source=bench_file)
    try:
        attach_pose(device, calibration)
        if resume is not None:
            result = resume_scan(device, resume, progress=True)
        else:
            session = session or new_session_dir()
            active_options = {
                "class_name": class_name or "unknown",
                "budget": budget,
                "tolerance_mm": tolerance_mm,
                "seed": seed,
                "travel_weight_per_s": travel_weight,
            }
            args = (sample, center, n, m, step_mm, vertices, spokes, margin_mm, spacing_mm)
            the_plan = _plan_from_args(device, plan, *args, offset_mm, active_options)
            if plan == "active":  # the ROI is good: now the model and its class
                model, class_name = _active_model(
                    device, device.scene or scene, model, class_name, session
                )
                active_options["class_name"] = class_name
                the_plan = _plan_from_args(device, plan, *args, offset_mm, active_options)
            spec = JobSpec(
                plan=the_plan.to_dict(),
                probe=settings,
                model=str(model) if model else None,
                label=label,
            )
            meta = {
                "bench": device.kind,
                "scene": device.scene,
                "seed": seed,
                "model": spec.model,
                "label": label,
            }
            budget_note = " (its budget: it may stop sooner)" if plan == "active" else ""
            summary = plan_summary(the_plan, motion_model_of(device, settings))
            print(
                f"delineate: {summary}{budget_note}",
                file=sys.stderr,
                flush=True,
            )
            result = start_scan(device, the_plan, spec, session, meta)
    finally:
        device.close()
    if json_output:
        print(json.dumps(result.as_dict()))
    else:
        print(
            f"session {result.session}: job {result.job_id} {result.state}, "
            f"{result.probes}/{result.total} probes"
        )
    if result.state not in ("completed",):
        raise SystemExit(1)


def _active_model(
    device, scene: str, model: Path | None, class_name: str | None, session: Path
) -> tuple[Path, str]:
    """The model an active scan classifies with, and its class of interest.

    With no ``--model`` on the simulated bench, a classifier is trained on the scene's
    materials (as ``serve`` does) and saved in the session directory, so a resume finds
    it; the real bench needs ``--model``."""
    from analysis.models import load, save

    if model is None:
        if device.world is None:
            raise ValueError("an active scan needs a classifier: give --model FILE")
        from app.classifiers.scene_model import train_scene_model

        print(
            "delineate: no --model: training a classifier on the simulated scene's "
            "materials for the active search…",
            file=sys.stderr,
            flush=True,
        )
        trained = train_scene_model(
            device.world, sensors=None if device.audio is not None else "force"
        )
        if session.exists() and (session / "session.sqlite").exists():
            raise SessionError(f"{session} already holds a session: choose another")
        model = save(trained, session / "active-model.skops")
        print(
            f"delineate: trained a {trained.kind} on {', '.join(trained.classes)}; "
            f"saved as {model}",
            file=sys.stderr,
            flush=True,
        )
        classes = list(trained.classes)
    else:
        classes = list(load(model).classes)
    if class_name is None:
        class_name = classes[-1]
        print(
            f"delineate: no --class-name: seeking the boundary of {class_name!r} "
            f"(classes: {', '.join(classes)})",
            file=sys.stderr,
            flush=True,
        )
    elif class_name not in classes:
        raise ValueError(
            f"--class-name {class_name!r} is not a class of the model ({', '.join(classes)})"
        )
    return model, class_name


def sessions(
    directory: Annotated[Path | None, tyro.conf.Positional] = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
) -> None:
    """List recorded sessions with their probe counts and job states.

    Args:
        directory: Folder of sessions (default: the per-user sessions folder).
        json_output: Print JSON.
    """
    from app.recording.scan import continuable_job
    from app.recording.session import (
        ACTIVE_STATES,
        DB_NAME,
        SessionError,
        SessionReader,
        default_sessions_dir,
        session_in_use,
    )

    root = directory or default_sessions_dir()
    if directory is not None and not directory.is_dir():
        what = "is a file, not a folder of sessions" if directory.exists() else "does not exist"
        raise SessionError(f"{directory} {what}")
    rows = []
    candidates = [root] if (root / DB_NAME).exists() else sorted(root.glob("*"))
    for path in candidates:
        if not (path / DB_NAME).exists():
            continue
        try:
            reader = SessionReader(path)
        except SessionError as error:
            rows.append({"session": str(path), "error": str(error)})
            continue
        try:
            try:
                meta = reader.meta()
                jobs = reader.jobs()
            except SessionError as error:
                rows.append({"session": str(path), "error": str(error)})
                continue
            live = session_in_use(path)
            for job in jobs:  # left active by a process that is gone: say so, as open would
                if not live and job["state"] in ACTIVE_STATES:
                    job["state"] = "interrupted"
            rows.append(
                {
                    "session": str(path),
                    "scene": meta.get("scene"),
                    "bench": meta.get("bench"),
                    "in_use": live,
                    "continuable": continuable_job(jobs) is not None,
                    "probes": sum(j["probes"] for j in jobs),
                    "jobs": [
                        {
                            "id": j["id"],
                            "kind": j["spec"].get("kind", "scan"),
                            "state": j["state"],
                            "probes": j["probes"],
                        }
                        for j in jobs
                    ],
                }
            )
        finally:
            reader.close()
    unreadable = [row for row in rows if "error" in row]
    if json_output:
        print(json.dumps(rows, indent=2))
        if unreadable:
            raise SystemExit(2)
        return
    if not rows:
        print(f"no sessions in {root}")
    for row in rows:
        if "error" in row:
            continue
        states = ", ".join(f"job {j['id']} {j['state']} ({j['probes']})" for j in row["jobs"])
        live = "  [open in a running process]" if row["in_use"] else ""
        print(
            f"{row['session']}  {row['bench']}/{row['scene']}  {row['probes']} probes  "
            f"{states}{live}"
        )
        interrupted = any(j["state"] == "interrupted" and j["kind"] == "scan" for j in row["jobs"])
        if interrupted or row.get("continuable"):
            print(f"    resume with: delineate scan --resume {row['session']}")
    for row in unreadable:  # listed last, on stderr, and the exit code says so
        print(f"delineate: error: {row['error']}", file=sys.stderr)
    if unreadable:
        raise SystemExit(2)


def export(
    session: Annotated[Path, tyro.conf.Positional],
    to: Literal["parquet", "csv", "wav", "ply", "mcap"],
    out: Path,
    force: bool = False,
) -> None:
    """Export a session: features (parquet, csv), audio (wav), keyframe clouds (ply), or
    the whole session as one recording for Foxglove and rerun (mcap).

    Args:
        session: The session directory.
        to: Export format.
        out: Folder to write into, outside every session: a new one, or one that holds
            only what earlier exports wrote.
        force: Replace files of the same names an earlier export wrote (nothing else is
            ever replaced).
    """
    from app.bench.outputs import check_output, export_strangers, is_export_folder

    # an earlier export's folder takes more formats; a file it holds is replaced with --force
    target = check_output(
        out,
        what="export",
        is_own=is_export_folder,
        force=True,
        directory=True,
        foreign=export_strangers,
    )
    created = not target.exists()
    target.mkdir(parents=True, exist_ok=True)
    try:
        _export_into(session, to, target, force)
    except BaseException:
        if created and not any(target.iterdir()):
            target.rmdir()  # a failed export leaves nothing behind
        raise


def _export_into(
    session: Path, to: Literal["parquet", "csv", "wav", "ply", "mcap"], target: Path, force: bool
) -> None:
    from app.bench.outputs import MANIFEST_NAME, OutputError, move_into, record_in_manifest
    from app.recording.export import export_session

    if to == "mcap" and (target / f"{session.resolve().name}.mcap").exists() and not force:
        raise OutputError(
            f"{target} already holds {session.resolve().name}.mcap; --force replaces it"
        )
    left_out: list[str] = []
    bar = _EventsBar() if to == "mcap" and sys.stderr.isatty() else None
    with tempfile.TemporaryDirectory(prefix=".export.", dir=target) as scratch:
        written = export_session(session, to, Path(scratch), left_out=left_out, progress=bar)
        if bar is not None:
            bar.close()
        # every entry here passed the check (ours, an earlier export's): the manifest
        # lists them and the new files before the files arrive
        present = [p.name for p in target.iterdir() if p.name != MANIFEST_NAME and p.is_file()]
        record_in_manifest(target, [*present, *(f.name for f in written)], command="export")
        move_into(written, target, force=force)
    print(f"wrote {len(written)} file(s) to {target}")
    if left_out:
        print(f"left out ({len(left_out)}; the rest is in the file):")
        for line in left_out:
            print(f"  {line}")


class _EventsBar:
    """``done of total events`` on stderr, redrawn at most every 1 %."""

    def __init__(self) -> None:
        self.shown = -1
        self.drawn = False

    def __call__(self, done: int, total: int) -> None:
        percent = done * 100 // max(1, total)
        if percent == self.shown:
            return
        self.shown = percent
        width = 30
        filled = width * done // max(1, total)
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} events")
        sys.stderr.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            sys.stderr.write("\n")
            sys.stderr.flush()
