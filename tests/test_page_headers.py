"""The console's page can't be turned against it by a link: its headers keep the genuine
page from opening a socket to another address, and from being framed by another page."""

from __future__ import annotations

import socket
import threading
import urllib.request

import pytest

from app.console.access import page_headers
from app.console.server import start_console
from hardware.sim.scene import load_scene
from tests.test_console_browser import ARGS, CHROMIUM, LOAD_TIMEOUT_MS, cheap_url


class Listener:
    """A TCP server on a loopback port that counts who connects and what they send."""

    def __init__(self) -> None:
        self.socket = socket.create_server(("127.0.0.1", 0))
        self.port = self.socket.getsockname()[1]
        self.connections = 0
        self.received = b""
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                connection, _ = self.socket.accept()
            except OSError:
                return
            self.connections += 1
            connection.settimeout(1.0)
            try:
                self.received += connection.recv(65536)
            except OSError:
                pass
            connection.close()

    def close(self) -> None:
        self.socket.close()


@pytest.fixture
def console():
    console = start_console(load_scene("concentric"), port=0)
    yield console
    console.stop()


def test_the_page_is_served_with_the_security_headers(console):
    assert page_headers.is_installed()
    with urllib.request.urlopen(console.url, timeout=30) as response:
        assert response.status == 200
        headers = response.headers
        for name, value in page_headers.HEADERS.items():
            assert headers[name] == value, name
    policy = headers["Content-Security-Policy"]
    assert "connect-src 'self'" in policy and "frame-ancestors 'none'" in policy


def test_a_link_pointing_the_page_at_another_socket_sends_it_nothing(console):
    """The attack of ``?websocket=``: the genuine page, told to talk to the attacker's
    address, is refused by the browser before a single byte leaves; the page at its own
    address still works (the same headers)."""
    from playwright.sync_api import sync_playwright

    attacker = Listener()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            try:
                page = browser.new_page()
                evil = f"ws://127.0.0.1:{attacker.port}/"
                with page.expect_console_message(
                    lambda m: m.text.startswith(f"Connecting to: {evil}"),
                    timeout=LOAD_TIMEOUT_MS,
                ):  # the page took the link's address and tried it
                    page.goto(cheap_url(f"{console.url}?websocket={evil}"), timeout=LOAD_TIMEOUT_MS)
                # framed by another page (here a blank one): refused too
                framer = browser.new_page()
                with framer.expect_console_message(
                    lambda m: "frame-ancestors 'none'" in m.text or "X-Frame-Options" in m.text,
                    timeout=LOAD_TIMEOUT_MS,
                ):
                    framer.set_content(f'<iframe src="{console.url}"></iframe>')
                # the honest page loads and connects meanwhile (seconds: without the
                # policy the attacked page would have reached the attacker by then, and
                # retried every second)
                honest = browser.new_page()
                honest.goto(cheap_url(console.url), timeout=LOAD_TIMEOUT_MS)
                honest.wait_for_selector("text=concentric", timeout=LOAD_TIMEOUT_MS)
            finally:
                browser.close()
    finally:
        attacker.close()
    assert attacker.connections == 0 and attacker.received == b""
