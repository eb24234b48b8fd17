"""The raw websocket client (``tests/viser_wire.py``) against a real viser server."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import viser
from viser_wire import ViserWireClient, iter_placeholders


@pytest.fixture
def server() -> Iterator[viser.ViserServer]:
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def test_the_client_registers_and_receives_a_point_cloud(server: viser.ViserServer) -> None:
    connected = threading.Event()
    server.on_client_connect(lambda _client: connected.set())
    points = np.random.default_rng(0).uniform(-1, 1, (4321, 3)).astype(np.float32)
    colors = np.random.default_rng(1).integers(0, 255, (4321, 3), dtype=np.uint8)
    server.scene.add_point_cloud("/cloud", points=points, colors=colors, precision="float32")
    with ViserWireClient(server.get_port()) as client:
        client.wait_replay_done()
        assert connected.wait(5.0)  # the initial ViewerCameraMessage registered it
        assert len(server.get_clients()) == 1
        message = client.wait_for_type("PointCloudMessage", lambda m: m.data["name"] == "/cloud")
        received = message.data["props"]["points"]
        assert received.size // 3 == 4321
        assert np.array_equal(received.reshape(-1, 3), points)
        assert np.array_equal(message.data["props"]["colors"].reshape(-1, 3), colors)
        assert "/cloud" in client.scene_names
        assert client.bytes_received == sum(f.nbytes for f in client.frames) > points.nbytes

        # a live update arrives as a SceneNodeUpdateMessage with the whole array
        since = len(client.messages)
        server.scene.add_point_cloud("/cloud", points=points[:100], colors=colors[:100])
        update = client.wait_for_type("PointCloudMessage", since=since)
        assert update.data["props"]["points"].size == 300


def test_headers_mode_leaves_the_arrays_undecoded(server: viser.ViserServer) -> None:
    points = np.zeros((1000, 3), dtype=np.float32)
    server.scene.add_point_cloud("/cloud", points=points, colors=(9, 9, 9), precision="float16")
    with ViserWireClient(server.get_port(), decode="headers") as client:
        client.wait_replay_done()
        message = client.wait_for_type("PointCloudMessage")
        placeholder = message.data["props"]["points"]
        assert placeholder["dtype"] == "<f2" and message.buffer_nbytes(placeholder) == 6000
        assert len(list(iter_placeholders(message.data))) == 2  # points and colors


def test_a_forged_click_on_a_shared_button_fires_it(server: viser.ViserServer) -> None:
    clicks: list[int | None] = []
    fired = threading.Event()
    button = server.gui.add_button("Start", disabled=True)  # disabled only in the browser

    @button.on_click
    def _(event: viser.GuiEvent) -> None:
        clicks.append(event.client_id)
        fired.set()

    with ViserWireClient(server.get_port()) as client:
        client.wait_replay_done()
        uuid = client.gui_id("Start", kind="GuiButtonMessage")
        assert uuid in client.gui_ids  # a control this client was given
        client.send_gui_update(uuid, {"value": True})
        assert fired.wait(5.0)
        assert clicks == [next(iter(server.get_clients()))]


def test_gui_ids_tell_a_clients_own_controls_from_anothers(server: viser.ViserServer) -> None:
    def give_first_client_a_button(client: viser.ClientHandle) -> None:
        if client.client_id == 0:
            client.gui.add_button("Operator only")

    server.on_client_connect(give_first_client_a_button)
    with ViserWireClient(server.get_port()) as first:
        first.wait_for_type("GuiButtonMessage")
        own = first.gui_id("Operator only")
        with ViserWireClient(server.get_port()) as second:
            second.wait_replay_done()
            assert own not in second.gui_ids
            # (the client cannot see its registration: the server sends nothing for it)
            deadline = time.monotonic() + 5.0
            while len(server.get_clients()) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert len(server.get_clients()) == 2 and own not in second.gui_ids


def test_a_wrong_version_is_refused(server: viser.ViserServer) -> None:
    client = ViserWireClient(server.get_port(), subprotocol="viser-v0.0.0")
    assert client.closed.wait(5.0)
    assert client.close_code == 1002 and "Version mismatch" in (client.close_reason or "")
    client.close()
