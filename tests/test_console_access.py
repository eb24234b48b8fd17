"""Who gets anything of the scan: the observer key at the door, the console's own
origin only, rotation that revokes, and no secret in a log. Raw websocket clients
(``viser_wire.py``) stand in for browsers, so what each was sent can be counted."""

from __future__ import annotations

import logging
import os
import re
import stat
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import websockets.exceptions
from viser_wire import ViserWireClient

from analysis.planning import raster
from app.bench.build import build_bench
from app.bench.config import SimBenchConfig
from app.console.access.admission import REMEMBERED_KEY
from app.console.access.keys import (
    AccessError,
    Keys,
    KeyWatcher,
    allowed_origins,
    load_or_create_keys,
    origin_of,
    read_keys,
    rotate_keys,
)
from app.console.access.roles import MAX_ATTEMPTS, PASS_KEY
from app.console.app import ConsoleApp, open_console
from hardware.interfaces import ProbeSettings
from hardware.sim.scene import load_scene

WAIT_S = 60.0
SCAN_TYPES = ("Scene", "ReplayDone", "SetGuiPanelLabel", "ThemeConfiguration")
"""Message type prefixes that carry the scan or the console's shared state."""


@dataclass
class Rig:
    app: ConsoleApp
    port: int
    access_file: Path


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    access_file = tmp_path / "config" / "access.toml"
    keys, made = load_or_create_keys(access_file)
    assert made
    bench = build_bench(SimBenchConfig(scene="materials"))
    bench.stage_from_camera = bench.camera.stage_from_camera  # type: ignore[union-attr]
    app = open_console(
        bench,
        load_scene("materials"),
        tmp_path / "session",
        port=0,
        live_fps=5.0,
        keys=keys,
        access_file=access_file,
    )
    try:
        yield Rig(app=app, port=app.console.server.get_port(), access_file=access_file)
    finally:
        app.close()
        bench.close()


def _wait(condition, what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _door(client: ViserWireClient) -> tuple[str, str]:
    """The key field and Enter button of ``client``'s key panel, once it has them."""
    _wait(lambda: "Key" in _labels(client) and "Enter" in _labels(client), "the key panel")
    return client.gui_id("Key"), client.gui_id("Enter")


def _labels(client: ViserWireClient) -> set[str]:
    with client._lock:
        known = list(client.entities.get("gui", {}).values())
    return {str(m.data.get("props", {}).get("label")) for m in known}


def _enter(client: ViserWireClient, attempt: str) -> None:
    field, button = _door(client)
    client.send_gui_update(field, {"value": attempt})
    client.click_button(button)


def _clouds(client: ViserWireClient) -> int:
    """Live frames the client was told of (the Live status is updated for each one;
    the cloud itself is sent only when it changed)."""
    if "/stage/cloud" not in client.scene_names:
        return 0
    status = re.compile(r"frame \d+: [\d,]+ points")
    return sum(
        1 for m in client.messages if m.type == "GuiUpdateMessage" and status.search(str(m.data))
    )


def _scan_messages(client: ViserWireClient) -> list[str]:
    return [m.type for m in client.messages if m.type.startswith(SCAN_TYPES)]


def _notifications(client: ViserWireClient) -> list[str]:
    return [
        f"{m.data.get('props', {}).get('title')}: {m.data.get('props', {}).get('body')}"
        for m in client.messages
        if m.type == "NotificationShowMessage"
    ]


def test_a_browser_without_the_key_gets_its_key_panel_and_nothing_of_the_scan(rig: Rig) -> None:
    keys = rig.app.doors.keys
    assert keys.observer_key is not None
    watcher = ViserWireClient(rig.port, local_storage={REMEMBERED_KEY: keys.observer_key})
    stranger = ViserWireClient(rig.port)
    with watcher, stranger:
        watcher.wait_replay_done(WAIT_S)
        _door(stranger)
        centre = rig.app.worker.motion.scene.sample("tpu").center_xy_mm  # type: ignore[attr-defined]
        plan = raster(centre, n=1, m=2, step_mm=2.0)
        job = rig.app.controller.run_scan(plan, ProbeSettings())  # probes while both watch
        _wait(lambda: rig.app.state.jobs[job].state == "completed", "the probes", 120.0)
        _wait(lambda: _clouds(watcher) >= 3, "the live cloud at the admitted browser")
        assert len(rig.app.state.probes) == 2
        for attempt in ("not-the-key", keys.observer_key[:-1] + "x"):
            _enter(stranger, attempt)
        _wait(lambda: rig.app.doors.limiter.failures("127.0.0.1") >= 2, "the wrong keys to count")

        assert _clouds(watcher) >= 3 and "/stage/samples/pla15" in " ".join(watcher.scene_names)
        # the stranger: its own key panel, the console asking what key it remembers,
        # and nothing else: no scene, no replay, no shared GUI, no notifications
        assert not stranger.replay_done.is_set()
        assert stranger.scene_names == set()
        assert _scan_messages(stranger) == []
        assert _labels(stranger) <= {"Access", "Key", "Enter", "None"}
        assert {m.type for m in stranger.messages} <= {
            "GuiFolderMessage",
            "GuiMarkdownMessage",
            "GuiTextMessage",
            "GuiButtonMessage",
            "GuiHtmlMessage",
            "GuiUpdateMessage",
            "LocalStorageGetItemRequestMessage",
            "NotificationShowMessage",
        }
        htmls = [m.data["props"]["content"] for m in stranger.messages_of("GuiHtmlMessage")]
        assert htmls and all(h.startswith("<style>") and "text-security" in h for h in htmls)
        _wait(lambda: len(_notifications(stranger)) == 2, "the two refusals")
        assert all(n.startswith("Not admitted: wrong key") for n in _notifications(stranger))
        assert stranger.bytes_received < 4096
        assert len(rig.app.doors.clients()) == 1  # the watcher only


def test_the_right_key_admits_and_the_browser_remembers_it(rig: Rig) -> None:
    key = rig.app.doors.keys.observer_key
    assert key is not None
    with ViserWireClient(rig.port) as first:
        _enter(first, key)
        first.wait_replay_done(WAIT_S)
        _wait(lambda: _clouds(first) >= 1, "the live cloud")
        _wait(lambda: REMEMBERED_KEY in first.local_storage, "the browser to remember the key")
        assert first.local_storage == {REMEMBERED_KEY: key}
        remembered = dict(first.local_storage)
    # a reload: the same browser's storage, no typing
    with ViserWireClient(rig.port, local_storage=remembered) as again:
        again.wait_replay_done(WAIT_S)
        _wait(lambda: _clouds(again) >= 1, "the live cloud after a reload")
        _wait(lambda: "Access" not in _labels(again), "the key panel to go")  # (its folder)


def test_the_operator_token_at_the_door_admits_and_makes_the_operator(rig: Rig) -> None:
    with ViserWireClient(rig.port) as client:
        _enter(client, rig.app.token)
        client.wait_replay_done(WAIT_S)
        _wait(lambda: "E-STOP" in _labels(client), "the operator's E-STOP")
        assert rig.app.gate.roles.operator is not None
        # the token is not what the browser remembers: the observer key is, and the
        # operator's pass (random, not the token) so that a reload keeps the operator
        _wait(lambda: PASS_KEY in client.local_storage, "the browser to keep the pass")
        kept = dict(client.local_storage)
        assert kept.pop(REMEMBERED_KEY) == rig.app.doors.keys.observer_key
        assert set(kept) == {PASS_KEY} and rig.app.token not in kept[PASS_KEY]
        assert len(kept[PASS_KEY]) >= 43


@pytest.mark.parametrize(
    "origin", ["https://attacker.example", "null", "http://127.0.0.1:1", "http://localhost.evil"]
)
def test_a_socket_from_a_foreign_origin_gets_nothing_even_with_the_key(
    rig: Rig, origin: str, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="app.console.access.guard")
    key = rig.app.doors.keys.observer_key
    assert key is not None
    before = rig.app.console.guard.refused_origins
    client = ViserWireClient(rig.port, origin=origin, local_storage={REMEMBERED_KEY: key})
    with client:
        assert client.closed.wait(WAIT_S)
    assert client.close_code == 1008
    assert client.frames == [] and client.bytes_received == 0
    assert rig.app.console.guard.refused_origins == before + 1
    assert any("is not this console's" in r.getMessage() for r in caplog.records)


def test_a_socket_with_two_origins_gets_nothing(rig: Rig) -> None:
    own = f"http://127.0.0.1:{rig.port}"
    headers = [("Origin", own), ("Origin", "https://attacker.example")]
    # refused at the handshake already (the guard would close it too)
    with pytest.raises(websockets.exceptions.InvalidStatus, match="400"):
        ViserWireClient(rig.port, headers=headers)


def test_a_key_checked_before_a_rotation_does_not_let_its_browser_in_after_it(rig: Rig) -> None:
    """The door checks a key, the keys change, then the door would admit: it must not
    (the rotation's cut list was taken before this browser was in)."""
    doors = rig.app.doors
    old = doors.keys
    assert old.observer_key is not None
    with ViserWireClient(rig.port) as late:
        _door(late)
        (client,) = [c for i, c in rig.app.console.server.get_clients().items()]
        refusal, keys, generation = doors._check("127.0.0.1", old.observer_key)
        assert refusal == "" and keys == old
        doors.set_keys(rotate_keys(rig.access_file))
        assert not doors._admit(client, keys=old, generation=generation, remember=True)
        assert not late.replay_done.is_set() and REMEMBERED_KEY not in late.local_storage
        assert client.client_id not in doors.clients()


@pytest.mark.parametrize("name", ["127.0.0.1", "localhost", "[::1]", None])
def test_the_consoles_own_origins_and_scripts_without_one_are_served(
    rig: Rig, name: str | None
) -> None:
    origin = None if name is None else f"http://{name}:{rig.port}"
    key = rig.app.doors.keys.observer_key
    assert key is not None
    with ViserWireClient(rig.port, origin=origin, local_storage={REMEMBERED_KEY: key}) as client:
        client.wait_replay_done(WAIT_S)
        assert not client.closed.is_set()


def test_rotating_the_keys_cuts_every_browser_and_the_old_ones_stop_working(rig: Rig) -> None:
    old = rig.app.doors.keys
    assert old.observer_key is not None
    with ViserWireClient(rig.port) as operator, ViserWireClient(rig.port) as observer:
        _enter(operator, old.operator_token)
        _enter(observer, old.observer_key)
        operator.wait_replay_done(WAIT_S)
        observer.wait_replay_done(WAIT_S)
        _wait(lambda: rig.app.gate.roles.operator is not None, "the operator")
        # the key reaches the browser's storage on its own socket, after the replay began
        _wait(lambda: REMEMBERED_KEY in observer.local_storage, "the observer to remember")
        remembered = dict(observer.local_storage)

        new = rotate_keys(rig.access_file)
        assert operator.closed.wait(WAIT_S) and observer.closed.wait(WAIT_S)
    _wait(lambda: rig.app.doors.keys == new, "the console to take the new keys")
    _wait(lambda: rig.app.gate.roles.operator is None, "the operator to be gone")

    # the browser comes back with what it remembered: the key panel, and its stale key
    # is removed from its storage
    with ViserWireClient(rig.port, local_storage=remembered) as back:
        _door(back)
        _wait(lambda: REMEMBERED_KEY not in back.local_storage, "the stale key to be forgotten")
        assert not back.replay_done.is_set()
        # the stale key counted as a wrong one; the old token admits nothing either
        _wait(lambda: rig.app.doors.limiter.failures("127.0.0.1") >= 1, "the stale key's refusal")
        _enter(back, old.operator_token)
        _wait(lambda: rig.app.doors.limiter.failures("127.0.0.1") >= 2, "the old token's refusal")
        assert not back.replay_done.is_set()
        assert new.observer_key is not None
        _enter(back, new.observer_key)
        back.wait_replay_done(WAIT_S)


def test_wrong_keys_lock_the_address_and_no_secret_is_ever_logged(
    rig: Rig, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    keys = rig.app.doors.keys
    assert keys.observer_key is not None
    with ViserWireClient(rig.port) as guesser:
        for k in range(MAX_ATTEMPTS):
            _enter(guesser, f"guess-{k:02d}-xxxxxxxxxxxxxx")
        _wait(lambda: rig.app.doors.limiter.wait_s("127.0.0.1")[0] > 0, "the lock")
        _enter(guesser, keys.observer_key)  # the right key while locked: refused
        _wait(
            lambda: any("too many wrong keys" in n for n in _notifications(guesser)),
            "the lock to be told",
        )
        assert not guesser.replay_done.is_set()
    with ViserWireClient(rig.port, source_ip="127.0.0.2") as other:  # another address
        _enter(other, rig.app.token)
        other.wait_replay_done(WAIT_S)
        _wait(lambda: "E-STOP" in _labels(other), "the operator")
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "wrong observer key from 127.0.0.1" in text
    for secret in (keys.observer_key, keys.operator_token, "guess-0"):
        assert secret not in text


def test_a_proxys_x_real_ip_is_believed_only_behind_a_public_url(tmp_path: Path) -> None:
    keys = Keys(observer_key=None, operator_token="t" * 22)
    bench = build_bench(SimBenchConfig(scene="materials"))
    for public_url, expected in (("https://lab-pc.example:8443", "203.0.113.9"), (None, None)):
        app = open_console(
            bench,
            None,
            tmp_path / f"s-{expected}",
            port=0,
            live=False,
            keys=keys,
            travel_mm=(200.0, 200.0, 80.0),
            public_url=public_url,
        )
        try:
            port = app.console.server.get_port()
            origin = public_url or f"http://127.0.0.1:{port}"
            headers = {"X-Real-IP": "203.0.113.9"}
            with ViserWireClient(port, origin=origin, headers=headers) as client:
                client.wait_replay_done(WAIT_S)
                _wait(lambda app=app: len(app.doors.clients()) == 1, "the client")
                (client_id,) = app.doors.clients()
                assert app.console.guard.address_of(client_id) == (expected or "127.0.0.1")
            if public_url is not None:
                assert app.console.urls == [public_url]
        finally:
            app.close()
    bench.close()


def test_without_an_observer_key_every_browser_is_admitted_at_once(tmp_path: Path) -> None:
    bench = build_bench(SimBenchConfig(scene="materials"))
    app = open_console(bench, load_scene("materials"), tmp_path / "s", port=0, live=False)
    try:
        assert app.observer_key is None
        with ViserWireClient(app.console.server.get_port()) as client:
            client.wait_replay_done(WAIT_S)
            assert "Key" not in _labels(client)
    finally:
        app.close()
        bench.close()


# -- the access file ---------------------------------------------------------------------


def test_the_access_file_is_private_and_refused_when_it_is_not(tmp_path: Path) -> None:
    path = tmp_path / "cfg" / "delineate" / "access.toml"
    keys, made = load_or_create_keys(path)
    assert made and keys.observer_key and keys.observer_key != keys.operator_token
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert load_or_create_keys(path) == (keys, False)
    os.chmod(path, 0o644)
    with pytest.raises(AccessError, match="chmod 600"):
        read_keys(path)
    os.chmod(path, 0o600)
    for text, problem in (
        ("observer_key = [", "not a valid access file"),
        ('observer_key = "short"\noperator_token = "aaaaaaaaaaaaaaaaaaaa"\n', "at least 16"),
        ('observer_key = "aaaaaaaaaaaaaaaaaaaa"\n', "operator_token is missing"),
        (f'observer_key = "{"a" * 16} a"\noperator_token = "{"b" * 18}"\n', "only"),
        (f'observer_key = "{"a" * 20}"\noperator_token = "{"b" * 18}"\nx = 1\n', "unknown"),
    ):
        path.write_text(text)
        with pytest.raises(AccessError, match=problem):
            read_keys(path)


def test_rotation_replaces_what_it_is_asked_to_and_a_broken_file_keeps_the_old_keys(
    tmp_path: Path,
) -> None:
    path = tmp_path / "access.toml"
    first, _ = load_or_create_keys(path)
    only_observer = rotate_keys(path, observer=True, operator=False)
    assert only_observer.operator_token == first.operator_token
    assert only_observer.observer_key != first.observer_key
    seen: list[Keys] = []
    errors: list[str] = []
    watcher = KeyWatcher(path, only_observer, seen.append, on_error=errors.append)
    assert not watcher.check()
    path.write_text("observer_key = [")  # a half-edited file
    assert not watcher.check() and watcher.keys == only_observer
    assert errors and "not a valid access file" in errors[0]
    both = rotate_keys(path)
    assert watcher.check() and seen == [both] and watcher.keys == both


def test_origins_are_normalised_as_browsers_send_them() -> None:
    assert origin_of("https://Lab-PC.example:443/") == "https://lab-pc.example"
    assert origin_of("https://lab-pc.example:8443") == "https://lab-pc.example:8443"
    assert origin_of("http://[::1]:8080") == "http://[::1]:8080"
    for bad in ("ftp://x", "https://", "https://x/console", "https://x:99999", "lab-pc:8443"):
        with pytest.raises(AccessError):
            origin_of(bad)
    assert allowed_origins("127.0.0.1", 8080, public_url="https://lab.example:8443") == {
        "https://lab.example:8443"
    }
    assert allowed_origins("127.0.0.1", 8080, urls=["http://127.0.0.1:8080"]) == {
        "http://127.0.0.1:8080",
        "http://localhost:8080",
        "http://[::1]:8080",
    }
    assert allowed_origins("192.0.2.7", 8080, urls=["http://192.0.2.7:8080"]) == {
        "http://192.0.2.7:8080"
    }


# -- the commands ------------------------------------------------------------------------


def test_access_show_and_rotate_and_proxy_refuse_what_cannot_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main as delineate
    from app.console.commands import access_keys as _access_keys

    path = tmp_path / "access.toml"
    delineate(["access", "show", "--access-file", str(path)])
    first = read_keys(path)
    assert first.observer_key is not None and first.observer_key in capsys.readouterr().out
    delineate(["access", "rotate", "--operator", "--access-file", str(path)])
    second = read_keys(path)
    assert second.observer_key == first.observer_key
    assert second.operator_token != first.operator_token
    assert second.operator_token in capsys.readouterr().out

    cert = tmp_path / "cert.pem"
    cert.write_text("not checked here; nginx reads it")
    for args, problem in (
        (["--public-url", "http://lab.example:8443"], "is not https://"),
        (["--public-url", "https://lab.example/console"], "no path"),
        (["--public-url", "https://lab.example", "--certificate", "nowhere.pem"], "not a file"),
    ):
        certificates = ["--certificate", str(cert), "--certificate-key", str(cert)]
        with pytest.raises(SystemExit) as stopped:
            delineate(["proxy", *certificates, *args, "--out", str(tmp_path / "px")])
        assert stopped.value.code == 2
        assert problem in capsys.readouterr().err
    assert not (tmp_path / "px").exists()  # nothing written for a bad call

    with pytest.raises(ValueError, match="anyone who reaches the proxy"):
        _access_keys(None, True, "127.0.0.1", "https://lab.example:8443")
    with pytest.warns(UserWarning, match="anyone who can reach this address"):
        keys, watched = _access_keys(None, True, "0.0.0.0")
    assert keys.observer_key is None and watched is None
