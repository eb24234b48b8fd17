"""The whole console wired together: viser server, session, worker, live feed, the
shared scan state, one view per browser and the operator's controls.

``open_console`` is what ``delineate serve`` runs and what the browser tests drive, so
the tests exercise the same wiring as the lab does.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from analysis.geometry import stage_crop_box_mm
from app.bench.build import Bench
from app.bench.config import ConsoleConfig
from app.console.access.admission import AccessGate
from app.console.access.keys import Keys, KeyWatcher
from app.console.access.roles import OperatorGate, new_token
from app.console.control import Controller
from app.console.model_shelf import ModelShelf
from app.console.operator import LatestCloud, OperatorPanel
from app.console.page.toasts import AlarmToasts
from app.console.review import ReviewPanel, Timelines, console_sessions
from app.console.server import Console, move_camera, show_live, start_console
from app.console.views import ClientView, ViewRefresher
from app.recording.bus import BenchStateChanged, CloudFrame, EventBus, JobStateChanged
from app.recording.jobs import CalibrationFinished, SessionWriter, Worker
from app.recording.live import LiveFeed
from app.recording.scan import motion_model_of, stiffest_sample, workspace_of
from app.recording.scan_state import ProbeMark, ScanState
from app.recording.session import Session, SessionReader
from hardware.interfaces import AudioClip
from hardware.sim.scene import Scene

log = logging.getLogger(__name__)


@dataclass
class ConsoleApp:
    """A running console and what it owns; ``close()`` stops it all (not the bench)."""

    console: Console
    bus: EventBus
    worker: Worker
    session: Session
    state: ScanState
    controller: Controller
    gate: OperatorGate
    doors: AccessGate
    views: ViewRefresher
    feed: LiveFeed | None = None
    panels: dict[int, OperatorPanel] = field(default_factory=dict)
    _closers: list[Any] = field(default_factory=list)

    @property
    def url(self) -> str:
        return self.console.url

    @property
    def token(self) -> str:
        """The operator token now."""
        return self.doors.keys.operator_token

    @property
    def observer_key(self) -> str | None:
        """The observer key now (``None``: anyone who reaches the port may watch)."""
        return self.doors.keys.observer_key

    def close(self) -> None:
        """Stop the feed, the worker (after its probe), the views and the server; close
        the session. Everything recorded stays on disk."""
        self.console.guard.close_doors()  # no browser acts on what is being closed
        if self.feed is not None:
            self.feed.stop()
        self.worker.shutdown(timeout=5.0)
        self.views.stop()
        for close in self._closers:
            close()
        self.session.close()  # before the web server, whose stop depends on its peers
        self.console.stop()


def what_to_do(message: str) -> str:
    """The advice shown with a failed job's message."""
    text = message.lower()
    if "e-stop" in text or "estop" in text:
        return "Check the sample and the tool, then press Home to clear the alarm."
    if "force limit" in text or "force_limit" in text:
        return (
            "The force limit tripped: press Home to lift the tool straight out of the sample "
            "and home, then check the sample."
        )
    if "limit" in text:
        return "A limit tripped: check the stage is clear, then press Home."
    if "heartbeat" in text or "disconnect" in text or "port" in text:
        return (
            "The bench stopped answering: check the USB cable and power, press Home, then "
            "Resume to probe the plan's remaining targets."
        )
    if "disk is full" in text:
        return "Free some space, then press Resume to probe the plan's remaining targets."
    return "Everything recorded so far is kept in the session. Fix the cause and run again."


def open_console(
    bench: Bench,
    scene: Scene | None,
    session_dir: Path,
    *,
    meta: dict[str, Any] | None = None,
    model: Any = None,
    model_path: str | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    token: str | None = None,
    live: bool = True,
    live_fps: float = 15.0,
    travel_mm: tuple[float, float, float] | None = None,
    limits: ConsoleConfig | None = None,
    keys: Keys | None = None,
    access_file: Path | None = None,
    public_url: str | None = None,
) -> ConsoleApp:
    """Start the console for ``bench``; ``scene`` draws the simulated samples (``None``
    for a real bench, whose stage travel ``travel_mm`` is drawn instead). ``live_fps``
    is the rate of the live cloud (the camera's rate by default). ``limits`` gives the
    per-job caps (``max_probes``, ``max_job_hours``; the defaults without it).

    Access: ``keys`` (the observer key and operator token; without them no key is
    asked and the operator token is ``token`` or a fresh one). ``access_file``: where
    the keys came from, watched for rotations. ``public_url``: the ``https://``
    address of the reverse proxy in front (see ``start_console``)."""
    limits = limits or ConsoleConfig()
    keys = keys or Keys(observer_key=None, operator_token=token or new_token())
    console = start_console(
        scene,
        host=host,
        port=port,
        travel_mm=travel_mm,
        public_url=public_url,
        admission=keys.observer_key is not None,
    )
    bus = EventBus()
    session = Session.create(session_dir, meta or {"bench": bench.kind, "scene": bench.scene})
    writer = SessionWriter(session, bus)
    classes = tuple(model.classes) if model is not None else ()
    focus = scene.boundary_of if scene is not None and scene.boundary_of in classes else ""
    state = ScanState(classes=classes, focus_class=focus)
    bus.subscribe(state.apply, priority=100)
    calibrated = bench.camera is not None and bench.stage_from_camera is not None
    worker = Worker(
        bench.motion,
        bench.audio,
        bus,
        model=model,
        camera=bench.camera if bench.camera is not None else None,
        camera_to_stage=bench.stage_from_camera if calibrated else None,
        park_xy_mm=bench.park_position(),
        tool_volume=bench.tool_volume(),
        motion_model_for=lambda probe: motion_model_of(bench, probe),
    )
    motion = bench.motion
    force_limit = float(
        getattr(motion, "force_limit_n", None)
        or getattr(motion, "settings", {}).get("force_limit", 4.5)
    )
    controller = Controller(
        worker,
        session,
        state,
        workspace=workspace_of(bench),
        motion_model=motion_model_of(bench),
        motion_model_for=lambda probe, surface_z_mm: motion_model_of(
            bench, probe, surface_z_mm=surface_z_mm
        ),
        force_limit_n=force_limit,
        model_path=model_path,
        has_camera=bench.camera is not None,
        stiffest=stiffest_sample(bench),
        max_probes=limits.max_probes,
        max_duration_s=limits.max_job_hours * 3600.0,
    )
    worker.publish_bench_state()
    toasts = AlarmToasts()
    cloud = LatestCloud()
    views = ViewRefresher(state)
    reader_lock = _ClipLoader(session_dir)
    app_panels: dict[int, OperatorPanel] = {}

    def build_operator(client: Any) -> list[Any]:
        view = views.view(client.client_id)
        panel = OperatorPanel(
            client,
            controller,
            cloud,
            pinned=view.pinned if view is not None else None,
            toasts=toasts,
        )
        if view is not None:
            view.set_operator()
            view.click_through = panel.click_through
        app_panels[client.client_id] = panel

        class _Remove:
            def remove(self) -> None:
                app_panels.pop(client.client_id, None)
                if view is not None:
                    view.click_through = None
                panel.remove()

        return [_Remove()]

    server = console.server
    doors = AccessGate(server, console.guard, keys)

    timelines = Timelines()
    model_dirs = [session_dir.parent] + ([Path(model_path).parent] if model_path else [])
    models = ModelShelf(model_dirs, [Path(model_path)] if model_path else [])
    reviews: dict[int, ReviewPanel] = {}

    def _show_cloud(client_id: int, shown: bool) -> None:
        if console.cloud is not None:
            console.cloud.set_visible(client_id, shown)

    # viser runs the connect and disconnect callbacks on its thread pool, so a browser can
    # leave while its view is still being built: whichever of the two callbacks finishes
    # second removes what the first left behind.
    settled: set[int] = set()
    departed: set[int] = set()
    departed_lock = threading.Lock()

    @doors.on_admitted
    def _(client: Any) -> None:
        view = ClientView(client, state, load_clip=reader_lock)
        views.add(client.client_id, view)
        reviews[client.client_id] = ReviewPanel(
            client,
            view,
            timelines,
            sessions=lambda: console_sessions(session_dir),
            models=models,
            live_state=state,
            live_cloud=lambda shown, client_id=client.client_id: _show_cloud(client_id, shown),
        )
        with departed_lock:
            gone = client.client_id in departed or client.client_id not in server.get_clients()
            departed.discard(client.client_id)
            if not gone:
                settled.add(client.client_id)
        if gone:
            views.remove(client.client_id)
            review = reviews.pop(client.client_id, None)
            if review is not None:
                review.close()

    @doors.on_left
    def _(client: Any) -> None:
        with departed_lock:
            if client.client_id in settled:
                settled.discard(client.client_id)
            else:  # its view is still being built: that callback cleans up
                departed.add(client.client_id)
        views.remove(client.client_id)
        toasts.forget(client.client_id)
        review = reviews.pop(client.client_id, None)
        if review is not None:
            review.close()

    # After the views: a browser's view exists before its operator controls are built in
    # it (a remembered pass makes it the operator as soon as it is admitted).
    gate = OperatorGate(
        server,
        keys.operator_token,
        build_operator,
        address_of=console.guard.address_of,
        on_connect=doors.on_admitted,
        on_disconnect=doors.on_left,
    )
    doors.operator_login = gate.login

    def on_cloud(event: Any) -> None:
        cloud.update(event.points_mm)

    def on_job(event: Any) -> None:
        if event.state != "failed":
            return
        advice = what_to_do(event.message)
        for client in doors.clients().values():
            toasts.show(client, f"Job {event.job_id} stopped", f"{event.message}. {advice}")

    latched = {"now": False}

    def on_bench(event: Any) -> None:
        was, latched["now"] = latched["now"], bool(event.alarm) or not event.connected
        if was and not latched["now"]:
            toasts.clear()  # recovered: the stops' notifications would only mislead

    app = ConsoleApp(
        console=console,
        bus=bus,
        worker=worker,
        session=session,
        state=state,
        controller=controller,
        gate=gate,
        doors=doors,
        views=views,
        panels=app_panels,
    )
    if access_file is not None:

        def rotated(new: Keys) -> None:
            gate.set_token(new.operator_token)
            doors.set_keys(new)

        watcher = KeyWatcher(
            access_file,
            keys,
            rotated,
            on_error=lambda message: log.error("the access file is unusable: %s", message),
        ).start()
        app._closers.append(watcher.stop)
    app._closers.append(doors.close)
    app._closers.append(gate.close)
    app._closers.append(writer.close)
    app._closers.append(timelines.close)
    app._closers.append(models.close)
    app._closers.append(reader_lock.close)
    app._closers.append(bus.subscribe(on_cloud, kinds=(CloudFrame,)))
    app._closers.append(bus.subscribe(on_job, kinds=(JobStateChanged,)))
    app._closers.append(bus.subscribe(on_bench, kinds=(BenchStateChanged,)))

    if bench.camera is not None and bench.stage_from_camera is not None:
        tool_mesh = None
        if bench.kind in ("sim", "twin"):
            from hardware.sim.camera import ToolShape

            tool_mesh = ToolShape().mesh()
        show_live(
            console,
            bus,
            bench.stage_from_camera,
            bench.camera.intrinsics,
            tool_mesh=tool_mesh,
            audience=doors.clients,
            toasts=toasts,
        )
        if live:
            travel = travel_mm or (scene.stage.travel_mm if scene is not None else (200, 200, 80))
            app.feed = LiveFeed(
                bench.camera,
                bench.stage_from_camera,
                bus,
                tool=bench.motion.position,
                tool_volume=bench.tool_volume(),
                crop_box_mm=stage_crop_box_mm(travel),
                fps=live_fps,
            ).start()

    def on_calibrated(event: Any) -> None:
        path = session.directory / f"calibration-job{event.job_id}.json"
        event.calibration.save(path)
        bench.stage_from_camera = np.asarray(event.calibration.stage_from_camera)
        worker.camera_to_stage = bench.stage_from_camera  # the keyframes' pose from now on
        if app.feed is not None:
            app.feed.set_pose(bench.stage_from_camera)
        move_camera(console, bench.stage_from_camera)
        log.info("calibration saved to %s", path)
        for client in doors.clients().values():
            client.add_notification(
                "Calibrated",
                f"{event.report.mean_error_mm:.2f} mm mean error; saved to {path.name} "
                "in the session (use it with --calibration next time)",
                color="green",
            )

    app._closers.append(bus.subscribe(on_calibrated, kinds=(CalibrationFinished,)))
    worker.warm_up()  # after the page is served: its URL does not wait for this
    return app


class _ClipLoader:
    """Reads a stored probe's audio from the session (for a clicked older probe)."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._reader: SessionReader | None = None

    def __call__(self, mark: ProbeMark) -> AudioClip | None:
        if mark.probe_id is None:
            return None
        if self._reader is None:
            self._reader = SessionReader(self.directory)
        return self._reader.clip(mark.probe_id)

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
