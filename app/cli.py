"""The ``delineate`` command line."""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Literal, TextIO

import numpy as np
import tyro

# Modules that build a bench (scipy, open3d: seconds to import) are imported where they
# are used, so that --help, bad arguments and the file commands answer at once.
from app.config import Config, ConfigError, SerialBenchConfig, SimBenchConfig, load_config
from app.session import SessionError
from hardware.errors import BenchError, SceneError
from hardware.interfaces import ProbeSettings
from hardware.sim.scene import bundled_scene_names, load_scene


def _config(bench_file: Path | None) -> Config:
    return load_config(bench_file) if bench_file is not None else Config()


def scenes(json_output: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """List the bundled simulated scenes and their samples."""
    rows = []
    for name in bundled_scene_names():
        scene = load_scene(name)
        rows.append(
            {
                "name": name,
                "description": scene.description,
                "samples": {s.name: s.material for s in scene.samples},
            }
        )
    if json_output:
        print(json.dumps(rows, indent=2))
        return
    for row in rows:
        samples = ", ".join(f"{k} ({v})" for k, v in row["samples"].items())
        print(f"{row['name']:<12} {row['description']}\n{'':<12} samples: {samples}")


def probe(
    bench: Literal["sim", "serial"] | None = None,
    port: str | None = None,
    scene: str = "materials",
    sample: str | None = None,
    x: float | None = None,
    y: float | None = None,
    seed: int = 0,
    force_threshold_n: float | None = None,
    feed_mm_s: float | None = None,
    bench_file: Path | None = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    plot: Path | None = None,
    calibration: Path | None = None,
) -> None:
    """Palpate one point (a sample's centre, or --x/--y in mm) and print its features.

    Args:
        bench: Which bench: the simulated twin (default) or the real one over serial.
        port: Serial port of the real bench (default from the bench file, else /dev/ttyACM0).
        scene: Bundled scene name or path to a scene file (simulated bench).
        sample: Sample whose centre to probe (default: the scene's first sample).
        x: Stage X of the probe point, mm.
        y: Stage Y of the probe point, mm.
        seed: Simulator seed.
        force_threshold_n: Stop the descent at this force, N.
        feed_mm_s: Descent feed while recording, mm/s.
        bench_file: TOML bench file (bench, probe settings, console).
        json_output: Print one JSON object instead of a summary.
        plot: Save force-displacement and both spectrograms to this PNG.
        calibration: Camera calibration file (from `delineate calibrate`).
    """
    from app.probing import probe_once, resolve_target, result_summary

    bench_config = _bench_config(bench, port, scene, seed, bench_file)
    settings = _probe_settings(_config(bench_file), force_threshold_n, feed_mm_s)
    from app.benches import build_bench

    device = build_bench(bench_config)
    try:
        _attach_pose(device, calibration)
        tx, ty, sample_name = resolve_target(device, sample, x, y)
        result = probe_once(device, tx, ty, settings, sample=sample_name)
    finally:
        device.close()
    summary = result_summary(result, device.scene or device.kind)
    if plot is not None:
        from app.plots import plot_probe

        summary["plot"] = str(plot_probe(result, plot))
    if json_output:
        print(json.dumps(summary))
        return
    print(
        f"probe at ({summary['x_mm']:.2f}, {summary['y_mm']:.2f}) mm on {summary['scene']}"
        + (f" / {sample_name}" if sample_name else "")
    )
    print(f"  stop reason   {summary['stop_reason']}")
    if summary.get("stiffness_n_per_mm") is not None:
        print(f"  stiffness     {summary['stiffness_n_per_mm']:.4f} N/mm")
        print(f"  indentation   {summary['indentation_mm']:.4f} mm")
        print(f"  smoothness    {summary['smoothness']:.5f}")
    print(f"  peak force    {summary['peak_force_n']:.4f} N")
    if plot is not None:
        print(f"  plot          {summary['plot']}")


@contextlib.contextmanager
def until_stopped() -> Iterator[threading.Event]:
    """A block that Ctrl-C (SIGINT, anywhere in it) or SIGTERM (what `kill` and service
    managers send) ends quietly; the event is set by SIGTERM. Installed before anything
    is printed, so a signal sent as soon as the console says it is up is still a clean
    stop."""
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        yield stop
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)


TRAINING_LABEL = (
    "training a classifier on the simulated scene's materials (first start; cached for next time)"
)


def training_progress(stream: TextIO) -> Callable[[int, int], None]:
    """A ``progress(done, total)`` for ``train_scene_model`` that shows the training
    probes on ``stream``: one line rewritten in place (``\\r``) on a terminal, else a
    line at the start, at every further tenth of the probes and at the end."""
    tty = stream.isatty()
    shown = [-1]  # the last tenth printed (not on a terminal)

    def report(done: int, total: int) -> None:
        line = f"{TRAINING_LABEL}: {done}/{total} probes"
        if tty:
            stream.write(f"\r{line}" + ("\n" if done >= total else ""))
        else:
            tenth = done * 10 // max(total, 1)
            if tenth <= shown[0] and done < total:
                return
            shown[0] = 10 if done >= total else tenth
            stream.write(line + "\n")
        stream.flush()

    return report


def serve(
    scene: str = "materials",
    host: str = "127.0.0.1",
    port: int = 8080,
    bench: Literal["sim", "serial"] | None = None,
    serial_port: str | None = None,
    bench_file: Path | None = None,
    calibration: Path | None = None,
    model: Path | None = None,
    session: Path | None = None,
    speed: float = 1.0,
    public_url: str | None = None,
    no_observer_key: bool = False,
    access_file: Path | None = None,
) -> None:
    """Start the browser console (on the simulated bench by default) and print its URL and keys.

    Args:
        scene: Bundled scene name or path to a scene file (simulated bench).
        host: Interface to listen on. Anything but loopback is reachable by others.
        port: TCP port of the console (0 picks a free one).
        bench: The simulated twin (default) or the real bench over serial.
        serial_port: Serial port of the real bench (default: the bench file's).
        bench_file: TOML bench file.
        calibration: Camera calibration file (default: the scene's nominal camera pose
            on the simulated bench; required for the camera view of a real bench).
        model: Trained model to colour probes with (default on the simulated bench: one
            trained on the scene's materials at the first start, then read from
            $XDG_CACHE_HOME/delineate/models).
        session: Session directory to record into (default: a new one).
        speed: Simulated bench only: run this many times faster than the real bench.
        public_url: The https:// address of the reverse proxy in front (its origin is
            then the only one browsers may come from; see docs/REMOTE.md).
        no_observer_key: Let any browser that reaches the port watch without a key
            (a bench PC where the operator is alone; warned about off loopback).
        access_file: The observer key and operator token (default:
            $XDG_CONFIG_HOME/delineate/access.toml).
    """
    from analysis.models import load
    from app.console.app import open_console
    from app.heap import freeze_startup_objects
    from app.scan import workspace_of
    from app.session import new_session_dir

    keys, keys_file = _access_keys(access_file, no_observer_key, host, public_url)
    bench_config = _bench_config(bench, serial_port, scene, 0, bench_file)
    if isinstance(bench_config, SimBenchConfig):
        # watched: run at the bench's pace (or ``speed`` times it)
        bench_config = replace(bench_config, realtime=True, speed=speed)
        scene = bench_config.scene
    elif speed != 1.0:
        raise ValueError("--speed is for the simulated bench")
    from app.benches import build_bench

    device = build_bench(bench_config)
    try:
        pose_source = _attach_pose(device, calibration)
        the_model, model_source = None, "none: probes are shown uncoloured"
        if model is not None:
            the_model, model_source = load(model), str(model)
        elif device.kind == "sim":
            from app.model_cache import cached_scene_model

            cached = cached_scene_model(scene, progress=training_progress(sys.stdout))
            the_model = cached.model
            classes = ", ".join(the_model.classes)
            if cached.from_cache:
                print(f"using the cached classifier ({cached.path})", flush=True)
                model_source = f"trained on the simulator ({classes}), read from {cached.path}"
            elif cached.path is None:
                model_source = f"trained on the simulator ({classes}; not cached, see the warning)"
            else:
                model_source = f"trained on the simulator ({classes}), cached in {cached.path}"
        the_scene, travel = None, None
        if device.kind == "sim":
            the_scene = load_scene(scene)
        else:
            workspace = workspace_of(device)
            z_travel = float(getattr(device.motion, "settings", {}).get("travel_z", 80.0))
            travel = (workspace.x_mm[1], workspace.y_mm[1], z_travel)
        meta = {
            "bench": device.kind,
            "scene": device.scene,
            "model": str(model) if model else None,
            "calibration": pose_source,
        }
        app = open_console(
            device,
            the_scene,
            session or new_session_dir(),
            meta=meta,
            model=the_model,
            model_path=str(model) if model else None,
            host=host,
            port=port,
            travel_mm=travel,
            limits=_config(bench_file).console,
            keys=keys,
            access_file=keys_file,
            public_url=public_url,
        )
        freeze_startup_objects()
        where = (
            f"serial bench on {bench_config.port}"
            if isinstance(bench_config, SerialBenchConfig)
            else f"scene {scene}"
        )
        try:
            with until_stopped() as stop:
                print(f"delineate console: {app.url}  ({where}; Ctrl-C to stop)", flush=True)
                for other in app.console.urls[1:]:
                    print(f"  also at {other}", flush=True)
                _print_keys(keys, keys_file)
                print(f"  camera pose: {pose_source}", flush=True)
                print(f"  classifier: {model_source}", flush=True)
                print(f"  session: {app.session.directory}", flush=True)
                while not stop.wait(1.0):
                    pass
        finally:
            app.close()
    finally:
        device.close()


def review(
    path: tyro.conf.Positional[Path],
    host: str = "127.0.0.1",
    port: int = 8080,
    model: tuple[Path, ...] = (),
    public_url: str | None = None,
    no_observer_key: bool = False,
    access_file: Path | None = None,
) -> None:
    """Review past sessions in the browser (with the observer key): scrub by probe or time.

    Args:
        path: A session directory, or a folder of sessions.
        host: Interface to listen on. Anything but loopback is reachable by others.
        port: TCP port (0 picks a free one).
        model: Models offered for re-classifying (``.skops`` files next to the sessions
            are offered too).
        public_url: The https:// address of the reverse proxy in front.
        no_observer_key: Let any browser that reaches the port review without a key.
        access_file: The observer key (default: $XDG_CONFIG_HOME/delineate/access.toml).
    """
    from app.console.review_app import open_review

    keys, keys_file = _access_keys(access_file, no_observer_key, host, public_url)
    app = open_review(
        path,
        host=host,
        port=port,
        models=list(model),
        keys=keys,
        access_file=keys_file,
        public_url=public_url,
    )
    try:
        with until_stopped() as stop:
            print(
                f"delineate review: {app.url}  ({len(app.sessions)} session(s); Ctrl-C to stop)",
                flush=True,
            )
            for other in app.console.urls[1:]:
                print(f"  also at {other}", flush=True)
            if keys.observer_key is not None and sys.stdout.isatty():
                print(f"  observer key: {keys.observer_key}  (from {keys_file})", flush=True)
            for session in app.sessions[:10]:
                print(f"  {session}", flush=True)
            while not stop.wait(1.0):
                pass
    finally:
        app.close()


def _access_keys(
    access_file: Path | None, no_observer_key: bool, host: str, public_url: str | None = None
):
    """The keys ``serve`` and ``review`` use, and the file to watch (``None`` with
    ``--no-observer-key``: then a fresh operator token for this run only)."""
    import warnings

    from app.access import Keys, default_access_file, is_loopback, load_or_create_keys
    from app.console.roles import new_token

    if no_observer_key and public_url is not None:
        raise ValueError(
            "--no-observer-key with --public-url would let anyone who reaches the proxy "
            "watch: give observers the key instead (delineate access show)"
        )
    if no_observer_key:
        if not is_loopback(host):
            warnings.warn(
                f"--no-observer-key on {host}: anyone who can reach this address watches "
                "the scan without a key",
                stacklevel=2,
            )
        return Keys(observer_key=None, operator_token=new_token()), None
    path = access_file or default_access_file()
    keys, made = load_or_create_keys(path)
    if made:
        print(f"made the access file {path} (observer key and operator token)", flush=True)
    return keys, path


def _print_keys(keys, keys_file: Path | None) -> None:
    """The secrets on the operator's terminal, never in a log: where stdout is not a
    terminal (a service's journal, a pipe) only where they are."""
    shown = sys.stdout.isatty() or keys_file is None  # (without a file, only here)
    if keys.observer_key is None:
        print("  observer key: none (--no-observer-key: anyone who reaches it watches)", flush=True)
    elif shown:
        print(f"  observer key: {keys.observer_key}  (a browser enters it once)", flush=True)
    if shown:
        print(f"  operator token: {keys.operator_token}", flush=True)
    else:
        print("  operator token: not shown here (delineate access show prints it)", flush=True)
    if keys_file is not None:
        print(f"  keys from {keys_file}; revoke with: delineate access rotate", flush=True)


def access(
    action: tyro.conf.Positional[Literal["show", "rotate"]],
    observer: bool = False,
    operator: bool = False,
    access_file: Path | None = None,
) -> None:
    """Show or rotate the observer key and operator token (rotation cuts every browser in).

    Args:
        action: ``show`` prints them; ``rotate`` replaces them with fresh ones.
        observer: rotate: only the observer key (with --operator: both, the default).
        operator: rotate: only the operator token.
        access_file: Default: $XDG_CONFIG_HOME/delineate/access.toml.
    """
    from app.access import default_access_file, load_or_create_keys, rotate_keys

    path = access_file or default_access_file()
    if action == "rotate":
        both = not observer and not operator
        keys = rotate_keys(path, observer=observer or both, operator=operator or both)
        print(f"rotated in {path}:")
    else:
        keys, _ = load_or_create_keys(path)
        print(f"{path}:")
    print(f"  observer key:   {keys.observer_key}")
    print(f"  operator token: {keys.operator_token}")


def proxy(
    public_url: str,
    certificate: Path,
    certificate_key: Path,
    port: int = 8080,
    out: Path = Path("delineate-proxy"),
    access_log: Path | None = None,
    listen_host: str | None = None,
) -> None:
    """Write the nginx configuration that serves a loopback console over https (docs/REMOTE.md).

    Args:
        public_url: The https://host[:port] browsers will use.
        certificate: PEM certificate (chain) for that host.
        certificate_key: Its PEM private key.
        port: The console's port on 127.0.0.1.
        out: Folder to write into.
        access_log: Where nginx logs requests (default: /var/log/nginx/ for the site
            file, the folder for the standalone one).
        listen_host: Address nginx listens on (default: every interface).
    """
    from app.proxy import SITE_FILE, STANDALONE_FILE, ProxySettings, write_proxy_files

    for name, path in (("certificate", certificate), ("certificate key", certificate_key)):
        if not path.is_file():
            raise ValueError(f"the {name} {path} is not a file")
    settings = ProxySettings(
        public_url=public_url,
        console_port=port,
        certificate=certificate.resolve(),
        certificate_key=certificate_key.resolve(),
        access_log=access_log,
        listen_host=listen_host,
    )
    write_proxy_files(settings, out)
    folder = out.resolve()
    print(f"wrote {folder / SITE_FILE} and {folder / STANDALONE_FILE}")
    print(
        f"  system nginx: sudo cp {folder / SITE_FILE} /etc/nginx/conf.d/ && sudo nginx -s reload"
    )
    print(f"  or on its own: nginx -p {folder} -c {folder / STANDALONE_FILE} -e {folder}/error.log")
    print(f"  then: delineate serve --public-url {public_url} --port {port}")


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
    from app.scan import workspace_of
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
    bench: Literal["sim", "serial"] | None = None,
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
    from app.jobs import JobSpec
    from app.scan import motion_model_of, plan_summary, resume_scan, start_scan
    from app.session import new_session_dir

    bench_config = _bench_config(bench, port, scene, seed, bench_file)
    settings = _probe_settings(_config(bench_file), force_threshold_n, feed_mm_s)
    settings.validate(force_limit_n=4.5)
    from app.benches import build_bench

    device = build_bench(bench_config)
    try:
        _attach_pose(device, calibration)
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
        if device.kind != "sim":
            raise ValueError("an active scan needs a classifier: give --model FILE")
        from app.sim_model import train_scene_model

        print(
            "delineate: no --model: training a classifier on the simulated scene's "
            "materials for the active search…",
            file=sys.stderr,
            flush=True,
        )
        trained = train_scene_model(scene)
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


def _probe_settings(
    config: Config, force_threshold_n: float | None, feed_mm_s: float | None
) -> ProbeSettings:
    """The bench file's probe settings with the command line's overrides."""
    settings = config.probe
    if force_threshold_n is not None:
        settings = replace(settings, force_threshold_n=force_threshold_n)
    if feed_mm_s is not None:
        settings = replace(settings, feed_mm_s=feed_mm_s)
    return settings


def _attach_pose(device, calibration: Path | None) -> str:
    """Load ``calibration`` (or fall back) into ``device.stage_from_camera``; says how."""
    from app.calibration import resolve_pose

    if device.camera is None:
        if calibration is not None:
            raise BenchError("--calibration was given but this bench has no camera")
        return "no camera"
    simulated = device.kind == "sim"
    pose, source = resolve_pose(
        calibration,
        camera_serial=getattr(device.camera, "serial", None),
        nominal=getattr(device.camera, "stage_from_camera", None) if simulated else None,
        simulated=simulated,
    )
    device.stage_from_camera = pose
    return source


def _bench_config(bench, port, scene, seed, bench_file):
    config = _config(bench_file)
    bench_config = config.bench
    if bench == "serial" and not isinstance(bench_config, SerialBenchConfig):
        bench_config = SerialBenchConfig()
    elif bench == "sim" and not isinstance(bench_config, SimBenchConfig):
        bench_config = SimBenchConfig()
    if isinstance(bench_config, SerialBenchConfig) and port is not None:
        bench_config = replace(bench_config, port=port)
    elif port is not None:
        raise ValueError("--port is for the serial bench: add --bench serial")
    if isinstance(bench_config, SimBenchConfig):
        bench_config = replace(
            bench_config,
            scene=scene if bench_file is None or scene != "materials" else bench_config.scene,
            seed=seed if seed else bench_config.seed,
        )
    return bench_config


def calibrate(
    out: Path,
    bench: Literal["sim", "serial"] | None = None,
    port: str | None = None,
    scene: str = "calibration",
    seed: int = 0,
    grid: int | None = None,
    spacing_mm: float = 10.0,
    center_mm: tuple[float, float] | None = None,
    frames: int = 10,
    capture_height_mm: float = 45.0,
    bench_file: Path | None = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
    force: bool = False,
) -> None:
    """Hand-eye calibration camera -> stage from the tool's laser spot.

    Args:
        out: Calibration file to write (JSON): the similarity transform fitted by SVD,
            with outlier rejection, to where the camera saw the laser spot after the tool
            touched off each grid point and lifted.
        bench: The simulated twin (default) or the real bench over serial.
        port: Serial port of the real bench.
        scene: Simulated scene (default: the stepped calibration target).
        seed: Simulator seed.
        grid: Use an N x N grid instead of the default 3 x 3 points on each step of the
            calibration target (the paper's three Z levels).
        spacing_mm: Grid spacing, mm.
        center_mm: Grid centre (x, y), mm (default: the middle of the travel).
        frames: Frames averaged per point.
        capture_height_mm: Tool height above the touched surface while looking, mm.
        bench_file: TOML bench file.
        json_output: Print the statistics as one JSON object.
        force: Replace a calibration file an earlier calibrate wrote (nothing else is
            ever replaced).
    """
    from app.calibration import CalibrationPlan, pose_errors, run_calibration
    from app.outputs import check_output, is_calibration_file

    out = check_output(out, what="calibration", is_own=is_calibration_file, force=force)
    bench_config = _bench_config(bench, port, scene, seed, bench_file)
    from app.benches import build_bench

    device = build_bench(bench_config)
    try:
        if device.camera is None:
            raise BenchError("this bench has no camera to calibrate (is the RealSense plugged in?)")
        kwargs = {"frames_per_point": frames, "capture_height_mm": capture_height_mm}
        if grid is not None:
            travel = getattr(device.motion, "params", None)
            middle = center_mm or (
                (travel.x.travel_mm / 2, travel.y.travel_mm / 2) if travel else (100.0, 100.0)
            )
            plan = CalibrationPlan.grid(middle, grid, spacing_mm, **kwargs)
        else:
            plan = CalibrationPlan(**kwargs)
        if not device.motion.homed:
            device.motion.home()

        def show(progress) -> None:
            if json_output:
                return
            bar = "#" * round(30 * progress.done / progress.total)
            print(
                f"\r  [{bar:<30}] {progress.done}/{progress.total}  {progress.message[:60]:<60}",
                end="",
                flush=True,
            )

        calibration, report = run_calibration(device.motion, device.camera, plan, progress=show)
        if not json_output:
            print()
        path = calibration.save(out)
        figures: dict[str, object] = {k: round(v, 4) for k, v in calibration.statistics.items()}
        figures["n_points"] = report.n_points
        figures["out"] = str(path)
        figures["camera_serial"] = calibration.camera_serial
        truth = getattr(device.camera, "stage_from_camera", None)
        if device.kind == "sim" and truth is not None:
            corners = np.array([c.stage_mm for c in calibration.correspondences], dtype=np.float64)
            errors = pose_errors(calibration.stage_from_camera, truth, corners)
            figures.update({k: round(v, 4) for k, v in errors.items()})
    finally:
        device.close()
    if json_output:
        print(json.dumps(figures))
        return
    print(
        f"calibration written to {path}: mean error {figures['mean_error_mm']:.3f} ± "
        f"{figures['std_error_mm']:.3f} mm over {report.n_points} points "
        f"(leave-one-out {figures['loo_error_mm']:.3f} mm; the paper: 1.04 ± 0.45 mm)"
    )
    if "rotation_error_deg" in figures:
        print(
            f"  against the simulator's true pose: rotation {figures['rotation_error_deg']:.3f}°, "
            f"translation {figures['translation_error_mm']:.3f} mm, largest error at the "
            f"calibration points {figures['workspace_error_mm']:.3f} mm"
        )


def sessions(
    directory: Annotated[Path | None, tyro.conf.Positional] = None,
    json_output: Annotated[bool, tyro.conf.arg(name="json")] = False,
) -> None:
    """List recorded sessions with their probe counts and job states.

    Args:
        directory: Folder of sessions (default: the per-user sessions folder).
        json_output: Print JSON.
    """
    from app.session import (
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
        if any(j["state"] == "interrupted" and j["kind"] == "scan" for j in row["jobs"]):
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
    from app.outputs import check_output, is_export_folder

    # an earlier export's folder takes more formats; a file it holds is replaced with --force
    target = check_output(out, what="export", is_own=is_export_folder, force=True, directory=True)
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
    from app.export import export_session
    from app.outputs import OutputError, move_into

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
    from app.outputs import check_output, is_model_file
    from app.training import labelled_rows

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
    from app.outputs import check_output, is_report_folder, write_directory_atomically
    from app.report import run_report
    from hardware.sim.noise import noise_profile

    target = check_output(out, what="report", is_own=is_report_folder, force=force, directory=True)
    with write_directory_atomically(target) as folder:
        metrics = run_report(folder, quick=quick, seed=seed, noise=noise_profile(noise))
    if json_output:
        print(json.dumps(metrics))
    else:
        print(f"report written to {out / 'report.md'} ({metrics['runtime_s']} s)")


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
    from app.sweep import SweepError, import_ray, prepare_folder, run_sweep
    from app.sweep_spec import load_spec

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
        from app.sweep_summary import summary_text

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


def devices(json_output: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """List the devices a real bench could use: cameras, audio inputs and serial ports."""
    from hardware.arduino.driver import list_serial_ports
    from hardware.audio import list_audio_inputs
    from hardware.realsense import list_cameras

    found: dict[str, list] = {"cameras": [], "audio_inputs": [], "serial": []}
    problems: dict[str, str] = {}
    for key, lister in (
        ("cameras", list_cameras),
        ("audio_inputs", list_audio_inputs),
        ("serial", list_serial_ports),
    ):
        try:
            found[key] = lister()
        except (BenchError, OSError) as error:
            problems[key] = str(error)
    if json_output:
        print(json.dumps({**found, "problems": problems}, indent=2))
        return
    if not found["cameras"]:
        print(problems.get("cameras", "cameras: no RealSense found (it needs a USB 3 port)"))
    for c in found["cameras"]:
        print(
            f"camera  {c['serial']:<16} {c['name']}  firmware {c['firmware']}  USB {c['usb_type']}"
        )
    if not found["audio_inputs"]:
        print(problems.get("audio_inputs", "audio inputs: none found"))
    for a in found["audio_inputs"]:
        print(
            f"audio   {a['index']:<16} {a['name']} ({a['hostapi']}, "
            f"{a['max_input_channels']} inputs, {a['default_samplerate_hz']:g} Hz)"
        )
    if not found["serial"]:
        print(
            problems.get(
                "serial",
                "serial ports: none found (is the Mega plugged in? on Linux it shows as "
                "/dev/ttyACM*)",
            )
        )
    for p in found["serial"]:
        print(f"serial  {p['device']:<16} {p['description']}  {p['hwid']}")


COMMANDS = {
    "scenes": scenes,
    "probe": probe,
    "scan": scan,
    "sessions": sessions,
    "export": export,
    "train": train,
    "report": report,
    "serve": serve,
    "review": review,
    "access": access,
    "proxy": proxy,
    "devices": devices,
    "calibrate": calibrate,
    "sweep": sweep,
}


def describe_failure(error: BaseException) -> str:
    """One line for an expected failure: what happened to what, and what to do."""
    import errno
    import sqlite3

    if isinstance(error, KeyError) and error.args:
        return str(error.args[0])
    if isinstance(error, OSError) and not isinstance(error, BenchError):
        where = f" ({error.filename})" if error.filename else ""
        if error.errno == errno.ENOSPC:
            return f"the disk is full{where}: free some space and run again"
        if error.errno in (errno.EACCES, errno.EPERM):
            return f"permission denied{where}: check who owns it and its mode"
        if error.errno == errno.EROFS:
            return f"the file system is read-only{where}"
        return f"{error.strerror or error}{where}"
    if isinstance(error, sqlite3.DatabaseError):
        if "full" in str(error):
            return "the disk is full: free some space and run again"
        return f"a session database is corrupt or unreadable: {error}"
    return str(error)


EXPECTED_FAILURES: tuple[type[BaseException], ...] = (
    BenchError,
    SceneError,
    ConfigError,
    SessionError,
    ValueError,
    KeyError,
    OSError,
    TimeoutError,
)
"""What a user can cause (a bad file or value, a device, the disk, permissions, corrupt
data, a timeout): one line on stderr and exit code 2. Anything else is a bug: a
traceback. ``--debug`` (or ``DELINEATE_DEBUG=1``) shows the traceback always."""


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``delineate`` console script."""
    import os
    import sqlite3

    args = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("DELINEATE_DEBUG", "") not in ("", "0")
    if "--debug" in args:
        args.remove("--debug")
        debug = True
    try:
        tyro.extras.subcommand_cli_from_dict(
            COMMANDS,
            prog="delineate",
            description="delineate: multimodal palpation bench for tissue boundary delineation. "
            "--debug (or DELINEATE_DEBUG=1) shows a traceback with every error.",
            args=args,
        )
    except (*EXPECTED_FAILURES, sqlite3.DatabaseError) as error:
        if debug:
            raise
        print(f"delineate: error: {describe_failure(error)}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
