"""The viser server: the scene in the stage frame (samples, stage axes, workspace, and
with a camera the calibrated frustum, the live point cloud and the tool).

Display units: viser's viewer is metric, so stage-frame millimetres are shown as
metres (``MM``); the ``/stage`` frame is the stage frame (origin at the homed corner).
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import trimesh
import viser
import viser.transforms as vtf

from app.console.access import page_headers
from app.console.access.guard import ConsoleGuard, install_guard
from app.console.access.keys import allowed_origins, origin_of
from app.console.cloud_stream import CloudStream
from app.console.page.toasts import AlarmToasts
from app.recording.bus import CloudFrame, DeviceLost, EventBus, ToolMoved
from hardware.interfaces import CameraIntrinsics
from hardware.sim.meshes import sample_meshes, workspace_edges
from hardware.sim.scene import Scene

log = logging.getLogger(__name__)
MM = 0.001
"""Metres per millimetre, for viser's viewer."""
LOOPBACK = {"127.0.0.1", "localhost", "::1"}
STOP_TIMEOUT_S = 1.5
"""How long ``Console.stop`` waits for viser's own stop, s."""


WILDCARDS = {"0.0.0.0", "::", ""}


def machine_addresses(*, ipv6: bool = False) -> list[str]:
    """This machine's IP addresses other machines can reach (not loopback, not IPv6
    link-local), IPv4 first; IPv6 ones too if ``ipv6``."""
    import psutil

    v4: list[str] = []
    v6: list[str] = []
    for entries in psutil.net_if_addrs().values():
        for entry in entries:
            if entry.family not in (socket.AF_INET, socket.AF_INET6):
                continue  # a link-layer (MAC) address
            address = ipaddress.ip_address(entry.address.split("%")[0])
            if address.is_loopback or address.is_link_local:
                continue
            (v4 if address.version == 4 else v6).append(str(address))
    return sorted(set(v4)) + (sorted(set(v6)) if ipv6 else [])


def _bracketed(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def direct_urls(host: str, port: int) -> list[str]:
    """The ``http://`` addresses of a console listening on ``host:port``: for a
    wildcard bind one per address of this machine others can reach (loopback if it
    has none), else ``host`` itself."""
    hosts = machine_addresses(ipv6=host == "::") if host in WILDCARDS else [host]
    return [f"http://{_bracketed(h)}:{port}" for h in hosts or ["127.0.0.1"]]


class ExposedBindWarning(UserWarning):
    """The console is listening on an interface other people can reach."""


@dataclass
class Console:
    """A running console and the handles of what it shows."""

    server: viser.ViserServer
    scene: Scene | None
    travel_mm: tuple[float, float, float]
    guard: ConsoleGuard
    nodes: dict[str, object] = field(default_factory=dict)
    public_url: str | None = None
    """The address a reverse proxy in front serves the console at (``None``: none)."""
    cloud: CloudStream | None = None
    """The live cloud's per-browser stream (``show_live``)."""

    @property
    def urls(self) -> list[str]:
        """Addresses to open in a browser: for a wildcard bind (``0.0.0.0``, ``::``) one
        per address of this machine that others can reach (loopback only if it has
        none), else the one it listens on."""
        if self.public_url is not None:
            return [self.public_url.rstrip("/")]
        return direct_urls(self.server.get_host(), self.server.get_port())

    @property
    def url(self) -> str:
        """The address to open in a browser (the first of ``urls``)."""
        return self.urls[0]

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        """Shut the server down: every browser's socket is cut at once, and viser's own
        stop gets ``timeout_s`` (s). A peer that never finishes its handshake can hold
        viser's stop for its 10 s handshake timeout; that is then left to finish on its
        own (its threads do not keep the process alive)."""
        self.guard.abort_sockets()
        stopper = threading.Thread(target=self.server.stop, name="viser-stop", daemon=True)
        stopper.start()
        stopper.join(timeout_s)
        if stopper.is_alive():
            log.warning(
                "the web server is still closing connections after %.1f s; not waiting", timeout_s
            )


def _refuse_share_url(*_args: object, **_kwargs: object) -> None:
    log.warning("refused a request for a public share URL (the share tunnel is disabled)")


def start_console(
    scene: Scene | None,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    travel_mm: tuple[float, float, float] | None = None,
    public_url: str | None = None,
    admission: bool = False,
) -> Console:
    """Start viser on ``host:port`` and draw the stage (and the simulated ``scene``'s
    samples and microphones, if given). ``port=0`` picks a free one. Without a scene,
    ``travel_mm`` (the real stage's X, Y, Z travel) sizes the workspace.

    Browsers' sockets must come from the console's own origin: ``public_url`` (the
    ``https://`` address of a reverse proxy in front, whose ``X-Real-IP`` is then
    taken as the browser's address), else this machine's addresses it listens on.
    ``admission``: the shared scene waits until the guard admits a socket."""
    if public_url is not None:
        origin_of(public_url)  # a clear error before anything listens
    if travel_mm is None:
        if scene is None:
            raise ValueError("a console without a scene needs the stage travel (travel_mm)")
        travel_mm = scene.stage.travel_mm
    if host not in LOOPBACK:
        import warnings

        warnings.warn(
            f"the console listens on {host}: anyone who can reach this address can "
            "connect. Put it behind an authenticating proxy.",
            ExposedBindWarning,
            stacklevel=2,
        )
    page_headers.install()  # before viser starts serving its page
    server = viser.ViserServer(host=host, port=port, label="delineate", verbose=False)
    bound = server.get_port()
    origins = allowed_origins(host, bound, public_url=public_url, urls=direct_urls(host, bound))
    guard = install_guard(  # before any browser can have connected
        server, origins=origins, admission=admission, forwarded_for=public_url is not None
    )
    # viser opens a public tunnel on any client's request; switch that off.
    server.request_share_url = _refuse_share_url  # type: ignore[method-assign]
    console = Console(
        server=server,
        scene=scene,
        travel_mm=tuple(float(t) for t in travel_mm),  # type: ignore[arg-type]
        guard=guard,
        public_url=public_url,
    )
    _draw_scene(console)
    return console


def _draw_scene(console: Console) -> None:
    server, scene = console.server, console.scene
    server.scene.set_up_direction("+z")
    server.gui.configure_theme(show_share_button=False, control_width="large")
    nodes = console.nodes
    nodes["/stage"] = server.scene.add_frame(
        "/stage", show_axes=True, axes_length=AXIS_MM * MM, axes_radius=0.8 * MM
    )
    root_scale = MM
    travel = console.travel_mm
    _draw_axis_labels(server, nodes, travel)
    edges = workspace_edges(travel) * root_scale
    nodes["/stage/workspace"] = server.scene.add_line_segments(
        "/stage/workspace",
        points=edges,
        colors=(120, 160, 220),
        thickness=1.5,
        thickness_units="screen",
    )
    cx = travel[0] / 2 * MM
    cy = travel[1] / 2 * MM
    server.initial_camera.look_at = (cx, cy, 0.0)
    server.initial_camera.position = (cx, cy - 0.30, 0.25)
    server.initial_camera.up = (0.0, 0.0, 1.0)
    server.initial_camera.near = 0.005
    nodes["/stage/table"] = server.scene.add_grid(
        "/stage/table",
        width=travel[0] * MM,
        height=travel[1] * MM,
        cell_size=10.0 * MM,
        section_size=50.0 * MM,
        position=(cx, cy, 0.0),
    )
    if scene is None:
        return
    for sample in sample_meshes(scene):
        mesh = sample.mesh.copy()
        mesh.apply_scale(root_scale)
        name = f"/stage/samples/{sample.name}"
        nodes[name] = server.scene.add_mesh_simple(
            name,
            vertices=np.asarray(mesh.vertices, dtype=np.float32),
            faces=np.asarray(mesh.faces, dtype=np.uint32),
            color=sample.color_rgb,
            flat_shading=False,
        )
    for mic in scene.microphones:
        name = f"/stage/microphones/{mic.name}"
        nodes[name] = server.scene.add_icosphere(
            name,
            radius=3.0 * MM,
            color=(230, 180, 40),
            position=np.asarray(mic.position_mm, dtype=np.float64) * root_scale,
        )
        nodes[f"{name}/label"] = server.scene.add_label(f"{name}/label", text=f"mic {mic.name}")

    with server.gui.add_folder("Scene"):
        nodes["gui/scene"] = server.gui.add_markdown(
            f"**{scene.name}**: {scene.description}\n\n"
            + "\n".join(f"- `{s.name}`: {scene.materials[s.material].label}" for s in scene.samples)
        )


AXIS_MM = 40.0
"""Length of the drawn stage axes, mm."""
TICK_MM = 50.0
"""The scale's labelled ticks along the stage's X and Y edges, mm (the table's grid has
10 mm cells and 50 mm sections)."""


def _draw_axis_labels(
    server: viser.ViserServer, nodes: dict[str, object], travel: tuple[float, float, float]
) -> None:
    """Name the stage axes at their tips and label the table's edges every ``TICK_MM``."""
    for axis, tip in (("X", (1, 0, 0)), ("Y", (0, 1, 0)), ("Z", (0, 0, 1))):
        name = f"/stage/axes/{axis}"
        nodes[name] = server.scene.add_label(
            name,
            text=f"{axis} (mm)" if axis != "Z" else "Z",
            position=np.asarray(tip, dtype=np.float64) * (AXIS_MM + 4.0) * MM,
            font_screen_scale=0.8,
            anchor="center-center",
        )
    for axis, length in (("x", travel[0]), ("y", travel[1])):
        for value in np.arange(TICK_MM, length + 1e-6, TICK_MM):
            at = (value, -6.0, 0.0) if axis == "x" else (-6.0, value, 0.0)
            name = f"/stage/scale/{axis}{int(value)}"
            nodes[name] = server.scene.add_label(
                name,
                text=f"{value:g}",
                position=np.asarray(at) * MM,
                font_screen_scale=0.7,
                anchor="center-center",
            )


def overview_camera(
    stage_from_camera: np.ndarray, look_at_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A viewer position (m) and look-at point (m) from which both the sample at
    ``look_at_mm`` and the camera (pose ``stage_from_camera``, 4x4, mm) are in view:
    behind the camera's side of the table, further out and turned 30 degrees about Z."""
    camera_mm = np.asarray(stage_from_camera, dtype=np.float64)[:3, 3]
    target = np.asarray(look_at_mm, dtype=np.float64)
    offset = camera_mm - target
    turn = math.radians(30.0)
    c, s = math.cos(turn), math.sin(turn)
    offset = np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1], offset[2]])
    offset[:2] *= 2.2
    offset[2] *= 1.15
    return (target + offset) * MM, target * MM


def _frustum_pose(stage_from_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position in metres) of a 4x4 similarity ``T_stage_from_camera`` (mm)."""
    pose = np.asarray(stage_from_camera, dtype=np.float64)
    scale = float(np.cbrt(np.linalg.det(pose[:3, :3])))
    return vtf.SO3.from_matrix(pose[:3, :3] / scale).wxyz, pose[:3, 3] * MM


def _scene_centre_mm(console: Console) -> np.ndarray:
    """The middle of the samples (their footprints' bounding box), else of the travel,
    at the table, mm."""
    scene = console.scene
    if scene is not None and scene.samples:
        corners = np.concatenate(
            [np.asarray(s.footprint_xy_mm, dtype=np.float64) for s in scene.samples]
        )
        centre = (corners.min(axis=0) + corners.max(axis=0)) / 2
        return np.array([centre[0], centre[1], 0.0])
    return np.array([console.travel_mm[0] / 2, console.travel_mm[1] / 2, 0.0])


def move_camera(console: Console, stage_from_camera: np.ndarray) -> None:
    """Show the camera frustum at a new calibrated pose (4x4, mm)."""
    handle = console.nodes.get("/stage/camera")
    if handle is None:
        return
    wxyz, position = _frustum_pose(stage_from_camera)
    with console.server.atomic():
        handle.wxyz = wxyz  # type: ignore[attr-defined]
        handle.position = position  # type: ignore[attr-defined]


LIVE_STATUS_S = 1.0
"""The shared Live line is rewritten at most this often, s."""


def show_live(
    console: Console,
    bus: EventBus,
    stage_from_camera: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    tool_mesh: trimesh.Trimesh | None = None,
    audience: Callable[[], Mapping[int, viser.ClientHandle]] | None = None,
    voxel_mm: float = 1.5,
    toasts: AlarmToasts | None = None,
) -> Callable[[], None]:
    """Show the camera frustum, the live cloud and the tool; follow the bus's
    ``CloudFrame``, ``ToolMoved`` and ``DeviceLost`` events. Returns an unsubscribe.
    ``audience()``: the browsers a lost device is told to (default: every client).
    The cloud goes to each browser through ``console.cloud`` (``CloudStream``: tiles
    sent when they change, at each link's pace); ``voxel_mm`` is the feed's voxel.
    ``toasts``: where a lost device's notifications are kept (they close with the others
    when the bench recovers)."""
    toasts = toasts or AlarmToasts()
    audience = audience or console.server.get_clients
    server, nodes = console.server, console.nodes
    rotation, position = _frustum_pose(stage_from_camera)
    nodes["/stage/camera"] = server.scene.add_camera_frustum(
        "/stage/camera",
        fov=2.0 * math.atan(intrinsics.height / 2.0 / intrinsics.fy),
        aspect=intrinsics.width / intrinsics.height,
        scale=30.0 * MM,
        thickness=1.5,
        thickness_units="screen",
        color=(90, 90, 110),
        wxyz=rotation,
        position=position,
    )
    tool_arrays = None
    if tool_mesh is not None:
        mesh = tool_mesh.copy()
        mesh.apply_scale(MM)
        tool_arrays = (
            np.asarray(mesh.vertices, dtype=np.float32),
            np.asarray(mesh.faces, dtype=np.uint32),
        )
    look_at = _scene_centre_mm(console)
    position, target = overview_camera(stage_from_camera, look_at)
    server.initial_camera.position = tuple(position)
    server.initial_camera.look_at = tuple(target)
    server.initial_camera.up = (0.0, 0.0, 1.0)
    with server.gui.add_folder("Live"):
        status = server.gui.add_markdown("waiting for the camera…")
    nodes["gui/live"] = status
    guard = console.guard
    stream = console.cloud = CloudStream(
        server,
        ((0.0, 0.0), (console.travel_mm[0], console.travel_mm[1])),
        voxel_mm=voxel_mm,
        meter_of=guard.link_meter,
        unsent_of=guard.unsent_messages,
        admitted=guard.is_admitted,
        tool_mesh=tool_arrays,
    )
    shown = {"frames": 0, "since": time.monotonic(), "fps": 0.0, "said": -math.inf}

    def on_event(event: object) -> None:
        if isinstance(event, CloudFrame):
            stream.publish(event.frame_number, event.points_mm, event.colors)
            shown["frames"] += 1
            elapsed = time.monotonic() - shown["since"]
            if elapsed >= 2.0:
                shown["fps"] = shown["frames"] / elapsed
                shown["frames"], shown["since"] = 0, time.monotonic()
            rate = f", {shown['fps']:.0f} frames/s" if shown["fps"] else ""
            # the shared line once a second (each browser's own panel says which frame
            # it has); with the time, so a watcher sees the feed is alive even when the
            # picture does not change
            if time.monotonic() - shown["said"] >= LIVE_STATUS_S:
                shown["said"] = time.monotonic()
                now = time.time()
                at = time.strftime("%H:%M:%S", time.localtime(now))
                points = len(event.points_mm)
                status.content = f"frame {event.frame_number}: {points:,} points{rate} · {at}"
            log.debug("frame %d cloud made in %.1f ms", event.frame_number, event.render_ms)
        elif isinstance(event, ToolMoved):
            stream.move_tool((event.x_mm * MM, event.y_mm * MM, event.z_mm * MM))
        elif isinstance(event, DeviceLost):
            status.content = f"**{event.device} lost**: {event.message}"
            for client in audience().values():
                toasts.show(client, f"The {event.device} stopped", event.message)

    return bus.subscribe(on_event, kinds=(CloudFrame, ToolMoved, DeviceLost))
