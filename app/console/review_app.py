"""``delineate review``: a console that only replays sessions (no bench, no operator).
Reviewers need the observer key, as observers of a live scan do."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.console.access.admission import AccessGate
from app.console.access.keys import Keys, KeyWatcher, new_secret
from app.console.model_shelf import ModelShelf
from app.console.review import ReviewPanel, Timelines, list_session_dirs
from app.console.server import Console, start_console
from app.console.views import ClientView, ViewRefresher
from app.recording.scan_state import ScanState
from app.recording.session import SessionError, SessionReader

log = logging.getLogger(__name__)
DEFAULT_TRAVEL_MM = (200.0, 200.0, 80.0)


@dataclass
class ReviewApp:
    """A running review server."""

    console: Console
    timelines: Timelines
    views: ViewRefresher
    sessions: list[Path]
    doors: AccessGate
    panels: dict[int, ReviewPanel] = field(default_factory=dict)
    _closers: list[Any] = field(default_factory=list)

    @property
    def url(self) -> str:
        return self.console.url

    def close(self) -> None:
        self.console.guard.close_doors()
        for close in self._closers:
            close()
        for panel in list(self.panels.values()):
            panel.close()
        self.views.stop()
        self.console.stop()
        self.timelines.close()


def sessions_at(path: Path) -> list[Path]:
    """``path`` itself if it is a session, else the sessions inside it; a clear
    ``SessionError`` if there are none."""
    path = Path(path)
    if (path / "session.sqlite").is_file():
        return [path]
    if not path.exists():
        raise SessionError(f"{path} does not exist")
    found = list_session_dirs(path)
    if not found:
        raise SessionError(f"{path} is neither a session nor a folder of sessions")
    return found


def open_review(
    path: Path,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    models: list[Path] | None = None,
    keys: Keys | None = None,
    access_file: Path | None = None,
    public_url: str | None = None,
) -> ReviewApp:
    """Serve the session at ``path`` (or the sessions in that folder) for review.
    ``keys``, ``access_file`` and ``public_url`` as for ``open_console`` (the
    operator token admits too; there is no operator)."""
    sessions = sessions_at(path)
    first = SessionReader(sessions[0])  # refuses a foreign or corrupt file before serving
    try:
        meta = first.meta()
    finally:
        first.close()
    scene = None
    if meta.get("bench") in ("sim", "twin") and meta.get("scene"):
        from hardware.errors import SceneError
        from hardware.sim.scene import load_scene

        try:
            scene = load_scene(str(meta["scene"]))
        except SceneError as error:
            log.warning("the session's scene cannot be drawn: %s", error)
    keys = keys or Keys(observer_key=None, operator_token=new_secret())
    console = start_console(
        scene,
        host=host,
        port=port,
        travel_mm=None if scene else DEFAULT_TRAVEL_MM,
        public_url=public_url,
        admission=keys.observer_key is not None,
    )
    doors = AccessGate(console.server, console.guard, keys)
    timelines = Timelines()
    views = ViewRefresher(ScanState())
    folders = sorted({p.parent for p in sessions} | set(sessions))
    listing = ModelShelf(folders, list(models or []))
    app = ReviewApp(
        console=console, timelines=timelines, views=views, sessions=sessions, doors=doors
    )

    def offered() -> list[Path]:
        """The sessions to offer now: a folder's are listed again (a scan recorded into
        it while the review runs shows up); a single session is just itself."""
        if sessions == [Path(path)]:
            return sessions
        return list_session_dirs(Path(path))

    def connected(client: Any) -> None:
        view = ClientView(client, ScanState(), live_force=False)
        view.set_reviewing(True)
        views.add(client.client_id, view)
        panel = ReviewPanel(client, view, timelines, sessions=offered, models=listing)
        app.panels[client.client_id] = panel
        try:
            panel.open(sessions[0])
        except SessionError as error:
            client.add_notification("Cannot open the session", str(error), color="red")

    def disconnected(client: Any) -> None:
        views.remove(client.client_id)
        panel = app.panels.pop(client.client_id, None)
        if panel is not None:
            panel.close()

    doors.on_admitted(connected)
    doors.on_left(disconnected)
    app._closers.append(doors.close)
    app._closers.append(listing.close)
    if access_file is not None:
        watcher = KeyWatcher(
            access_file,
            keys,
            doors.set_keys,
            on_error=lambda message: log.error("the access file is unusable: %s", message),
        ).start()
        app._closers.append(watcher.stop)
    return app
