"""Sockets before admission: capped per address and in all, closed when they never
register or never give a key, refused from another machine behind the proxy. Raw
websocket clients from several addresses of 127.0.0.0/8 stand in for browsers."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path

import pytest
import websockets.exceptions
from viser_wire import ViserWireClient

from app.bench.build import build_bench
from app.bench.config import SimBenchConfig
from app.console.access.admission import REMEMBERED_KEY
from app.console.access.door import PER_ADDRESS, Door
from app.console.access.keys import load_or_create_keys
from app.console.app import ConsoleApp, open_console
from hardware.sim.scene import load_scene
from tests.test_console_access import _wait

WAIT_S = 60.0


@dataclass
class Rig:
    app: ConsoleApp
    port: int
    door: Door


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    keys, _ = load_or_create_keys(tmp_path / "access.toml")
    bench = build_bench(SimBenchConfig(scene="materials"))
    app = open_console(
        bench, load_scene("materials"), tmp_path / "session", port=0, live_fps=2.0, keys=keys
    )
    try:
        yield Rig(app=app, port=app.console.server.get_port(), door=app.console.guard.door)
    finally:
        app.close()
        bench.close()


def _refused_status(port: int, source_ip: str) -> int | None:
    """The HTTP status an upgrade from ``source_ip`` is refused with (``None``: taken)."""
    try:
        client = ViserWireClient(port, source_ip=source_ip, open_timeout_s=30)
    except websockets.exceptions.InvalidStatus as refusal:
        return refusal.response.status_code
    client.close()
    return None


def test_one_address_waits_with_at_most_eight_sockets_and_an_observer_still_gets_in(
    rig: Rig, caplog
) -> None:
    key = rig.app.doors.keys.observer_key
    assert key is not None
    caplog.set_level(logging.WARNING, logger="app.console.access.door")
    waiting = [ViserWireClient(rig.port, source_ip="127.0.0.5") for _ in range(PER_ADDRESS)]
    try:
        _wait(lambda: rig.door.waiting() == PER_ADDRESS, "the eight to wait")
        assert _refused_status(rig.port, "127.0.0.5") == HTTPStatus.SERVICE_UNAVAILABLE
        assert any(
            "refused a socket from 127.0.0.5: 8 sockets from there already wait" in r.message
            for r in caplog.records
        )
        # another address, with the key its browser remembered, is admitted at once
        observer = ViserWireClient(
            rig.port, source_ip="127.0.0.6", local_storage={REMEMBERED_KEY: key}
        )
        with observer:
            observer.wait_replay_done(WAIT_S)
            assert not observer.closed.is_set()
            assert rig.door.waiting() == PER_ADDRESS  # admitted: not counted as waiting
        # one of the eight leaves: the address may open one more
        waiting.pop().close()
        _wait(lambda: rig.door.waiting() == PER_ADDRESS - 1, "the leaver to be forgotten")
        waiting.append(ViserWireClient(rig.port, source_ip="127.0.0.5"))
    finally:
        for client in waiting:
            client.close()


def test_when_every_place_is_taken_the_longest_waiting_socket_makes_room(rig: Rig) -> None:
    rig.door.total = 3
    first = ViserWireClient(rig.port, source_ip="127.0.0.7")
    others = [ViserWireClient(rig.port, source_ip=f"127.0.0.{k}") for k in (8, 9)]
    try:
        _wait(lambda: rig.door.waiting() == 3, "three waiting")
        newcomer = ViserWireClient(rig.port, source_ip="127.0.0.10")
        others.append(newcomer)
        _wait(first.closed.is_set, "the longest-waiting socket to be closed")
        assert not any(c.closed.is_set() for c in others)
        assert rig.door.refused.get("3 sockets wait for a key") == 1
    finally:
        first.close()
        for client in others:
            client.close()


def test_a_socket_that_never_registers_or_never_gives_a_key_is_closed(rig: Rig) -> None:
    key = rig.app.doors.keys.observer_key
    rig.door.silent_s, rig.door.deadline_s = 0.5, 2.0
    silent = ViserWireClient(rig.port, send_initial_camera=False)
    keyless = ViserWireClient(rig.port)
    admitted = ViserWireClient(rig.port, local_storage={REMEMBERED_KEY: str(key)})
    try:
        _wait(silent.closed.is_set, "the silent socket to be closed", 30)
        admitted.wait_replay_done(WAIT_S)
        _wait(keyless.closed.is_set, "the keyless socket to be closed", 30)
        assert not admitted.closed.is_set()  # an admitted socket has no deadline
        assert rig.door.refused["not registered within 0.5 s"] == 1
        assert rig.door.refused["not admitted within 2 s"] == 1
    finally:
        for client in (silent, keyless, admitted):
            client.close()


def test_behind_the_proxy_only_the_proxys_upgrades_are_taken() -> None:
    """With ``--public-url`` the console is reached through its https proxy on
    loopback: a plain ws:// upgrade from another address (the key in clear) gets 403,
    and so does one from loopback without the proxy key (another local process); the
    proxy's own go on. The guard's rule and websockets' own responses
    (``ServerProtocol.reject``, what ``respond`` does) are the real ones."""
    from websockets.datastructures import Headers
    from websockets.http11 import Request
    from websockets.server import ServerProtocol

    from app.console.access.guard import ConsoleGuard
    from app.console.access.keys import PROXY_HEADER

    class Guard:
        admission = False  # a taken upgrade then returns before it needs a loop
        forwarded_for = True
        proxy_key = "k" * 22
        is_proxy = ConsoleGuard.is_proxy
        address_from = ConsoleGuard.address_from

    class Connection:
        def __init__(self, peer: str) -> None:
            self.remote_address = (peer, 40000)
            self.protocol = ServerProtocol()

        def respond(self, status, text):
            return self.protocol.reject(status, text)

    door = Door(Guard(), proxy_only=True)  # type: ignore[arg-type]
    plain = Request("/", Headers({"Upgrade": "websocket"}))
    proxied = Request("/", Headers({"Upgrade": "websocket", PROXY_HEADER: "k" * 22}))
    wrong = Request("/", Headers({"Upgrade": "websocket", PROXY_HEADER: "j" * 22}))
    for peer, request in [
        ("192.0.2.7", proxied),  # another machine, even with the key
        ("2001:db8::7", plain),
        ("127.0.0.1", plain),  # a local process without the key
        ("::1", wrong),
    ]:
        response = door.check_upgrade(Connection(peer), request)
        assert response.status_code == HTTPStatus.FORBIDDEN, peer
        assert response.headers["Retry-After"] and b"https address only" in response.body
    for peer in ("127.0.0.1", "::1", "::ffff:127.0.0.1"):
        assert door.check_upgrade(Connection(peer), proxied) is None
    assert door.refused == {"not through the proxy": 4}
    assert door.waiting() == 0


def test_the_proxy_key_lives_in_the_access_file_and_outlives_a_rotation(tmp_path: Path) -> None:
    from app.console.access.keys import keys_with_proxy_key, read_keys, rotate_keys

    path = tmp_path / "access.toml"
    made = keys_with_proxy_key(path)
    assert made.proxy_key is not None and len(made.proxy_key) >= 16
    assert keys_with_proxy_key(path) == made  # kept, not replaced, on a second proxy run
    rotated = rotate_keys(path)
    assert rotated.proxy_key == made.proxy_key != None  # noqa: E711
    assert rotated.observer_key != made.observer_key
    assert read_keys(path) == rotated
    assert path.stat().st_mode & 0o077 == 0
