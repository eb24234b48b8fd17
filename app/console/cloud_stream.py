"""The live cloud to every browser, each at the pace its own link carries.

The cloud is cut into tiles (``CloudTiles``); a tile goes to a browser once, and again
only when its content changed beyond the sensor's noise. Each browser has its own copy
of the tiles (per-client scene nodes under ``/stage/cloud``), so each is sent what it
lacks when its link can take it:

* A browser is *ready* when viser holds (almost) nothing unsent for it and its socket's backlog
  (``LinkMeter``: written, not yet confirmed by the browser) is at most
  ``backlog_bytes``. A frame that finds it busy is not queued: it is marked stale, and
  the browser gets the newest tiles as soon as its socket confirms the backlog.
  A slow link therefore gets fewer updates, never older ones, and a stalled browser
  costs at most one cloud of unsent messages; the others are not held back.
* Each browser chooses its detail in its own **Your view** panel: *full* (the feed's
  voxels), *light* (``CloudTiles.light``, about a quarter of the points) or *auto*
  (light while more than ``AUTO_LIGHT_SKIPS`` of the frames found the link busy over
  the last seconds, full again after ``AUTO_HOLD_S`` of keeping up). The panel shows the
  frame it has, its update rate and how far behind it is (from the frame's time to the
  confirmation of the message that carried it).
* A browser that connects gets every tile at once. Frames that find it busy while that
  whole cloud is on its way (at most ``WHOLE_GRACE_S``) do not count as falling
  behind: 50 browsers joining together would otherwise all turn light, and all turn
  full again together ten seconds later, one whole cloud each at once.
* With ``tool_mesh``, each browser has its own tool, moved with the frame's tiles in
  the same message: one message per browser and frame carries all that moves.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import viser
from viser import _messages

from app.console.access.link_meter import LinkMeter
from app.console.cloud_tiles import CloudTiles, TileContent

log = logging.getLogger(__name__)
MM = 0.001
ROOT = "/stage/cloud"
QUALITIES = ("auto", "full", "light")
BACKLOG_BYTES = 64_000
"""A browser's socket may have this much unconfirmed before it is sent more: about
50 ms of a 10 Mbit/s link, a few frames' changes, a fifth of a whole cloud."""
UNSENT_MESSAGES = 16
"""A browser is ready while viser holds at most this many messages for it (its own
panels' updates may be passing through when a frame comes)."""
AUTO_LIGHT_SKIPS = 0.4
AUTO_FULL_SKIPS = 0.05
AUTO_HOLD_S = 10.0
WHOLE_GRACE_S = 2.0
"""A whole cloud's sending (a browser's first, or after a change of detail) is not
counted against the link for this long at most, s."""
TOOL_RGB = (176, 178, 184)
STATS_WINDOW_S = 2.0
STATUS_REFRESH_S = 0.5
"""How often a browser's rate and delay in its panel are worked out again, s."""


@dataclass
class ViewerStats:
    """One browser's stream, as its panel shows it."""

    frame_number: int = -1
    """The newest frame whose tiles were sent to it."""
    updates_per_s: float = 0.0
    delay_ms: float | None = None
    """Median over the last seconds: frame time to the browser's confirmation, ms."""
    level: str = "full"
    skipped_share: float = 0.0
    """Share of frames that found its link busy, over the last seconds."""


@dataclass
class _Viewer:
    client: viser.ClientHandle
    quality: str = "auto"
    level: str = "full"
    level_since_s: float = 0.0
    sent_versions: npt.NDArray[np.int64] | None = None
    """The version of each tile this browser has (-1: none), shape (n_tiles,)."""
    sent_level: str = "full"
    """The detail of the tiles it has (all alike: a change of detail resends them)."""
    nodes: dict[int, str] = field(default_factory=dict)
    """The scene name of each tile this browser has."""
    stale: bool = False
    whole_sent_s: float | None = None
    """When a whole cloud was last sent to it and is not yet confirmed (``None``: none)."""
    frame_number: int = -1
    in_transit: deque[tuple[float, float, int]] = field(default_factory=deque)
    """(push time, frame time, frame number) of updates not yet confirmed."""
    sends: deque[float] = field(default_factory=deque)
    offers: deque[tuple[float, bool]] = field(default_factory=deque)
    delays: deque[tuple[float, float]] = field(default_factory=deque)
    status: Any = None
    tool: Any = None
    tool_version: int = -1
    shown: ViewerStats = field(default_factory=ViewerStats)
    stats_at: float = -math.inf
    started: bool = False
    hidden: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


class CloudStream:
    """The live cloud's tiles to every admitted browser (see the module docstring).

    ``meter_of(client_id)``: the client's ``LinkMeter`` or ``None`` (unmetered: always
    ready); ``unsent_of(client_id)``: messages viser holds for it; ``admitted(client_id)``:
    whether it may see the scene. ``area_mm``: the tiled XY rectangle ((x0, y0), (x1, y1))
    in the stage frame.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        area_mm: tuple[tuple[float, float], tuple[float, float]],
        *,
        voxel_mm: float = 1.5,
        meter_of: Callable[[int], LinkMeter | None] = lambda _: None,
        unsent_of: Callable[[int], int] = lambda _: 0,
        admitted: Callable[[int], bool] = lambda _: True,
        backlog_bytes: int = BACKLOG_BYTES,
        clock: Callable[[], float] = time.perf_counter,
        tool_mesh: tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]] | None = None,
        whole_grace_s: float = WHOLE_GRACE_S,
    ) -> None:
        (x0, y0), (x1, y1) = area_mm
        self.server = server
        self.tiles = CloudTiles((x0, y0), (x1 - x0, y1 - y0), voxel_mm=voxel_mm)
        self.voxel_mm = voxel_mm
        self.meter_of = meter_of
        self.unsent_of = unsent_of
        self.admitted = admitted
        self.backlog_bytes = backlog_bytes
        self.clock = clock
        self.frame_number = -1
        self.frame_time_s = 0.0
        """When the newest frame was published (``clock``)."""
        self.changed_tiles: list[int] = []
        """The tiles the newest frame republished."""
        self.tool_mesh = tool_mesh
        self.whole_grace_s = whole_grace_s
        self.tool_position_m: tuple[float, float, float] | None = None
        """The tool's newest position (stage frame, m), drawn in each browser with the
        frame's tiles (``move_tool``)."""
        self._tool_version = 0
        self._viewers: dict[int, _Viewer] = {}
        self._lock = threading.Lock()
        self._tiles_lock = threading.Lock()
        self._closed = False
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)
        for client in server.get_clients().values():
            self._connected(client)

    # -- the feed side -------------------------------------------------------------------

    def publish(
        self,
        frame_number: int,
        points_mm: npt.ArrayLike,
        colors: npt.ArrayLike | None,
        frame_time_s: float | None = None,
    ) -> list[int]:
        """A new frame's cloud ((N, 3) stage frame, mm; colours (N, 3) uint8): update
        the tiles and offer the changes to every browser. Returns the tiles republished.
        ``frame_time_s``: when the frame was taken (``clock``; default now)."""
        with self._tiles_lock:
            changed = self.tiles.update(points_mm, colors)
            self.frame_number = frame_number
            self.frame_time_s = self.clock() if frame_time_s is None else frame_time_s
            self.changed_tiles = changed
        self._on_loop(self._offer_all)
        return changed

    def _offer_all(self) -> None:
        for viewer in self._current_viewers():
            try:
                self._offer(viewer, fresh=True)
            except Exception:  # a browser that left meanwhile; its disconnect follows
                log.debug("send to client %d failed", viewer.client.client_id, exc_info=True)

    def _on_loop(self, call: Callable[[], None]) -> None:
        """Run ``call`` on viser's event loop (where the sockets' confirmations arrive
        and the messages are encoded), else here. One thread then does all the sending:
        a second thread building messages would hold the interpreter while the loop
        waits for it at every socket write."""
        loop = getattr(self.server._websock_server, "_background_event_loop", None)  # pyright: ignore[reportPrivateUsage]
        if loop is None or loop.is_closed():
            call()
            return
        try:
            loop.call_soon_threadsafe(call)
        except RuntimeError:  # the loop closed meanwhile
            pass

    def move_tool(self, position_m: tuple[float, float, float]) -> None:
        """The tool's new position (stage frame, m): each browser gets it with its next
        update (the feed says where the tool is just before publishing the frame)."""
        with self._tiles_lock:
            self.tool_position_m = position_m
            self._tool_version += 1

    def close(self) -> None:
        self._closed = True

    # -- per browser ---------------------------------------------------------------------

    def stats(self, client_id: int) -> ViewerStats | None:
        """``client_id``'s stream now (``None``: not a viewer)."""
        viewer = self._viewers.get(client_id)
        if viewer is None:
            return None
        with viewer.lock:
            return self._stats(viewer, self.clock())

    def set_quality(self, client_id: int, quality: str) -> None:
        """``auto``, ``full`` or ``light`` for ``client_id`` (as its panel does)."""
        if quality not in QUALITIES:
            raise ValueError(f"quality must be one of {', '.join(QUALITIES)}, got {quality!r}")
        viewer = self._viewers.get(client_id)
        if viewer is None:
            return
        with viewer.lock:
            viewer.quality = quality
            self._choose_level(viewer, self.clock())
        self._offer(viewer)

    def set_visible(self, client_id: int, visible: bool) -> None:
        """Show or hide ``client_id``'s live cloud (hidden: nothing is sent to it, as
        while it reviews a past session; shown again, it gets what it lacks)."""
        viewer = self._viewers.get(client_id)
        if viewer is None:
            return
        with viewer.lock:
            viewer.hidden = not visible
            scene = viewer.client.scene
            with viewer.client.atomic():
                for name in viewer.nodes.values():
                    scene._queue_scene_message(  # pyright: ignore[reportPrivateUsage]
                        _messages.SetSceneNodeVisibilityMessage(name, visible)
                    )
                if viewer.tool is not None:
                    viewer.tool.visible = visible
        if visible:
            self._offer(viewer)

    def _current_viewers(self) -> list[_Viewer]:
        with self._lock:
            return list(self._viewers.values())

    def _connected(self, client: viser.ClientHandle) -> None:
        viewer = _Viewer(client, level_since_s=self.clock())
        with self._lock:
            self._viewers[client.client_id] = viewer
        meter = self.meter_of(client.client_id)
        if meter is not None:
            meter.listeners.append(lambda: self._confirmed(viewer))
        if self.frame_number >= 0:
            self._offer(viewer)

    def _disconnected(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._viewers.pop(client.client_id, None)

    def _ready(self, viewer: _Viewer) -> bool:
        client_id = viewer.client.client_id
        if self.unsent_of(client_id) > UNSENT_MESSAGES:
            return False
        meter = self.meter_of(client_id)
        return meter is None or meter.unacked_bytes <= self.backlog_bytes

    def _offer(self, viewer: _Viewer, *, fresh: bool = False) -> None:
        """Send ``viewer`` the newest tiles it lacks if its link is ready, else mark it
        stale (its next confirmation sends them). ``fresh``: a new frame's offer (counted
        for the auto detail)."""
        if self._closed or self.frame_number < 0:
            return
        if not self.admitted(viewer.client.client_id):
            return
        now = self.clock()
        with viewer.lock:
            ready = self._ready(viewer) and not viewer.hidden
            if viewer.whole_sent_s is not None and now - viewer.whole_sent_s > self.whole_grace_s:
                viewer.whole_sent_s = None
            if fresh and not viewer.hidden and viewer.whole_sent_s is None:
                viewer.offers.append((now, not ready))
                self._trim(viewer, now)
            if not ready:
                viewer.stale = True
                return
            self._choose_level(viewer, now)
            self._send(viewer, now)

    def _confirmed(self, viewer: _Viewer) -> None:
        """``viewer``'s socket confirmed a write (on viser's event loop)."""
        meter = self.meter_of(viewer.client.client_id)
        if meter is None:
            return
        now = self.clock()
        with viewer.lock:
            while viewer.in_transit and viewer.in_transit[0][0] <= meter.delivered_send_start_s:
                _, frame_time, _ = viewer.in_transit.popleft()
                viewer.delays.append((now, (now - frame_time) * 1e3))
            whole = viewer.whole_sent_s
            if whole is not None and whole <= meter.delivered_send_start_s:
                viewer.whole_sent_s = None
            stale = viewer.stale
        if stale and self._ready(viewer):
            try:
                self._offer(viewer)
            except Exception:  # a departed client's handles; its disconnect follows
                log.debug("late send to client %d failed", viewer.client.client_id, exc_info=True)

    def _send(self, viewer: _Viewer, now: float) -> None:
        """Send ``viewer`` every tile whose version or level it lacks (holding its lock)."""
        client = viewer.client
        with self._tiles_lock:
            frame_number, frame_time = self.frame_number, self.frame_time_s
            tool_position, tool_version = self.tool_position_m, self._tool_version
            versions = self.tiles.versions()
            if viewer.sent_versions is None or viewer.sent_level != viewer.level:
                viewer.sent_versions = np.full(len(versions), -1, dtype=np.int64)
                viewer.sent_level = viewer.level
                viewer.whole_sent_s = now
            lacking = np.flatnonzero((versions >= 0) & (versions != viewer.sent_versions))
            pick = self.tiles.light if viewer.level == "light" else self.tiles.tile
            wanted: list[tuple[int, TileContent]] = []
            for tile in lacking.tolist():
                content = pick(tile)
                if content is not None:
                    wanted.append((tile, content))
        viewer.stale = False
        tool_moved = tool_position is not None and viewer.tool_version != tool_version
        if not wanted and viewer.frame_number == frame_number and not tool_moved:
            return
        with client.atomic():
            if not viewer.started:
                client.scene.add_frame(ROOT, show_axes=False)
                with client.gui.add_folder("Your view", expand_by_default=False):
                    dropdown = client.gui.add_dropdown(
                        "Cloud detail",
                        QUALITIES,
                        initial_value=viewer.quality,
                        hint="auto: full detail while your link keeps up, light when it "
                        "cannot; light: a quarter of the points",
                    )
                    viewer.status = client.gui.add_markdown("")

                @dropdown.on_update
                def _(_: Any) -> None:
                    self.set_quality(client.client_id, str(dropdown.value))

                if self.tool_mesh is not None:
                    vertices, faces = self.tool_mesh
                    viewer.tool = client.scene.add_mesh_simple(
                        "/stage/tool", vertices=vertices, faces=faces, color=TOOL_RGB
                    )
                viewer.started = True
            if tool_moved and viewer.tool is not None and tool_position is not None:
                viewer.tool.position = tool_position
                viewer.tool_version = tool_version
            for tile, content in wanted:
                self._draw_tile(viewer, tile, content)
                viewer.sent_versions[tile] = content.version
            viewer.frame_number = frame_number
            viewer.sends.append(now)
            viewer.in_transit.append((now, frame_time, frame_number))
            if now - viewer.stats_at >= STATUS_REFRESH_S:
                viewer.shown, viewer.stats_at = self._stats(viewer, now), now
            viewer.status.content = _status_text(
                dataclasses.replace(viewer.shown, frame_number=frame_number, level=viewer.level)
            )
        client.flush()

    def _draw_tile(self, viewer: _Viewer, tile: int, content: TileContent) -> None:
        """Create or update ``tile`` in ``viewer``'s scene.

        The messages are made here and queued as viser's own handles queue theirs
        (stamped with the browser's scope), without a handle per tile and browser: a
        handle's creation costs ~0.7 ms (its type hints, its registry), 100 ms for a
        browser's 144 tiles, and its setters cast, compare and copy the arrays for every
        browser. The tile's arrays are made once and shared by every browser's message.
        """
        points = content.points_m_float16
        colors = content.colors
        if colors is None:
            colors = np.full((len(points), 3), 200, dtype=np.uint8)
        scene = viewer.client.scene
        name = viewer.nodes.get(tile)
        if name is None:
            tx, ty = divmod(tile, self.tiles.tiles_xy[1])
            name = viewer.nodes[tile] = f"{ROOT}/{tx}_{ty}"
            props = _messages.PointCloudProps(
                points=points,
                colors=colors,
                point_size=self.voxel_mm * MM,
                point_shape="square",
                precision="float16",
                scale=1.0,
                point_shading="gradient",
            )
            scene._queue_scene_message(_messages.PointCloudMessage(name=name, props=props))  # pyright: ignore[reportPrivateUsage]
            scene._queue_scene_message(  # pyright: ignore[reportPrivateUsage]
                _messages.SetSceneNodeVisibilityMessage(name, not viewer.hidden)
            )
        else:
            scene._queue_scene_message(  # pyright: ignore[reportPrivateUsage]
                _messages.SceneNodeUpdateMessage(name, {"points": points, "colors": colors})
            )

    @staticmethod
    def _trim(viewer: _Viewer, now: float) -> None:
        """Forget what is older than the stats window (holding its lock)."""
        since = now - STATS_WINDOW_S
        while viewer.sends and viewer.sends[0] < since:
            viewer.sends.popleft()
        for queue in (viewer.offers, viewer.delays):
            while queue and queue[0][0] < since:
                queue.popleft()
        # the transit list of a browser that never confirms stays one window long
        while len(viewer.in_transit) > 256:
            viewer.in_transit.popleft()

    def _stats(self, viewer: _Viewer, now: float) -> ViewerStats:
        self._trim(viewer, now)
        span = min(STATS_WINDOW_S, max(now - viewer.level_since_s, 1e-3))
        delays = [d for _, d in viewer.delays]
        skipped = sum(1 for _, busy in viewer.offers if busy)
        return ViewerStats(
            frame_number=viewer.frame_number,
            updates_per_s=len(viewer.sends) / max(span, 0.5),
            delay_ms=statistics.median(delays) if delays else None,
            level=viewer.level,
            skipped_share=skipped / len(viewer.offers) if viewer.offers else 0.0,
        )

    def _choose_level(self, viewer: _Viewer, now: float) -> None:
        if viewer.quality != "auto":
            level = viewer.quality
        else:
            stats = self._stats(viewer, now)
            level = viewer.level
            enough = len(viewer.offers) >= 10
            if level == "full" and enough and stats.skipped_share > AUTO_LIGHT_SKIPS:
                level = "light"
            elif (
                level == "light"
                and now - viewer.level_since_s >= AUTO_HOLD_S
                and stats.skipped_share < AUTO_FULL_SKIPS
            ):
                level = "full"
        if level != viewer.level:
            log.info("client %d: %s cloud detail", viewer.client.client_id, level)
            viewer.level, viewer.level_since_s = level, now


def _status_text(stats: ViewerStats) -> str:
    delay = "—" if stats.delay_ms is None else f"{stats.delay_ms:.0f} ms behind"
    return (
        f"cloud frame {stats.frame_number} · {stats.updates_per_s:.1f} updates/s · "
        f"{delay} · {stats.level} detail"
    )
