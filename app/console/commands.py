"""The console's commands: ``serve`` (the operator's console on a bench), ``review``
(past sessions), ``access`` (the observer key and operator token) and ``proxy`` (the
nginx configuration for a remote console)."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import tyro

from app.bench.config import SerialBenchConfig, SimBenchConfig
from app.bench.options import attach_pose, bench_config_of, config_of
from app.classifiers.progress import training_progress

if TYPE_CHECKING:
    from app.console.access.keys import Keys


def stop_on_ctrl_c() -> None:
    """Make Ctrl-C (SIGINT) raise ``KeyboardInterrupt`` whatever this process inherited:
    started in the background (``nohup``, ``&``, a CI runner, some service managers) it
    inherits SIGINT ignored, and a console that never stops on Ctrl-C is one that gets
    killed instead."""
    signal.signal(signal.SIGINT, signal.default_int_handler)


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


def serve(
    scene: str = "materials",
    host: str = "127.0.0.1",
    port: int = 8080,
    bench: Literal["sim", "twin", "serial"] | None = None,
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
    from app.console.heap import freeze_startup_objects
    from app.recording.scan import workspace_of
    from app.recording.session import new_session_dir

    stop_on_ctrl_c()
    keys, keys_file = access_keys(access_file, no_observer_key, host, public_url)
    bench_config = bench_config_of(bench, serial_port, scene, 0, bench_file)
    if isinstance(bench_config, SimBenchConfig):
        # watched: run at the bench's pace (or ``speed`` times it)
        bench_config = replace(bench_config, realtime=True, speed=speed)
        scene = bench_config.scene
    elif speed != 1.0:
        raise ValueError("--speed is for the simulated bench")
    from app.bench.build import build_bench

    device = build_bench(bench_config, source=bench_file)
    try:
        pose_source = attach_pose(device, calibration)
        the_model, model_source = None, "none: probes are shown uncoloured"
        if model is not None:
            the_model, model_source = load(model), str(model)
        elif device.world is not None:  # the simulated bench or the twin: train on its world
            from app.classifiers.model_cache import cached_scene_model

            cached = cached_scene_model(
                device.world,
                progress=training_progress(sys.stdout),
                sensors=None if device.audio is not None else "force",
            )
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
        if device.world is not None:
            the_scene = device.world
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
            limits=config_of(bench_file).console,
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

    stop_on_ctrl_c()
    keys, keys_file = access_keys(access_file, no_observer_key, host, public_url)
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


def access_keys(
    access_file: Path | None, no_observer_key: bool, host: str, public_url: str | None = None
) -> tuple[Keys, Path | None]:
    """The keys ``serve`` and ``review`` use, and the file to watch (``None`` with
    ``--no-observer-key``: then a fresh operator token for this run only)."""
    import warnings

    from app.console.access.keys import Keys, default_access_file, is_loopback, load_or_create_keys
    from app.console.access.roles import new_token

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


def _print_keys(keys: Keys, keys_file: Path | None) -> None:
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
    from app.console.access.keys import default_access_file, load_or_create_keys, rotate_keys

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
    access_file: Path | None = None,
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
        access_file: The console's access file, which gets a proxy key if it has none
            (default: ~/.config/delineate/access.toml); the configuration sends it, and
            the console believes a forwarded address only from a socket that does.
    """
    from app.console.access.proxy import (
        SITE_FILE,
        STANDALONE_FILE,
        ProxySettings,
        write_proxy_files,
    )

    for name, path in (("certificate", certificate), ("certificate key", certificate_key)):
        if not path.is_file():
            raise ValueError(f"the {name} {path} is not a file")
    from dataclasses import replace

    from app.console.access.keys import default_access_file, keys_with_proxy_key

    settings = ProxySettings(  # checked before the access file is touched
        public_url=public_url,
        console_port=port,
        certificate=certificate.resolve(),
        certificate_key=certificate_key.resolve(),
        access_log=access_log,
        listen_host=listen_host,
    )
    keys = keys_with_proxy_key(access_file or default_access_file())
    write_proxy_files(replace(settings, proxy_key=keys.proxy_key), out)
    folder = out.resolve()
    print(f"wrote {folder / SITE_FILE} and {folder / STANDALONE_FILE}")
    print(
        f"  system nginx: sudo cp {folder / SITE_FILE} /etc/nginx/conf.d/ && sudo nginx -s reload"
    )
    print(f"  or on its own: nginx -p {folder} -c {folder / STANDALONE_FILE} -e {folder}/error.log")
    access = f" --access-file {access_file}" if access_file is not None else ""
    print(f"  then: delineate serve --public-url {public_url} --port {port}{access}")
    print("  (the files hold the proxy key from the access file: keep them private)")
