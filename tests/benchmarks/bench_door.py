"""Sockets that never give a key against an admitted observer and a newcomer.

The console of ``bench_console.py`` (the concentric scene's live cloud published at
15 Hz) with an observer key, its door (``app/console/access/door.py``) at its defaults.
An admitted observer (a raw websocket client with the key remembered, in a child
process) counts the cloud frames it gets. Phases:

* ``baseline``: ``--seconds`` s with the observer alone: its frame rate (the anchor).
* ``attack``: a second child opens ``--sockets`` keyless sockets from 127.0.0.5, 32 at a
  time, each held until the console closes it (as a script would): the observer's rate
  over the same time, how many upgrades the door refused (503) and how many it took;
  half-way through, a newcomer with the key remembered connects from 127.0.0.6: the
  time from its connect to its replay of the scene (it is admitted).
* ``guessers``: 20 addresses each send 5 wrong operator tokens, then the operator's
  browser, from an address that sent none, gives the right one: whether it is the
  operator.

Goals (issue 41): the observer keeps ≥ 90 % of its baseline rate under the attack, the
newcomer is admitted within 2 s, the guessers cannot lock out the operator.
``meets_goal`` says which hold. Prints one JSON line.

    .venv/bin/python tests/benchmarks/bench_door.py [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

TESTS = Path(__file__).resolve().parents[1]
BENCHMARKS = Path(__file__).resolve().parent
for path in (TESTS, BENCHMARKS, TESTS.parent):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from bench_console import GOAL_HZ, make_frames, publish  # noqa: E402
from bench_network import STATUS  # noqa: E402
from viser_wire import ViserWireClient, WireFrame, WireMessage  # noqa: E402

REMEMBERED = "delineate-observer-key"
ATTACKER_IP = "127.0.0.5"
NEWCOMER_IP = "127.0.0.6"
AT_ONCE = 32


# -- the children ------------------------------------------------------------------------


def observe(port: int, key: str) -> None:
    """An admitted observer: print ``ready`` once admitted, then on each stdin line
    print how many cloud frames it has had so far."""
    count = [0]

    def on_frame(_frame: WireFrame, messages: list[WireMessage]) -> None:
        for message in messages:
            if message.type == "GuiUpdateMessage":
                for value in message.data.get("updates", {}).values():
                    if isinstance(value, str) and STATUS.match(value):
                        count[0] += 1

    client = ViserWireClient(
        port, decode="headers", keep_messages=False, on_frame=on_frame,
        local_storage={REMEMBERED: key}, source_ip="127.0.0.2",
    )  # fmt: skip
    client.wait_replay_done(120.0)
    print("ready", flush=True)
    for _line in sys.stdin:
        print(count[0], flush=True)
    client.close()


def attack(port: int, sockets: int) -> None:
    """Open ``sockets`` keyless sockets from ``ATTACKER_IP``, ``AT_ONCE`` at a time,
    each held until the console closes it; print the counts as JSON."""
    import websockets.exceptions

    refused = taken = failed = 0
    lock = threading.Lock()
    left = [sockets]
    held: list[ViserWireClient] = []

    def worker() -> None:
        nonlocal refused, taken, failed
        while True:
            with lock:
                if left[0] == 0:
                    return
                left[0] -= 1
            try:
                client = ViserWireClient(
                    port, decode="none", keep_messages=False, source_ip=ATTACKER_IP,
                    open_timeout_s=30.0,
                )  # fmt: skip
            except websockets.exceptions.InvalidStatus:
                with lock:
                    refused += 1
                continue
            except OSError:
                with lock:
                    failed += 1
                continue
            with lock:
                taken += 1
                held.append(client)

    threads = [threading.Thread(target=worker) for _ in range(AT_ONCE)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for client in held:
        client.close(timeout_s=0.5)
    print(json.dumps({"refused": refused, "taken": taken, "failed": failed}), flush=True)


# -- the console side --------------------------------------------------------------------


def _child(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, __file__, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )


def _frames_so_far(observer: subprocess.Popen[str]) -> int:
    assert observer.stdin is not None and observer.stdout is not None
    observer.stdin.write("count\n")
    observer.stdin.flush()
    return int(observer.stdout.readline())


def run(quick: bool, seconds: float, sockets: int) -> dict[str, Any]:
    from app.console.access.admission import AccessGate
    from app.console.access.keys import Keys, new_secret
    from app.console.access.roles import MAX_ATTEMPTS, Roles
    from app.console.server import show_live, start_console
    from app.recording.bus import EventBus
    from hardware.sim.camera import SimCamera, ToolShape
    from hardware.sim.scene import load_scene

    scene = load_scene("concentric")
    camera = SimCamera(scene, seed=1)
    travel = scene.stage.travel_mm
    box = ((0.0, 0.0, -5.0), (travel[0], travel[1], travel[2]))
    frames = make_frames(camera, box, 10 if quick else 30, voxel_mm=1.5)
    keys = Keys(observer_key=new_secret(), operator_token=new_secret())
    console = start_console(scene, port=0, admission=True)
    bus = EventBus()
    show_live(
        console, bus, camera.stage_from_camera, camera.intrinsics, tool_mesh=ToolShape().mesh()
    )
    gate = AccessGate(console.server, console.guard, keys)
    port = console.server.get_port()
    stop = threading.Event()

    def publisher() -> None:
        number, start_s = 0, time.perf_counter()
        while not stop.is_set():
            publish(bus, frames, number)
            number += 1
            time.sleep(max(0.0, start_s + number / GOAL_HZ - time.perf_counter()))

    thread = threading.Thread(target=publisher, daemon=True)
    thread.start()
    observer = _child("--observe", str(port), str(keys.observer_key))
    try:
        assert observer.stdout is not None
        if observer.stdout.readline().strip() != "ready":
            raise RuntimeError("the observer was not admitted")
        time.sleep(1.0)  # steady before measuring
        before = _frames_so_far(observer)
        t0 = time.perf_counter()
        time.sleep(seconds)
        baseline_hz = (_frames_so_far(observer) - before) / (time.perf_counter() - t0)

        attacker = _child("--attack", str(port), str(sockets))
        before, t0 = _frames_so_far(observer), time.perf_counter()
        time.sleep(min(seconds, 2.0))
        admitted_s: float | None = None
        newcomer_start = time.perf_counter()
        try:
            with ViserWireClient(
                port,
                decode="headers",
                keep_messages=False,
                local_storage={REMEMBERED: str(keys.observer_key)},
                source_ip=NEWCOMER_IP,
            ) as newcomer:
                newcomer.wait_replay_done(60.0)
                admitted_s = time.perf_counter() - newcomer_start
        except Exception as error:  # refused or timed out: the figure says so
            print(f"the newcomer was not admitted: {error}", file=sys.stderr)
        while attacker.poll() is None and time.perf_counter() - t0 < max(seconds, 60.0):
            time.sleep(0.1)
        attack_s = time.perf_counter() - t0
        during_hz = (_frames_so_far(observer) - before) / attack_s
        out, _ = attacker.communicate(timeout=120)
        counts = json.loads(out.strip().splitlines()[-1])
        door = console.guard.door
        refused_by_door = dict(door.refused)

        roles = Roles(keys.operator_token)  # the operator's login bookkeeping
        for k in range(20):
            for _ in range(MAX_ATTEMPTS):
                roles.login(1000 + k, "wrong-guess-xxxxxxxxxx", f"127.0.1.{k + 1}")
        operator_result = roles.login(1, keys.operator_token, "127.0.2.1")
    finally:
        stop.set()
        if observer.poll() is None:
            assert observer.stdin is not None
            observer.stdin.close()
            observer.wait(timeout=30)
        gate.close()
        console.stop()
    ratio = during_hz / baseline_hz if baseline_hz > 0 else 0.0
    return {
        "baseline_hz": round(baseline_hz, 2),
        "during_attack_hz": round(during_hz, 2),
        "rate_ratio": round(ratio, 3),
        "attack_s": round(attack_s, 1),
        "sockets": sockets,
        "attack": counts,
        "door_refused": refused_by_door,
        "newcomer_admitted_s": round(admitted_s, 2) if admitted_s is not None else None,
        "guessers": 20,
        "operator_after_guessers": operator_result,
        "meets_goal": {
            "observer_rate": ratio >= 0.9,
            "newcomer_admitted": admitted_s is not None and admitted_s <= 2.0,
            "operator_not_locked_out": operator_result == "operator",
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="200 sockets, 3 s phases")
    parser.add_argument("--seconds", type=float, default=None, help="baseline length, s")
    parser.add_argument("--sockets", type=int, default=None, help="keyless sockets to open")
    parser.add_argument("--observe", nargs=2, help=argparse.SUPPRESS)
    parser.add_argument("--attack", nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.observe:
        observe(int(args.observe[0]), args.observe[1])
        return
    if args.attack:
        attack(int(args.attack[0]), int(args.attack[1]))
        return
    seconds = args.seconds or (3.0 if args.quick else 10.0)
    sockets = args.sockets or (200 if args.quick else 2000)
    figures = {"benchmark": "bench_door", "quick": args.quick}
    with contextlib.redirect_stdout(sys.stderr):  # viser's banner: not the figures' line
        figures.update(run(args.quick, seconds, sockets))
    figures["machine"] = f"{platform.machine()} {os.cpu_count()} cores"
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
