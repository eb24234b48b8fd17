"""The console streaming the live cloud to 1 and to 10 browser-like observers.

Set-up: ``start_console(load_scene("concentric"), port=0)`` with ``show_live`` (frustum,
tool mesh, live cloud). Frames of the simulated D435i on ``concentric``, with the tool
moving through the picture, are rendered and turned into ``CloudFrame`` and
``ToolMoved`` events by ``LiveFeed.step`` beforehand (1.5 mm voxels, the feed's
default; the crop is the stage's travel box). Rendering and the cloud's own making are
therefore not in the server's figures. The events are then published on the console's
bus at 15 Hz. The observers are raw websocket clients (``tests/viser_wire.py``, headers
decoded, arrays skipped) in a separate process, so the server process's CPU time is
its own.

Figures for each client count (``clients_1``, ``clients_10``):

* ``server_cpu_ms_per_frame``: the server process's CPU time (``time.process_time``,
  every thread) over the streaming window, divided by the frames published, in ms.
  It covers the bus callback, viser's casts and copies, per-client serialisation and
  the sends. ``server_idle_cpu_ms_per_s`` is the same process with the clients
  connected and nothing published, in ms per second.
* ``bytes_per_frame_per_client``: websocket bytes one client receives per frame
  (the cloud, its colours, the status text and the tool's pose), mean over clients.
* ``frame_to_wire_ms_median`` / ``_p90``: from just before ``bus.publish`` of a frame to
  the moment a client has the whole websocket message holding that frame's points,
  in ms, pooled over clients. The frame is recognised by its number in the Live
  status markdown. A loopback client's receive time is an upper bound on when the
  message left the server. ``frame_to_encoded_ms_*`` is the lower bound: viser's own
  stamp (``timestampSec``), taken once it has turned the window's messages into dicts,
  before msgpack, zstd and the send.
  Both clocks are ``CLOCK_MONOTONIC`` (``time.perf_counter`` on Linux), so the
  processes can be compared.
* ``min_client_hz``: the slowest client's rate of frames received, in Hz. A frame counts
  when its points reached the client (viser drops stale frames for a client that lags).
  ``median_client_hz`` is the median client.

Diagnostics: ``publish_late_ms_*`` is how late the publisher itself was against the
15 Hz schedule. On a busy machine a late frame goes out right behind the next, and
viser sends only the newer of the two. ``points_and_colours_in_separate_messages_share``
is the share of frames whose points and colours reached a client in different
websocket messages. ``show_live`` assigns them outside ``server.atomic()``, so a
browser can draw one frame's points with the previous frame's colours.
``observer_process_cpu_ms_per_frame`` is what the 1 or 10 observers cost their own
process.

``breakdown`` says where the server's time goes, measured in this process without a
network. For the same frames decimated at 1, 1.5, 2 and 3 mm it gives the points, the
bytes of a whole frame's window (what a joining browser gets), ``publish_ms`` (the bus
callback: the tiles' change detection and queueing, no browser connected) and
``encode_ms_per_client`` (viser's window encoding of a whole frame: placeholders,
msgpack, zstd, the join).

Anchor: the goal figures. The goal is 15 Hz to every client, and a frame on the
wire within one frame period (66 ms). ``meets_goal`` holds for a client count when
``min_client_hz >= 0.95 * 15`` and ``frame_to_wire_ms_p90 <= 66``. Prints one JSON
line.

    .venv/bin/python tests/benchmarks/bench_console.py [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import viser

TESTS = Path(__file__).resolve().parents[1]
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

from viser_wire import ViserWireClient, WireFrame, WireMessage, tls_client_context  # noqa: E402

GOAL_HZ = 15.0
GOAL_DELAY_MS = 66.0
CLOUD = "/stage/cloud/"
"""The live cloud's tiles (``CloudStream``): per-client nodes under this name."""
STATUS = re.compile(r"^cloud frame (\d+) ")
"""A browser's own **Your view** text, sent with the tiles of each frame it is given
(``CloudStream``): ``cloud frame N · ...``."""

Record = tuple[float, int, float, int, int, int]
"""One websocket frame at an observer: (receive perf_counter s, bytes, server stamp s,
cloud points bytes, cloud colours bytes, status frame number or -1)."""


# -- the observers (a separate process) -------------------------------------------------


def observe(
    target: str, n_clients: int, *, cafile: str | None = None, origin: str | None = None
) -> None:
    """Connect ``n_clients`` observers to ``target`` (a port, or a ``ws(s)://`` URL;
    ``cafile`` the CA a ``wss://`` certificate is checked against, ``origin`` the
    ``Origin`` they send); print ``ready`` once all have the replayed scene, record
    every frame until a line arrives on stdin, then print one JSON object: each
    client's records (``Record``) and this process's CPU time (s)."""
    context = tls_client_context(cafile) if cafile else None
    where: int | str = int(target) if target.isdigit() else target
    records: list[list[Record]] = [[] for _ in range(n_clients)]

    def recorder(index: int) -> Callable[[WireFrame, list[WireMessage]], None]:
        def on_frame(frame: WireFrame, messages: list[WireMessage]) -> None:
            points = colors = 0
            status = -1
            for message in messages:
                data = message.data
                if message.type == "SceneNodeUpdateMessage" and str(
                    data.get("name", "")
                ).startswith(CLOUD):
                    updates = data.get("updates", {})
                    if "points" in updates:
                        points += message.buffer_nbytes(updates["points"])
                    if "colors" in updates:
                        colors += message.buffer_nbytes(updates["colors"])
                elif message.type == "GuiUpdateMessage":  # markdown text is "_markdown"
                    for value in data.get("updates", {}).values():
                        match = STATUS.match(value) if isinstance(value, str) else None
                        if match:
                            status = int(match.group(1))
            records[index].append(
                (
                    frame.received_perf_s,
                    frame.nbytes,
                    frame.server_perf_s or 0.0,
                    points,
                    colors,
                    status,
                )
            )

        return on_frame

    clients = [
        ViserWireClient(
            where,
            decode="headers",
            keep_messages=False,
            on_frame=recorder(i),
            ssl_context=context,
            origin=origin,
        )
        for i in range(n_clients)
    ]
    for client in clients:
        client.wait_replay_done(timeout_s=30.0)
    print("ready", flush=True)
    cpu_start = time.process_time()
    sys.stdin.readline()
    cpu_s = time.process_time() - cpu_start
    for client in clients:
        client.close()
    errors = [repr(c.error) for c in clients if c.error is not None]
    print(json.dumps({"records": records, "cpu_s": cpu_s, "errors": errors}))


# -- the server side ----------------------------------------------------------------------


@dataclasses.dataclass
class Frames:
    """Pre-made live events: one (cloud, tool) pair per distinct camera frame."""

    clouds: list[Any]
    tools: list[Any]
    render_ms: float
    """Median time ``LiveFeed.step`` spent making a cloud (deprojection, crop and
    decimation), ms."""


class _Replay:
    """A camera that hands out pre-rendered frames in turn (``Camera``), and the tool
    position each was rendered with."""

    def __init__(self, frames: Sequence[Any], tips: Sequence[tuple[float, float, float]]) -> None:
        self.frames, self.tips, self.index = list(frames), list(tips), -1
        self.intrinsics = frames[0].intrinsics

    def read_latest(self, max_age_s: float = 0.5) -> Any:
        self.index = (self.index + 1) % len(self.frames)
        return self.frames[self.index]

    def tool(self) -> Any:
        from hardware.interfaces import StagePosition

        return StagePosition(*self.tips[self.index])


def make_frames(camera: Any, box: Any, n: int, voxel_mm: float) -> Frames:
    """``n`` frames of ``camera`` with the tool moving, as ``LiveFeed`` events."""
    from app.recording.bus import CloudFrame, EventBus, ToolMoved
    from app.recording.live import LiveFeed

    tips = [(60.0 + 80.0 * i / n, 80.0 + 40.0 * i / n, 40.0) for i in range(n)]
    rendered = [camera.render(i, tips[i]) for i in range(n)]
    replay = _Replay(rendered, tips)
    bus = EventBus()
    clouds: list[Any] = []
    tools: list[Any] = []
    bus.subscribe(clouds.append, kinds=(CloudFrame,))
    bus.subscribe(tools.append, kinds=(ToolMoved,))
    feed = LiveFeed(
        replay, camera.stage_from_camera, bus, tool=replay.tool, crop_box_mm=box, voxel_mm=voxel_mm
    )
    for _ in range(n):
        feed.step()
    return Frames(clouds, tools, float(np.median([c.render_ms for c in clouds])))


def start(scene: Any, camera: Any, public_url: str | None = None) -> tuple[Any, Any]:
    """A console with the live view on a fresh bus: (console, bus). ``public_url``:
    the address of a proxy in front (see ``start_console``)."""
    from app.console.heap import freeze_startup_objects
    from app.console.server import show_live, start_console
    from app.recording.bus import EventBus
    from hardware.sim.camera import ToolShape

    console = start_console(scene, port=0, public_url=public_url)
    bus = EventBus()
    show_live(
        console, bus, camera.stage_from_camera, camera.intrinsics, tool_mesh=ToolShape().mesh()
    )
    freeze_startup_objects()  # as `delineate serve` does
    return console, bus


def publish(bus: Any, frames: Frames, number: int) -> None:
    """Publish the events of frame ``number`` (cycling through the distinct frames)."""
    k = number % len(frames.clouds)
    time_s = number / GOAL_HZ
    # as the live feed does: the tool's move, then the frame it was seen in
    bus.publish(dataclasses.replace(frames.tools[k], time_s=time_s))
    bus.publish(dataclasses.replace(frames.clouds[k], frame_number=number, time_s=time_s))


Route = Callable[[int], contextlib.AbstractContextManager[list[str]]]
"""How observers reach a console on a port: a context (around the phase) that gives
the observers' command-line arguments (``--observe TARGET N`` and options)."""


@contextlib.contextmanager
def direct(port: int) -> Any:
    yield [str(port)]


def run_phase(
    scene: Any,
    camera: Any,
    frames: Frames,
    n_clients: int,
    n_frames: int,
    warmup: int,
    *,
    route: Route = direct,
    public_url: str | None = None,
) -> dict[str, Any]:
    """Stream ``n_frames`` (after ``warmup`` unmeasured ones) to ``n_clients`` observers,
    who reach the console by ``route`` (straight to its port by default)."""
    console, bus = start(scene, camera, public_url)
    with contextlib.ExitStack() as stack:
        stack.callback(console.stop)
        target = stack.enter_context(route(console.server.get_port()))
        publish(bus, frames, 0)  # the cloud exists before anyone connects
        observer = subprocess.Popen(
            [sys.executable, __file__, "--observe", target[0], str(n_clients), *target[1:]],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert observer.stdin is not None and observer.stdout is not None
        try:
            if observer.stdout.readline().strip() != "ready":
                raise RuntimeError("the observers did not connect")
            deadline = time.monotonic() + 10.0
            while len(console.server.get_clients()) < n_clients:
                if time.monotonic() > deadline:
                    raise RuntimeError("the server did not register every observer")
                time.sleep(0.01)

            idle_s = 0.5
            cpu = time.process_time()
            time.sleep(idle_s)
            idle_cpu_ms_per_s = (time.process_time() - cpu) * 1e3 / idle_s

            period = 1.0 / GOAL_HZ
            published: dict[int, float] = {}
            late_ms: list[float] = []
            numbers = range(1, 1 + warmup + n_frames)
            t0 = time.perf_counter() + period
            cpu_start = wall_start = 0.0
            for i, number in enumerate(numbers):
                _sleep_until(t0 + i * period)
                if number == 1 + warmup:  # the measured window starts
                    cpu_start, wall_start = time.process_time(), time.perf_counter()
                published[number] = time.perf_counter()
                late_ms.append((published[number] - (t0 + i * period)) * 1e3)
                publish(bus, frames, number)
            _sleep_until(t0 + len(numbers) * period)
            cpu_end, wall_end = time.process_time(), time.perf_counter()
            time.sleep(0.5)  # let the last frames drain
            out, _ = observer.communicate("stop\n", timeout=60)
        finally:
            if observer.poll() is None:
                observer.kill()
                observer.wait()

    report = json.loads(out.strip().splitlines()[-1])
    if report["errors"]:
        raise RuntimeError(f"observers failed: {report['errors']}")
    measured = set(range(1 + warmup, 1 + warmup + n_frames))
    duration_s = n_frames / GOAL_HZ
    wire_ms: list[float] = []
    encoded_ms: list[float] = []
    rates: list[float] = []
    bytes_per_frame: list[float] = []
    split = delivered_total = 0
    for records in report["records"]:
        stats = _client_stats(records, published, measured)
        wire_ms += stats["wire_ms"]
        encoded_ms += stats["encoded_ms"]
        rates.append(len(stats["wire_ms"]) / duration_s)
        bytes_per_frame.append(stats["bytes_per_frame"])
        split += stats["split"]
        delivered_total += len(stats["wire_ms"])
    points = [len(c.points_mm) for c in frames.clouds]
    cpu_ms = (cpu_end - cpu_start) * 1e3
    return {
        "clients": n_clients,
        "frames_published": n_frames,
        "points_per_frame_median": int(np.median(points)),
        "server_cpu_ms_per_frame": round(cpu_ms / n_frames, 2),
        "server_cpu_share_of_one_core": round(cpu_ms / 1e3 / (wall_end - wall_start), 3),
        "server_idle_cpu_ms_per_s": round(idle_cpu_ms_per_s, 1),
        "bytes_per_frame_per_client": int(np.mean(bytes_per_frame)),
        "frame_to_wire_ms_median": _pct(wire_ms, 50),
        "frame_to_wire_ms_p90": _pct(wire_ms, 90),
        "frame_to_wire_ms_max": _pct(wire_ms, 100),
        "frame_to_encoded_ms_median": _pct(encoded_ms, 50),
        "frame_to_encoded_ms_p90": _pct(encoded_ms, 90),
        "min_client_hz": round(min(rates), 2),
        "median_client_hz": round(float(np.median(rates)), 2),
        "points_and_colours_in_separate_messages_share": round(split / max(1, delivered_total), 3),
        "observer_process_cpu_ms_per_frame": round(report["cpu_s"] * 1e3 / n_frames, 2),
        "publish_late_ms_p90": _pct(late_ms[warmup:], 90),
        "publish_late_ms_max": _pct(late_ms[warmup:], 100),
    }


def _client_stats(
    records: list[Record], published: dict[int, float], measured: set[int]
) -> dict[str, Any]:
    """One client's deliveries. A frame's points are the latest points received at or
    before its status text and after the previous frame's (viser sends a frame's
    messages in the order they were queued: points, colours, status)."""
    wire_ms: list[float] = []
    encoded_ms: list[float] = []
    segment_bytes: list[int] = []
    pending: tuple[float, float, bool] | None = None  # (received, stamp, colours with it)
    running_bytes = 0
    split = 0
    for received, nbytes, stamp, points, colors, status in records:
        running_bytes += nbytes
        if points:
            pending = (received, stamp, colors > 0)
        if status < 0:
            continue
        if status in measured:
            segment_bytes.append(running_bytes)
            if pending is not None:
                wire_ms.append((pending[0] - published[status]) * 1e3)
                encoded_ms.append((pending[1] - published[status]) * 1e3)
                split += not pending[2]
        running_bytes = 0
        pending = None
    return {
        "wire_ms": wire_ms,
        "encoded_ms": encoded_ms,
        "bytes_per_frame": float(np.mean(segment_bytes)) if segment_bytes else 0.0,
        "split": split,
    }


def breakdown(scene: Any, camera: Any, box: Any, n: int) -> list[dict[str, Any]]:
    """Per voxel size: points, bytes of one client's messages per frame, the bus
    callback's time and viser's per-client encoding time (median ms), with no client."""
    import msgspec.msgpack
    import zstandard
    from viser import _messages
    from viser.infra._infra import _append_aligned_buffers

    rows = []
    for voxel_mm in (1.0, 1.5, 2.0, 3.0):
        frames = make_frames(camera, box, n, voxel_mm)
        console, bus = start(scene, camera)
        try:
            publish(bus, frames, 0)
            status_uuid = console.nodes["gui/live"]._impl.uuid  # type: ignore[attr-defined]
            publish_ms, encode_ms, sizes = [], [], []
            zstd = zstandard.ZstdCompressor(level=1)
            for number in range(1, 1 + n):
                start_s = time.perf_counter()
                publish(bus, frames, number)
                publish_ms.append((time.perf_counter() - start_s) * 1e3)
                # the window of a whole frame (what a joining browser gets, and what
                # every browser got each frame before the tiles), as viser encodes it
                whole = frames.clouds[number % len(frames.clouds)]
                points = (whole.points_mm * np.float32(0.001)).astype(np.float16)
                window = [
                    _messages.SceneNodeUpdateMessage(CLOUD, {"points": points}),
                    _messages.SceneNodeUpdateMessage(CLOUD, {"colors": whole.colors.copy()}),
                    _messages.GuiUpdateMessage(
                        status_uuid, {"_markdown": f"frame {number}: 26,000 points"}
                    ),
                    _messages.SetPositionMessage("/stage/tool", (0.1, 0.1, 0.04)),
                ]
                start_s = time.perf_counter()
                buffers: list[memoryview] = []
                inner = msgspec.msgpack.encode(
                    {
                        "messages": tuple(m.as_serializable_dict(buffers) for m in window),
                        "timestampSec": time.perf_counter(),
                        "binaryBufferLengths": tuple(b.nbytes for b in buffers),
                    }
                )
                compressed = zstd.compress(inner)
                parts: list[bytes | memoryview] = [
                    len(inner).to_bytes(8, "little"),
                    len(compressed).to_bytes(8, "little"),
                    compressed,
                ]
                _append_aligned_buffers(parts, buffers, 16 + len(compressed))
                payload = b"".join(parts)
                encode_ms.append((time.perf_counter() - start_s) * 1e3)
                sizes.append(len(payload))
        finally:
            console.stop()
        rows.append(
            {
                "voxel_mm": voxel_mm,
                "points_median": int(np.median([len(c.points_mm) for c in frames.clouds])),
                "bytes_per_frame": int(np.median(sizes)),
                "publish_ms": round(float(np.median(publish_ms)), 3),
                "encode_ms_per_client": round(float(np.median(encode_ms)), 3),
                "cloud_making_ms": round(frames.render_ms, 2),
            }
        )
    return rows


def _window_s() -> float:
    """viser's batching window: after sending, a client's producer waits this long
    (s) for more messages unless ``server.flush()`` is called."""
    from viser.infra._async_message_buffer import AsyncMessageBuffer

    return float(AsyncMessageBuffer.__dataclass_fields__["window_duration_sec"].default)


def _sleep_until(when_perf_s: float) -> None:
    left = when_perf_s - time.perf_counter()
    if left > 0:
        time.sleep(left)


def _pct(values: Sequence[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


def run(quick: bool) -> dict[str, Any]:
    """The whole benchmark in this process (the observers in child processes)."""
    from hardware.sim.camera import SimCamera
    from hardware.sim.scene import load_scene

    distinct, n_frames, warmup, n_breakdown = (15, 45, 8, 5) if quick else (45, 150, 15, 15)
    scene = load_scene("concentric")
    camera = SimCamera(scene, seed=1)
    travel = scene.stage.travel_mm
    box = ((0.0, 0.0, -5.0), (travel[0], travel[1], travel[2]))
    frames = make_frames(camera, box, distinct, voxel_mm=1.5)
    phases = {
        f"clients_{n}": run_phase(scene, camera, frames, n, n_frames, warmup) for n in (1, 10)
    }
    meets = {
        name: bool(
            phase["min_client_hz"] >= 0.95 * GOAL_HZ
            and phase["frame_to_wire_ms_p90"] is not None
            and phase["frame_to_wire_ms_p90"] <= GOAL_DELAY_MS
        )
        for name, phase in phases.items()
    }
    return {
        "benchmark": "bench_console",
        "scene": "concentric",
        "voxel_mm": 1.5,
        "cloud_making_ms_median": round(frames.render_ms, 2),
        **phases,
        "viser_window_ms": round(_window_s() * 1e3, 2),
        "goal_hz": int(GOAL_HZ),
        "goal_delay_ms": int(GOAL_DELAY_MS),
        "meets_goal": meets,
        "breakdown": breakdown(scene, camera, box, n_breakdown),
        "quick": quick,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "viser": viser.__version__,
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames (3 s per phase)")
    parser.add_argument("--observe", nargs=2, metavar=("TARGET", "CLIENTS"), help=argparse.SUPPRESS)
    parser.add_argument("--cafile", help=argparse.SUPPRESS)
    parser.add_argument("--origin", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.observe:
        observe(args.observe[0], int(args.observe[1]), cafile=args.cafile, origin=args.origin)
        return
    # viser prints its banner and "Server stopped" on stdout even with verbose=False:
    # keep stdout for the one JSON line.
    with contextlib.redirect_stdout(sys.stderr):
        figures = run(args.quick)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
