"""``delineate review``: a console that only replays sessions (no bench, no token)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.console.review import ReviewPanel, Timelines, list_session_dirs, review_models
from app.console.scan_state import ScanState
from app.console.server import Console, start_console
from app.console.views import ClientView, ViewRefresher
from app.session import SessionError, SessionReader

log = logging.getLogger(__name__)
DEFAULT_TRAVEL_MM = (200.0, 200.0, 80.0)


@dataclass
class ReviewApp:
    """A running review server."""

    console: Console
    timelines: Timelines
    views: ViewRefresher
    sessions: list[Path]
    panels: dict[int, ReviewPanel] = field(default_factory=dict)

    @property
    def url(self) -> str:
        return self.console.url

    def close(self) -> None:
        self.console.guard.close_doors()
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
) -> ReviewApp:
    """Serve the session at ``path`` (or the sessions in that folder) for review."""
    sessions = sessions_at(path)
    first = SessionReader(sessions[0])  # refuses a foreign or corrupt file before serving
    try:
        meta = first.meta()
    finally:
        first.close()
    scene = None
    if meta.get("bench") == "sim" and meta.get("scene"):
        from hardware.errors import SceneError
        from hardware.sim.scene import load_scene

        try:
            scene = load_scene(str(meta["scene"]))
        except SceneError as error:
            log.warning("the session's scene cannot be drawn: %s", error)
    console = start_console(
        scene, host=host, port=port, travel_mm=None if scene else DEFAULT_TRAVEL_MM
    )
    timelines = Timelines()
    views = ViewRefresher(ScanState())
    folders = sorted({p.parent for p in sessions} | set(sessions))
    listing = review_models(folders, list(models or []))
    app = ReviewApp(console=console, timelines=timelines, views=views, sessions=sessions)

    def connected(client: Any) -> None:
        view = ClientView(client, ScanState())
        views.add(client.client_id, view)
        panel = ReviewPanel(client, view, timelines, sessions=lambda: sessions, models=listing)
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

    console.server.on_client_connect(connected)
    console.server.on_client_disconnect(disconnected)
    return app
