"""The guard between viser's websocket and its handlers (``app/console/access/guard.py``), on a
bare console (no bench) and raw websocket clients (``tests/viser_wire.py``).

The first test fails if a viser upgrade stops reading sockets through the consumer the
guard replaces, or renames what the guard relies on; the others show each hole it
closes, and that what browsers legitimately send (values, clicks, an upload to an upload
control) still works.
"""

from __future__ import annotations

import inspect
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import msgspec.msgpack
import psutil
import pytest
import viser
import viser.infra._infra as viser_infra
from viser_wire import ViserWireClient

from app.console.access.guard import (
    MAX_FRAME_BYTES,
    UPLOAD_PART_BYTES,
    WARN_INTERVAL_S,
    is_installed,
)
from app.console.server import Console, start_console

pytestmark = pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection:UserWarning")


@dataclass
class Bare:
    """A console without a bench, whose browsers each get a few controls of their own."""

    console: Console
    port: int
    controls: dict[int, dict[str, Any]] = field(default_factory=dict)
    updates: list[tuple[str, Any]] = field(default_factory=list)
    uploads: list[tuple[str, bytes]] = field(default_factory=list)


@pytest.fixture
def bare() -> Iterator[Bare]:
    console = start_console(None, port=0, travel_mm=(200.0, 200.0, 80.0))
    rig = Bare(console=console, port=console.server.get_port())

    @console.server.on_client_connect
    def _(client: viser.ClientHandle) -> None:
        gui = client.gui
        controls = {
            "number": gui.add_number("Depth (mm)", 5.0, min=0.1, max=40.0, step=0.1),
            "count": gui.add_number("Spokes", 8, min=2, max=64, step=1),
            "text": gui.add_text("Label", initial_value=""),
            "choice": gui.add_dropdown("Colour", options=["pla", "tpu"], initial_value="pla"),
            "check": gui.add_checkbox("Draw", initial_value=True),
            "button": gui.add_button("Go"),
            "upload": gui.add_upload_button("Calibration file"),
        }
        for name, handle in controls.items():
            if name == "upload":
                handle.on_upload(
                    lambda event: rig.uploads.append(
                        (event.target.value.name, event.target.value.content)
                    )
                )
            elif name == "button":
                handle.on_click(lambda _event: rig.updates.append(("button", True)))
            else:
                handle.on_update(
                    lambda event, name=name: rig.updates.append((name, event.target.value))
                )
        rig.controls[client.client_id] = controls

    try:
        yield rig
    finally:
        console.stop()


def _browser(rig: Bare, *, register: bool = True) -> tuple[ViserWireClient, int | None]:
    """A wire client; its client id once registered (its controls built)."""
    before = set(rig.controls)
    client = ViserWireClient(rig.port, decode="headers", send_initial_camera=register)
    client.wait_replay_done(timeout_s=30.0)
    if not register:
        return client, None
    deadline = time.monotonic() + 30.0
    while not set(rig.controls) - before:
        assert time.monotonic() < deadline, "the browser's controls were not built"
        time.sleep(0.02)
    (client_id,) = set(rig.controls) - before
    client.wait_for(lambda m: m.data.get("props", {}).get("label") == "Calibration file")
    return client, client_id


def _uuid(rig: Bare, client_id: int, name: str) -> str:
    return rig.controls[client_id][name]._impl.uuid


def _read_all(rig: Bare, client: ViserWireClient, timeout_s: float = 30.0) -> Any:
    """The guard's tally of ``client`` once it has read every frame ``client`` sent."""
    port = client.local_address[1]
    deadline = time.monotonic() + timeout_s
    while True:
        tallies = [t for t in rig.console.guard.tallies.values() if t.port == port]
        if tallies and tallies[-1].received >= client.sent:
            return tallies[-1]
        assert time.monotonic() < deadline, "the guard did not read every frame"
        time.sleep(0.02)


def _settle(rig: Bare, client: ViserWireClient) -> Any:
    """Wait until every frame of ``client`` was read and what passed was handled: a
    click on its own button is dispatched after everything it sent before."""
    tally = _read_all(rig, client)
    client_id = next(i for i, t in rig.console.guard.tallies.items() if t is tally)
    clicks = sum(1 for name, _ in rig.updates if name == "button")
    client.click_button(_uuid(rig, client_id, "button"))
    deadline = time.monotonic() + 30.0
    while sum(1 for name, _ in rig.updates if name == "button") <= clicks:
        assert time.monotonic() < deadline, "the marker click was not handled"
        time.sleep(0.02)
    return tally


def test_the_guard_is_what_reads_every_socket(bare: Bare) -> None:
    """What the guard relies on in viser (it fails here, not silently, after an upgrade)."""
    assert is_installed()
    worker_source = inspect.getsource(viser_infra.WebsockServer._background_worker)
    assert "_message_consumer(connection, handle_incoming, message_class)" in worker_source
    assert "_message_producer(" in worker_source and "self._broadcast_buffer," in worker_source
    websock = bare.console.server._websock_server
    for name in ("_live_connections", "_handle_incoming_message", "on_client_connect"):
        assert hasattr(websock, name), name
    assert hasattr(viser_infra.WebsockClientConnection, "_handle_incoming_message")
    gui = bare.console.server.gui
    for name in (
        "_gui_input_handle_from_uuid",
        "_container_handle_from_uuid",
        "_command_handle_from_uuid",
        "_current_file_upload_states",
    ):
        assert hasattr(gui, name), name
    client, client_id = _browser(bare)
    with client:
        assert client_id is not None
        connection = websock._live_connections[client_id]
        assert connection.protocol.max_message_size == MAX_FRAME_BYTES
        assert client_id in bare.console.server._connected_clients
        tally = _read_all(bare, client)
        assert tally.received == tally.passed == client.sent  # its camera message passed


def test_a_socket_that_never_registered_cannot_fill_the_replay_buffer(bare: Bare) -> None:
    server = bare.console.server
    buffer = server._websock_server._broadcast_buffer
    persistent = len(buffer.message_from_id)
    with ViserWireClient(bare.port, decode="headers") as first:
        first.wait_replay_done(timeout_s=30.0)
        replay_bytes = sum(f.nbytes for f in first.frames)
    stranger, _ = _browser(bare, register=False)
    with stranger:
        for k in range(200):  # 20 MB of form-dirty messages under made-up uuids
            stranger.send_raw({"type": "GuiFormDirtyMessage", "uuid": f"{k:06d}" + "x" * 100_000})
        stranger.send_gui_update("x", {"value": 1})
        stranger.node_click("/stage", instance_index=None)
        stranger.hold_button("x", 10.0)
        tally = _read_all(bare, stranger)
        assert tally.passed == 0 and sum(tally.dropped.values()) == stranger.sent
        assert not stranger.closed.is_set()
    assert len(buffer.message_from_id) == persistent
    with ViserWireClient(bare.port, decode="headers") as later:
        later.wait_replay_done(timeout_s=30.0)
        assert sum(f.nbytes for f in later.frames) < replay_bytes + 4096


def test_a_frame_over_the_cap_closes_only_that_socket(bare: Bare) -> None:
    client, client_id = _browser(bare)
    with client:
        assert client_id is not None
        client.send_bytes(b"\x00" * (MAX_FRAME_BYTES + 1))
        assert client.closed.wait(30.0)
        assert client.close_code == 1009  # "message too big"
    other, other_id = _browser(bare)
    with other:
        assert other_id is not None and other_id in bare.console.server.get_clients()


def test_uploads_go_only_to_an_upload_control_of_ones_own(bare: Bare, capfd: Any) -> None:
    process = psutil.Process()
    observer, observer_id = _browser(bare)
    owner, owner_id = _browser(bare)
    assert observer_id is not None and owner_id is not None
    part = b"\xab" * UPLOAD_PART_BYTES
    rss_before = process.memory_info().rss
    with observer, owner:
        # 30 MB of parts against the observer's own dropdown, and against the other
        # browser's upload control (whose uuid it was told)
        for target in (_uuid(bare, observer_id, "choice"), _uuid(bare, owner_id, "upload")):
            observer.send(
                viser._messages.FileTransferStartUpload(
                    source_component_uuid=target,
                    transfer_uuid=f"t-{target}",
                    filename="big.bin",
                    mime_type="application/octet-stream",
                    part_count=30,
                    size_bytes=30 * UPLOAD_PART_BYTES,
                )
            )
            for index in range(30):
                observer.send(
                    viser._messages.FileTransferPart(
                        source_component_uuid=target,
                        transfer_uuid=f"t-{target}",
                        part_index=index,
                        content=part,
                    )
                )
        tally = _settle(bare, observer)
        assert (
            tally.dropped.get("an upload to something that is not an upload control of this client")
            == 2
        )
        assert tally.dropped.get("an upload part of a transfer this client did not start") == 60
        # too large for its own upload control
        own = _uuid(bare, observer_id, "upload")
        observer.send(
            viser._messages.FileTransferStartUpload(
                source_component_uuid=own,
                transfer_uuid="huge",
                filename="huge.bin",
                mime_type="application/octet-stream",
                part_count=2048,
                size_bytes=2048 * UPLOAD_PART_BYTES,
            )
        )
        # and a real upload to its own control arrives whole
        content = bytes(range(256)) * 3000  # 768 kB: two parts
        observer.send(
            viser._messages.FileTransferStartUpload(
                source_component_uuid=own,
                transfer_uuid="good",
                filename="calibration.json",
                mime_type="application/json",
                part_count=2,
                size_bytes=len(content),
            )
        )
        for index in range(2):
            chunk = content[index * UPLOAD_PART_BYTES : (index + 1) * UPLOAD_PART_BYTES]
            observer.send(
                viser._messages.FileTransferPart(
                    source_component_uuid=own,
                    transfer_uuid="good",
                    part_index=index,
                    content=chunk,
                )
            )
        tally = _settle(bare, observer)
        deadline = time.monotonic() + 30.0
        while not bare.uploads:
            assert time.monotonic() < deadline, "the legitimate upload did not arrive"
            time.sleep(0.02)
        assert bare.uploads == [("calibration.json", content)]
        assert tally.details["an upload over the size limit"].startswith("1073741824 bytes")
        uploads_held = len(bare.console.server.gui._current_file_upload_states) + sum(
            len(client.gui._current_file_upload_states)
            for client in bare.console.server.get_clients().values()
        )
        assert uploads_held == 0
    grown_mb = (process.memory_info().rss - rss_before) / 1e6
    assert grown_mb < 40, f"the server grew by {grown_mb:.0f} MB"  # it was +322 MB unguarded
    assert "Traceback" not in capfd.readouterr().err


def test_bad_values_are_refused_told_and_put_back_and_nothing_writes_a_traceback(
    bare: Bare, capfd: Any, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="app.console.access.guard")
    client, client_id = _browser(bare)
    assert client_id is not None
    controls = bare.controls[client_id]
    with client:
        number, count = _uuid(bare, client_id, "number"), _uuid(bare, client_id, "count")
        text, choice = _uuid(bare, client_id, "text"), _uuid(bare, client_id, "choice")
        check = _uuid(bare, client_id, "check")
        since = len(client.messages)
        forged: list[tuple[str, Any]] = [
            (number, "12"),
            (number, "abc"),
            (number, None),
            (number, True),
            (number, [1, 2]),
            (number, {"x": 1}),
            (number, math.nan),
            (number, math.inf),
            (count, 3.5),
            (text, 7),
            (text, "x" * 5000),
            (choice, "evil"),
            (choice, 3),
            (check, "no"),
            (check, 0),
        ]
        for uuid, value in forged:
            client.send_gui_update(uuid, {"value": value})
        # internals, unknown properties and unknown ids, and odd scene messages
        for updates in ({"update_cb": []}, {"value": 1.0, "disabled": True}, {"nonsense": 1}):
            client.send_gui_update(number, updates)
        client.send_gui_update("no-such-uuid", {"value": 1.0})
        client.send_raw({"type": "GuiUpdateMessage", "uuid": number, "updates": {7: 1}})
        client.send_raw(
            {
                "type": "ScenePointerMessage",
                "event_type": "click",
                "ray_origin": None,
                "ray_direction": None,
                "screen_pos": [[0.5, 0.5]],
                "modifier": None,
            }
        )
        client.node_click("/no/such/node", instance_index=10**6)
        client.send(  # a number as text, where viser's own cast would keep the text
            viser._messages.SceneNodeClickMessage(
                name="/no/such/node",
                instance_index="5",  # type: ignore[arg-type]
                ray_origin=(0.0, 0.0, 1.0),
                ray_direction=(0.0, 0.0, -1.0),
                screen_pos=(0.5, 0.5),
                modifier=None,
            )
        )
        client.send_raw({"type": "ShareUrlRequest"})
        client.send_raw({"type": "RunJavascriptMessage", "source": "alert(1)"})
        tally = _settle(bare, client)
        assert tally.passed == 2 + 1  # its camera message, the marker click, and no other
        assert sum(tally.dropped.values()) == client.sent - tally.passed
        # none of it reached a control
        assert [name for name, _ in bare.updates] == ["button"]
        assert controls["number"].value == 5.0 and controls["count"].value == 8
        assert controls["text"].value == "" and controls["choice"].value == "pla"
        assert controls["check"].value is True and not controls["number"].disabled
        assert len(controls["number"]._impl.update_cb) == 1
        # the browser was told (notifications are rate-limited: at least the first) and
        # its fields were set back to the server's values
        refused = client.wait_for_type(
            "NotificationShowMessage", lambda m: m.data["props"]["title"] == "Refused", since=since
        )
        assert refused.data["props"]["body"] == "Depth (mm): expected a number, got '12'"
        put_back = [
            m.data["updates"]["value"]
            for m in client.messages_of("GuiUpdateMessage")[0:]
            if m.data.get("uuid") == number and "value" in m.data.get("updates", {})
        ]
        assert put_back and put_back[-1] == 5.0
        reasons = tally.dropped
        assert reasons["a bad value for 'Depth (mm)'"] == 8  # every forged number
        assert reasons["a bad value for 'Spokes'"] == 1
        assert tally.details["a bad value for 'Spokes'"] == "expected a whole number, got 3.5"
        assert reasons["a bad value for 'Label'"] == 2
        assert tally.details["a bad value for 'Label'"] == (
            "text of at most 4096 characters, got 5000"
        )
        assert tally.details["a bad value for 'Colour'"] == "expected text, got 3"
        assert reasons["an update of something other than a value"] == 3
        assert reasons["a value for an input this client does not have"] == 1
        assert reasons["a scene click without a ray"] == 1
        assert reasons["a ShareUrlRequest (browsers do not send that)"] == 1
        assert reasons["a RunJavascriptMessage (browsers do not send that)"] == 1
        assert reasons["a malformed SceneNodeClickMessage"] == 1
        assert "instance_index" in tally.details["a malformed SceneNodeClickMessage"]
        assert tally.handler_errors == 0
        # a value of the right type still goes through
        client.send_gui_update(number, {"value": 12})
        _settle(bare, client)
        assert controls["number"].value == 12.0 and ("number", 12.0) in bare.updates
    assert "Traceback" not in capfd.readouterr().err
    lines = [r for r in caplog.records if r.name == "app.console.access.guard"]
    assert len(lines) <= 2, [r.getMessage() for r in lines]  # one a minute, one on leaving
    assert WARN_INTERVAL_S >= 60.0


def test_undecodable_frames_close_the_socket_without_a_traceback(bare: Bare, capfd: Any) -> None:
    encode = msgspec.msgpack.encode
    cases: list[bytes | str] = [
        b"\xc1\xc1 not msgpack",
        encode([1, 2, 3]),
        encode({"type": "NoSuchMessage"}),
        encode({"type": "GuiUpdateMessage"}),
        "a text frame",
    ]
    for payload in cases:
        client, _ = _browser(bare)
        with client:
            if isinstance(payload, str):
                client.send_text(payload)
            else:
                client.send_bytes(payload)
            assert client.closed.wait(30.0)
            assert client.close_code in (1003, 1007), client.close_code
    survivor, survivor_id = _browser(bare)
    with survivor:
        assert survivor_id in bare.console.server.get_clients()
    # a camera pose of the wrong shape: dropped before viser, which would print a warning
    # with it (for every socket, registered or not)
    odd, _ = _browser(bare)
    with odd:
        odd.send_bytes(
            encode(
                {
                    "type": "ViewerCameraMessage",
                    "wxyz": [1.0, 0.0],
                    "position": [0.0, 0.0, 1.0],
                    "fov": 1.0,
                    "near": 0.01,
                    "far": 100.0,
                    "image_height": 600,
                    "image_width": 800,
                    "look_at": [0.0, 0.0, 0.0],
                    "up_direction": [0.0, 0.0, 1.0],
                }
            )
        )
        tally = _read_all(bare, odd)
        assert tally.dropped == {"a malformed ViewerCameraMessage": 1}
        assert not odd.closed.is_set()
    err = capfd.readouterr().err
    assert "does not match annotation" not in err and "Traceback" not in err


def test_a_socket_that_came_before_the_guard_is_cut_and_its_browser_reconnects_guarded() -> None:
    from app.console.access.guard import install_guard

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        early = ViserWireClient(server.get_port(), decode="headers")
        early.wait_replay_done(timeout_s=30.0)
        guard = install_guard(server)
        assert early.closed.wait(30.0), "the unguarded socket was left open"
        with ViserWireClient(server.get_port(), decode="headers") as later:
            later.wait_replay_done(timeout_s=30.0)
            port = later.local_address[1]
            deadline = time.monotonic() + 30.0
            while not any(t.port == port and t.received >= 1 for t in guard.tallies.values()):
                assert time.monotonic() < deadline, "the new socket is not read by the guard"
                time.sleep(0.02)
        early.close()
    finally:
        server.stop()
