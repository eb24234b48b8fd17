"""The first console: viser on loopback showing the scene in the stage frame."""

from __future__ import annotations

import time
import urllib.request

import numpy as np
import pytest

from app.console.server import MM, ExposedBindWarning, start_console
from hardware.sim.meshes import sample_meshes, workspace_edges
from hardware.sim.scene import load_scene


@pytest.fixture
def console():
    c = start_console(load_scene("concentric"), port=0)
    yield c
    c.stop()


def test_console_serves_the_page_on_loopback(console):
    assert console.server.get_host() == "127.0.0.1"
    assert console.url.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(console.url, timeout=10) as response:
        assert response.status == 200
        assert b"<html" in response.read(4096).lower()


def test_scene_shows_samples_axes_workspace_and_microphones(console):
    names = set(console.nodes)
    assert {"/stage", "/stage/workspace"} <= names
    assert {f"/stage/samples/{s}" for s in ("base", "middle", "top")} <= names
    assert {"/stage/microphones/left", "/stage/microphones/right"} <= names


def test_sample_meshes_sit_where_the_scene_says():
    scene = load_scene("concentric")
    meshes = {m.name: m for m in sample_meshes(scene)}
    top = meshes["top"].mesh
    sample = scene.sample("top")
    assert top.bounds[1][2] == pytest.approx(sample.top_z_mm)
    assert top.bounds[0][2] == pytest.approx(sample.base_z_mm)
    center = top.bounds.mean(axis=0)[:2]
    assert np.allclose(center, sample.center_xy_mm, atol=0.1)
    assert meshes["top"].color_rgb == scene.materials["tpu"].color_rgb
    assert top.is_watertight


def test_relief_is_applied_to_the_top_of_a_slab():
    scene = load_scene("porcine")
    mesh = {m.name: m for m in sample_meshes(scene)}["fat"].mesh
    tops = mesh.vertices[mesh.vertices[:, 2] > scene.sample("fat").base_z_mm + 1]
    assert np.ptp(tops[:, 2]) > 0.5


def test_workspace_box_has_the_stage_travel():
    edges = workspace_edges((200.0, 200.0, 80.0))
    assert edges.shape == (12, 2, 3)
    assert edges.reshape(-1, 3).max(axis=0).tolist() == [200.0, 200.0, 80.0]
    assert MM == 0.001


def test_binding_another_interface_warns():
    with pytest.warns(ExposedBindWarning, match="anyone who can reach"):
        c = start_console(load_scene("materials"), host="127.0.0.2", port=0)
    c.stop()


def test_a_client_cannot_open_a_public_share_tunnel(console):
    from viser import _messages

    server = console.server
    handlers = server._websock_server._incoming_handlers[_messages.ShareUrlRequest]
    for handler in handlers:
        handler(0, _messages.ShareUrlRequest())
    time.sleep(0.5)
    assert server._share_tunnel is None
    assert server.request_share_url() is None


def test_a_wildcard_bind_gives_the_url_of_each_address_others_can_reach(monkeypatch):
    import socket
    from types import SimpleNamespace

    import psutil

    from app.console.server import Console

    def entry(family: int, address: str) -> SimpleNamespace:
        return SimpleNamespace(family=family, address=address)

    interfaces = {
        "lo": [entry(socket.AF_INET, "127.0.0.1"), entry(socket.AF_INET6, "::1")],
        "eth0": [entry(psutil.AF_LINK, "52:54:00:12:34:56"), entry(socket.AF_INET, "10.1.2.3")],
        "wlan0": [
            entry(socket.AF_INET, "192.168.7.20"),
            entry(socket.AF_INET6, "fe80::1%wlan0"),
            entry(socket.AF_INET6, "2001:db8::5"),
        ],
    }
    monkeypatch.setattr(psutil, "net_if_addrs", lambda: interfaces)

    def console(host: str) -> Console:
        server = SimpleNamespace(get_host=lambda: host, get_port=lambda: 8123)
        return Console(server=server, scene=None, travel_mm=(200, 200, 80), guard=None)  # type: ignore[arg-type]

    assert console("0.0.0.0").urls == ["http://10.1.2.3:8123", "http://192.168.7.20:8123"]
    assert console("::").urls == [
        "http://10.1.2.3:8123",
        "http://192.168.7.20:8123",
        "http://[2001:db8::5]:8123",
    ]
    assert console("127.0.0.1").url == "http://127.0.0.1:8123"
    assert console("10.1.2.3").urls == ["http://10.1.2.3:8123"]
    monkeypatch.setattr(psutil, "net_if_addrs", lambda: {"lo": interfaces["lo"]})
    assert console("0.0.0.0").urls == ["http://127.0.0.1:8123"]  # no other address
