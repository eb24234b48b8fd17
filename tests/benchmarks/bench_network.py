"""The live cloud to observers on real links: bytes, a 10 Mbit/s observer beside the
operator, 50 observers, and a stalled one.

Set-up as ``bench_console.py``: the concentric scene on the evidence-noise camera with
the tool moving through the picture, frames made beforehand and published on the
console's bus at 15 Hz; the clients are raw websocket clients in a child process
(``tests/viser_wire.py``, headers decoded); shaped links are ``tests/shaped_link.py``
proxies in that process (a token bucket read in 4 kB chunks with 32 kB socket buffers,
plus a one-way delay). A client has frame N when its **Your view** text says
``cloud frame N`` (it comes in the same websocket message as the frame's tiles); the
frame's age is that moment minus the frame's publication (both ``CLOCK_MONOTONIC``).

Phases and figures:

* ``static``: one observer, the tool moving over the still scene.
  ``bytes_per_s_per_observer`` against the anchor ``whole_cloud_bytes_per_s`` (every
  frame whole, as the stream sent before: the points as float16 and their colours at
  15 Hz). ``within_voxel_share``: of the points the observer shows (every tile as
  last sent), the share within one voxel (1.5 mm) of a point of the newest frame, among
  those whose 1.5 mm column the newest frame sees (the tool's moving shadow hides some
  of the table from the camera); ``within_voxel_share_raw`` is the same for the
  previous frame shown whole (the noise's own figure).
* ``shaped``: the operator (unshaped) and one observer behind a 10 Mbit/s link with
  10 ms one-way delay, for ``--shaped-s`` s (300 by default: a scan). Each client's
  frame rate, age median/p90, the observer's age p90 over the first and the last
  fifth (it must not grow), the operator's frame→wire p90, and the server's RSS at the
  start and end (MB).
* ``observers_50``: 50 loopback observers: the slowest's and the median's rate, the
  server's CPU per frame.
* ``stalled``: three observers and one behind a link that stops reading for
  ``--stalled-s`` s: the others' slowest rate, the server's RSS growth, and how long
  the stalled one takes to have the newest frame once it reads again.

Goals (issue 23): ``static`` ≤ 350 kB/s (a tenth of 3.5 MB/s); the shaped observer's
age p90 ≤ 300 ms and not growing; the operator ≥ 14.5 Hz with frame→wire p90 ≤ 66 ms;
RSS within 100 MB of its start; 50 observers ≥ 14.5 Hz each; the stalled one changes
nobody's rate. ``meets_goal`` says which hold. Prints one JSON line.

    .venv/bin/python tests/benchmarks/bench_network.py [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import viser

TESTS = Path(__file__).resolve().parents[1]
BENCHMARKS = Path(__file__).resolve().parent
for path in (TESTS, BENCHMARKS, TESTS.parent):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from bench_console import GOAL_HZ, make_frames, publish, start  # noqa: E402
from shaped_link import ShapedLink  # noqa: E402
from viser_wire import ViserWireClient, WireFrame, WireMessage  # noqa: E402

STATUS = re.compile(r"^cloud frame (\d+) ")
TEN_MBIT = 10e6 / 8


# -- the clients (a child process) -------------------------------------------------------


def observe(port: int, specs: list[str]) -> None:
    """Connect one client per spec (``direct``, ``shaped:RATE:DELAY`` in bytes/s and s,
    or ``stalled``); print ``ready``; on ``pause`` pause the stalled links, on ``resume``
    resume them; on ``stop`` print each client's (receive time, frame number, bytes)
    records as JSON."""
    records: list[list[tuple[float, int, int]]] = [[] for _ in specs]
    links: list[ShapedLink] = []
    stalled: list[ShapedLink] = []

    def recorder(index: int) -> Any:
        def on_frame(frame: WireFrame, messages: list[WireMessage]) -> None:
            number = -1
            for message in messages:
                if message.type == "GuiUpdateMessage":
                    for value in message.data.get("updates", {}).values():
                        match = STATUS.match(value) if isinstance(value, str) else None
                        if match:
                            number = int(match.group(1))
            records[index].append((frame.received_perf_s, number, frame.nbytes))

        return on_frame

    clients: list[ViserWireClient] = []
    stalled_at: list[int] = []
    for index, spec in enumerate(specs):
        target = port
        if spec.startswith("shaped:"):
            _, rate, delay = spec.split(":")
            link = ShapedLink(port, rate_bytes_per_s=float(rate), delay_s=float(delay))
            links.append(link)
            target = link.port
        elif spec == "stalled":
            link = ShapedLink(port)
            links.append(link)
            stalled.append(link)
            stalled_at.append(index)
            target = link.port
        clients.append(
            ViserWireClient(target, decode="headers", keep_messages=False, on_frame=recorder(index))
        )
    for client in clients:
        client.wait_replay_done(timeout_s=120.0)
    stopping = threading.Event()
    reconnected: list[float] = []

    def reconnect_when_cut(index: int, link: ShapedLink) -> None:
        """As a browser does: a socket the console cut is opened again."""
        clients[index].closed.wait()
        if stopping.is_set():
            return
        reconnected.append(time.perf_counter())
        clients[index] = ViserWireClient(
            link.port, decode="headers", keep_messages=False, on_frame=recorder(index)
        )

    watchers = [
        threading.Thread(target=reconnect_when_cut, args=(i, link), daemon=True)
        for i, link in zip(stalled_at, stalled, strict=True)
    ]
    for watcher in watchers:
        watcher.start()
    print("ready", flush=True)
    cpu_start = time.process_time()
    for line in sys.stdin:
        command = line.strip()
        if command == "pause":
            for link in stalled:
                link.pause()
        elif command == "resume":
            for link in stalled:
                link.resume()
        elif command == "stop":
            break
        print("ok", flush=True)
    stopping.set()
    cpu_s = time.process_time() - cpu_start
    for client in clients:
        client.close()
    for link in links:
        link.close()
    print(json.dumps({"records": records, "reconnected": reconnected, "cpu_s": cpu_s}), flush=True)


# -- the server side ---------------------------------------------------------------------


class Observers:
    """The child process of clients (``observe``)."""

    def __init__(self, port: int, specs: list[str]) -> None:
        self.process = subprocess.Popen(
            [sys.executable, __file__, "--observe", str(port), *specs],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self._expect("ready")

    def _expect(self, word: str) -> None:
        assert self.process.stdout is not None
        line = self.process.stdout.readline().strip()
        if line != word:
            raise RuntimeError(f"the observers said {line!r}, not {word!r}")

    def command(self, word: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(word + "\n")
        self.process.stdin.flush()
        self._expect("ok")

    def stop(self) -> list[list[tuple[float, int, int]]]:
        """Each client's records (and ``reconnected``: when cut sockets reconnected)."""
        assert self.process.stdin is not None and self.process.stdout is not None
        self.process.stdin.write("stop\n")
        self.process.stdin.flush()
        out = self.process.stdout.read()
        self.process.wait(timeout=30)
        result = json.loads(out.strip().splitlines()[-1])
        self.reconnected: list[float] = result["reconnected"]
        self.cpu_s: float = result["cpu_s"]
        return result["records"]


def _rss_mb() -> float:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


TAIL_FRAMES = 8
"""Frames published after a measured window and not counted: the window's last frames
are then measured as its others, with traffic after them (not cut off by the stop)."""


def _stream(bus: Any, frames: Any, n: int, first: int = 0, tail: int = 0) -> dict[int, float]:
    """Publish frames ``first`` .. ``first + n + tail - 1`` at 15 Hz; the publication
    times of the first ``n``."""
    published: dict[int, float] = {}
    start_s = time.perf_counter()
    for k in range(n + tail):
        number = first + k
        when = start_s + k / GOAL_HZ
        while (left := when - time.perf_counter()) > 0:
            time.sleep(left)
        if k < n:
            published[number] = time.perf_counter()
        publish(bus, frames, number)
    return published


def _client_figures(
    records: list[tuple[float, int, int]], published: dict[int, float]
) -> dict[str, Any]:
    """Rate, ages and bytes of one client over the published frames."""
    first = min(published)
    seen = [(t, n) for t, n, _ in records if n in published]
    ages = [(t - published[n]) * 1e3 for t, n in seen]
    span = max(published.values()) - published[first] + 1.0 / GOAL_HZ
    window = [b for t, _, b in records if published[first] <= t <= max(published.values())]
    figures: dict[str, Any] = {
        # the share of the frames it was given, at the feed's 15 Hz (a publisher that
        # fell behind and caught up does not inflate it)
        "hz": round(len({n for _, n in seen}) / len(published) * GOAL_HZ, 2),
        "age_ms_median": _pct(ages, 50),
        "age_ms_p90": _pct(ages, 90),
        "bytes_per_s": int(sum(window) / span),
    }
    if len(ages) >= 10:
        fifth = max(1, len(ages) // 5)
        figures["age_ms_p90_first_fifth"] = _pct(ages[:fifth], 90)
        figures["age_ms_p90_last_fifth"] = _pct(ages[-fifth:], 90)
    return figures


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 1) if values else None


def static_phase(scene: Any, camera: Any, frames: Any, n: int) -> dict[str, Any]:
    from scipy.spatial import cKDTree

    console, bus = start(scene, camera)
    try:
        observers = Observers(console.server.get_port(), ["direct"])
        published = _stream(bus, frames, n, tail=TAIL_FRAMES)
        records = observers.stop()
        stream = console.cloud
        assert stream is not None
        shown = np.concatenate(
            [t.points_mm for i in range(stream.tiles.n_tiles) if (t := stream.tiles.tile(i))]
        )
    finally:
        console.stop()
    last = n + TAIL_FRAMES - 1
    newest = frames.clouds[last % len(frames.clouds)].points_mm
    previous = frames.clouds[(last - 1) % len(frames.clouds)].points_mm
    columns = {tuple(c) for c in np.floor(newest[:, :2] / 1.5).astype(np.int64)}

    def share(points: np.ndarray) -> float:
        seen = np.array(
            [tuple(c) in columns for c in np.floor(points[:, :2] / 1.5).astype(np.int64)]
        )
        distance, _ = cKDTree(newest).query(points[seen])
        return round(float(np.mean(distance <= 1.5)), 4)

    whole = float(np.median([len(c.points_mm) for c in frames.clouds])) * 9 * GOAL_HZ
    steady = {k: v for k, v in published.items() if k >= 15}  # after the first second
    figures = _client_figures(records[0], steady)
    return {
        "bytes_per_s_per_observer": figures["bytes_per_s"],
        "whole_cloud_bytes_per_s": int(whole),
        "share_of_whole": round(figures["bytes_per_s"] / whole, 4),
        "observer_hz": figures["hz"],
        "within_voxel_share": share(shown),
        "within_voxel_share_raw": share(previous),
        "frames": n,
    }


def shaped_phase(scene: Any, camera: Any, frames: Any, seconds: float) -> dict[str, Any]:
    console, bus = start(scene, camera)
    try:
        observers = Observers(console.server.get_port(), ["direct", f"shaped:{TEN_MBIT}:0.010"])
        rss_start = _rss_mb()
        published = _stream(bus, frames, int(seconds * GOAL_HZ), tail=TAIL_FRAMES)
        rss_end = _rss_mb()
        records = observers.stop()
    finally:
        console.stop()
    operator, observer = (_client_figures(r, published) for r in records)
    return {
        "seconds": seconds,
        "link_bytes_per_s": int(TEN_MBIT),
        "operator": operator,
        "observer_10mbit": observer,
        "rss_mb_start": round(rss_start, 1),
        "rss_mb_end": round(rss_end, 1),
        "rss_peak_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6, 1),
    }


def many_phase(scene: Any, camera: Any, frames: Any, n_clients: int, n: int) -> dict[str, Any]:
    """``n_clients`` loopback observers: 3 s of warm-up (each gets its whole cloud),
    then ``n`` measured frames."""
    console, bus = start(scene, camera)
    try:
        observers = Observers(console.server.get_port(), ["direct"] * n_clients)
        warmup = int(3 * GOAL_HZ)
        _stream(bus, frames, warmup)
        cpu_start = time.process_time()
        published = _stream(bus, frames, n, first=warmup, tail=TAIL_FRAMES)
        cpu = time.process_time() - cpu_start
        records = observers.stop()
    finally:
        console.stop()
    figures = [_client_figures(r, published) for r in records]
    rates = sorted(f["hz"] for f in figures)
    ages = [f["age_ms_p90"] for f in figures if f["age_ms_p90"] is not None]
    return {
        "observers": n_clients,
        "min_client_hz": rates[0],
        "median_client_hz": rates[len(rates) // 2],
        "age_ms_p90_worst": max(ages) if ages else None,
        "server_cpu_ms_per_frame": round(cpu / (n + TAIL_FRAMES) * 1e3, 2),
        "observer_process_cpu_ms_per_frame": round(
            observers.cpu_s / (warmup + n + TAIL_FRAMES) * 1e3, 2
        ),
    }


def stalled_phase(scene: Any, camera: Any, frames: Any, seconds: float) -> dict[str, Any]:
    console, bus = start(scene, camera)
    try:
        observers = Observers(console.server.get_port(), ["direct"] * 3 + ["stalled"])
        _stream(bus, frames, 15)
        observers.command("pause")
        rss_start = _rss_mb()
        n = int(seconds * GOAL_HZ)
        published = _stream(bus, frames, n, first=15)
        rss_end = _rss_mb()
        observers.command("resume")
        resumed = time.perf_counter()
        more = _stream(bus, frames, 45, first=15 + n)
        records = observers.stop()
    finally:
        console.stop()
    others = [_client_figures(r, published)["hz"] for r in records[:3]]
    stalled = records[3]
    newest_after = [(t, k) for t, k, _ in stalled if k in more]
    caught = next((t - more[k] for t, k in newest_after if t >= resumed), None)
    catch_up = next((t - resumed for t, k in newest_after if t >= resumed), None)
    return {
        "seconds": seconds,
        "others_min_hz": round(min(others), 2),
        "rss_mb_start": round(rss_start, 1),
        "rss_mb_end": round(rss_end, 1),
        "stalled_frames_while_stalled": len({k for _, k, _ in stalled if k in published}),
        "catch_up_s": None if catch_up is None else round(catch_up, 2),
        "age_ms_at_catch_up": None if caught is None else round(caught * 1e3, 1),
        "reconnected": bool(observers.reconnected),
    }


def run(quick: bool, shaped_s: float, stalled_s: float) -> dict[str, Any]:
    from hardware.sim.camera import SimCamera
    from hardware.sim.scene import load_scene

    scene = load_scene("concentric")
    camera = SimCamera(scene, seed=1)
    travel = scene.stage.travel_mm
    box = ((0.0, 0.0, -5.0), (travel[0], travel[1], travel[2]))
    frames = make_frames(camera, box, 15 if quick else 45, voxel_mm=1.5)
    static = static_phase(scene, camera, frames, 60 if quick else 300)
    shaped = shaped_phase(scene, camera, frames, shaped_s)
    many = many_phase(scene, camera, frames, 10 if quick else 50, 60 if quick else 300)
    stalled = stalled_phase(scene, camera, frames, stalled_s)
    operator, observer = shaped["operator"], shaped["observer_10mbit"]
    first, last = observer.get("age_ms_p90_first_fifth"), observer.get("age_ms_p90_last_fifth")
    meets = {
        "static_bytes": static["bytes_per_s_per_observer"] <= 350_000,
        "shaped_age": observer["age_ms_p90"] is not None and observer["age_ms_p90"] <= 300,
        "shaped_age_steady": first is not None
        and last is not None
        and last <= max(1.5 * first, first + 50),
        "operator_rate": operator["hz"] >= 0.95 * GOAL_HZ
        and operator["age_ms_p90"] is not None
        and operator["age_ms_p90"] <= 66,
        "rss": shaped["rss_mb_end"] - shaped["rss_mb_start"] <= 100,
        "many_observers": many["min_client_hz"] >= 0.95 * GOAL_HZ,
        "stalled_harmless": stalled["others_min_hz"] >= 0.95 * GOAL_HZ
        and stalled["rss_mb_end"] - stalled["rss_mb_start"] <= 100
        and stalled["catch_up_s"] is not None,
    }
    return {
        "benchmark": "bench_network",
        "scene": "concentric",
        "static": static,
        "shaped": shaped,
        "observers_many": many,
        "stalled": stalled,
        "meets_goal": meets,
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
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="short phases, 10 observers")
    parser.add_argument("--shaped-s", type=float, default=None, help="the shaped phase, s")
    parser.add_argument("--stalled-s", type=float, default=None, help="the stall, s")
    parser.add_argument("--observe", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.observe:
        observe(int(args.observe[0]), args.observe[1:])
        return
    shaped_s = args.shaped_s if args.shaped_s is not None else (8.0 if args.quick else 300.0)
    stalled_s = args.stalled_s if args.stalled_s is not None else (4.0 if args.quick else 300.0)
    # viser prints its banner on stdout: keep stdout for the one JSON line
    with contextlib.redirect_stdout(sys.stderr):
        figures = run(args.quick, shaped_s, stalled_s)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
