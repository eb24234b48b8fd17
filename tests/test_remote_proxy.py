"""The remote set-up for real: nginx from the distribution, configured by
``delineate proxy`` exactly as a lab would, terminating TLS in front of a console on
loopback. Chromium and raw websocket clients reach the console only through it, over
``https://`` and ``wss://``, with a certificate of a test CA."""

from __future__ import annotations

import base64
import hashlib
import logging
import os
import re
import shutil
import socket
import ssl
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import websockets.exceptions
from viser_wire import ViserWireClient, tls_client_context

from app.bench.build import build_bench
from app.bench.config import SimBenchConfig
from app.cli import main as delineate
from app.console.access.admission import REMEMBERED_KEY
from app.console.access.keys import PROXY_HEADER, Keys, load_or_create_keys, read_keys
from app.console.app import ConsoleApp, open_console
from app.console.review_app import ReviewApp, open_review
from hardware.sim.scene import load_scene
from tests.test_console_access import _clouds, _wait
from tests.test_console_browser import ARGS, CHROMIUM, LOAD_TIMEOUT_MS, UI_TIMEOUT_MS

pytestmark = pytest.mark.xdist_group("remote-proxy")
NGINX = shutil.which("nginx") or "/usr/sbin/nginx"
WAIT_S = 60.0


def _require_nginx() -> None:
    if Path(NGINX).is_file():
        return
    if os.environ.get("DELINEATE_TEST_SETUP") or os.environ.get("CI"):
        pytest.fail("nginx is not installed; `tools/dev test` installs it (apt package nginx)")
    pytest.skip("nginx is not installed (apt package nginx; `tools/dev test` installs it)")


@dataclass
class Tls:
    certificate: Path
    key: Path
    context: ssl.SSLContext
    """A client context that trusts the test CA only."""
    spki_sha256: str
    """Base64 SHA-256 of the certificate's public key (for Chromium's pin)."""


@pytest.fixture(scope="module")
def tls(tmp_path_factory: pytest.TempPathFactory) -> Tls:
    import trustme
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    folder = tmp_path_factory.mktemp("tls")
    authority = trustme.CA()
    issued = authority.issue_cert("localhost", "127.0.0.1")
    certificate, key = folder / "cert.pem", folder / "key.pem"
    issued.cert_chain_pems[0].write_to_path(str(certificate))
    issued.private_key_pem.write_to_path(str(key))
    context = tls_client_context()
    authority.configure_trust(context)
    public_key = x509.load_pem_x509_certificate(certificate.read_bytes()).public_key()
    spki = public_key.public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    pin = base64.b64encode(hashlib.sha256(spki).digest()).decode()
    return Tls(certificate=certificate, key=key, context=context, spki_sha256=pin)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class Proxy:
    folder: Path
    public_url: str
    process: subprocess.Popen[bytes]

    @property
    def ws_url(self) -> str:
        return self.public_url.replace("https://", "wss://") + "/"

    def access_log(self) -> str:
        path = self.folder / "delineate.access.log"
        return path.read_text() if path.exists() else ""

    def stop(self) -> str:
        """Stop nginx; returns its error log."""
        self.process.terminate()
        self.process.wait(timeout=30)
        path = self.folder / "error.log"
        return path.read_text() if path.exists() else ""


def start_proxy(folder: Path, console_port: int, tls: Tls, access_file: Path) -> Proxy:
    """``delineate proxy`` writes the configuration (the proxy key into ``access_file``);
    nginx runs it as it is."""
    _require_nginx()
    for _attempt in range(3):  # another process may take the free port first
        port = _free_port()
        public_url = f"https://localhost:{port}"
        delineate(
            [
                "proxy",
                "--public-url",
                public_url,
                "--certificate",
                str(tls.certificate),
                "--certificate-key",
                str(tls.key),
                "--port",
                str(console_port),
                "--out",
                str(folder),
                "--listen-host",
                "127.0.0.1",
                "--access-file",
                str(access_file),
            ]
        )
        conf, errors = folder / "nginx.conf", folder / "error.log"
        process = subprocess.Popen(
            [NGINX, "-p", str(folder), "-c", str(conf), "-e", str(errors), "-g", "daemon off;"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and process.poll() is None:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                    return Proxy(folder=folder, public_url=public_url, process=process)
            except OSError:
                time.sleep(0.05)
        process.kill()
        _, stderr = process.communicate()
        if b"Address already in use" not in stderr:
            raise AssertionError(f"nginx did not start: {stderr.decode(errors='replace')}")
    raise AssertionError("nginx found no free port in 3 tries")


class Secrets(logging.Handler):
    """Every log record of the process while it is attached, as text."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


@dataclass
class Remote:
    app: ConsoleApp
    proxy: Proxy
    keys: Keys
    log: Secrets
    access_file: Path


@pytest.fixture(scope="module")
def remote(tmp_path_factory: pytest.TempPathFactory, tls: Tls) -> Iterator[Remote]:
    _require_nginx()
    folder = tmp_path_factory.mktemp("remote")
    handler = Secrets()
    root = logging.getLogger()
    root.addHandler(handler)
    previous_level = root.level
    root.setLevel(logging.INFO)
    access_file = folder / "access.toml"
    load_or_create_keys(access_file)
    bench = build_bench(SimBenchConfig(scene="materials"))
    bench.stage_from_camera = bench.camera.stage_from_camera  # type: ignore[union-attr]
    console_port = _free_port()
    proxy_folder = folder / "proxy"
    # the console must know its public URL before it starts: pick the proxy's port first
    proxy = start_proxy(proxy_folder, console_port, tls, access_file)
    keys = read_keys(access_file)
    assert keys.proxy_key is not None  # `delineate proxy` gave the access file one
    app = open_console(
        bench,
        load_scene("materials"),
        folder / "session",
        port=console_port,
        live_fps=5.0,
        keys=keys,
        access_file=folder / "access.toml",
        public_url=proxy.public_url,
    )
    try:
        yield Remote(app=app, proxy=proxy, keys=keys, log=handler, access_file=access_file)
    finally:
        app.close()
        bench.close()
        # shown with a failing test's report: what nginx saw
        print(f"nginx error log:\n{proxy.stop()}\naccess log:\n{proxy.access_log()}")
        root.removeHandler(handler)
        root.setLevel(previous_level)


def _no_secrets_anywhere(remote: Remote) -> None:
    keys = remote.keys
    assert keys.observer_key is not None
    error_log = remote.proxy.folder / "error.log"
    places = {
        "the proxy's access log": remote.proxy.access_log(),
        "the proxy's error log": error_log.read_text() if error_log.exists() else "",
        "delineate's log": "\n".join(remote.log.lines),
    }
    for place, text in places.items():
        for secret in (keys.observer_key, keys.operator_token, keys.proxy_key):
            assert secret is not None
            assert secret not in text, f"a secret in {place}"


def test_chromium_over_https_enters_as_operator_and_sees_the_live_cloud_over_wss(
    remote: Remote, tls: Tls
) -> None:
    from playwright.sync_api import sync_playwright

    # the test CA's certificate is trusted for its own key only, not every error
    args = [*ARGS, f"--ignore-certificate-errors-spki-list={tls.spki_sha256}"]
    sockets: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=args)
        context = browser.new_context(viewport={"width": 1000, "height": 700})
        page = context.new_page()
        page.set_default_timeout(UI_TIMEOUT_MS)
        page.on("websocket", lambda ws: sockets.append(ws.url))
        page.goto(remote.proxy.public_url, timeout=LOAD_TIMEOUT_MS)
        page.wait_for_selector("text=This console is by invitation", timeout=LOAD_TIMEOUT_MS)
        # nothing of the scan yet: not the scene's description, not the live status
        assert page.get_by_text("TPU 5 % infill").count() == 0
        assert page.get_by_text(re.compile(r"frame \d+: [\d,]+ points")).count() == 0
        page.get_by_role("textbox").first.fill(remote.app.token)
        page.get_by_role("button", name="Enter").click()
        page.wait_for_selector("text=E-STOP")
        page.wait_for_selector("text=/frame \\d+: [\\d,]+ points/")  # the live cloud's status
        assert sockets and all(url.startswith("wss://localhost:") for url in sockets)
        assert remote.app.gate.roles.operator is not None
        # a reload: the browser remembers the observer key and the operator's pass (never
        # the token), and is the operator again
        page.reload(timeout=LOAD_TIMEOUT_MS)
        page.wait_for_selector("text=a reload keeps it", timeout=LOAD_TIMEOUT_MS)
        page.wait_for_selector("text=/frame \\d+: [\\d,]+ points/")
        assert page.get_by_role("button", name="E-STOP").count() == 1
        kept = page.evaluate("() => Object.values(localStorage)")
        assert kept and not any(remote.app.token in value for value in kept)
        assert "key" not in page.url.lower()
        browser.close()
    _no_secrets_anywhere(remote)


def test_the_page_through_the_proxy_carries_the_security_headers_once(
    tls: Tls, remote: Remote
) -> None:
    """nginx sends the console's page headers itself (on its own error pages too), each
    once, with HSTS: the ``?websocket=`` link finds the page unable to talk elsewhere."""
    import urllib.request

    from app.console.access.page_headers import CONTENT_SECURITY_POLICY

    with urllib.request.urlopen(remote.proxy.public_url + "/", context=tls.context) as page:
        headers = page.headers
        assert page.status == 200
    assert headers.get_all("Content-Security-Policy") == [CONTENT_SECURITY_POLICY]
    assert headers.get_all("X-Frame-Options") == ["DENY"]
    assert headers.get_all("Referrer-Policy") == ["no-referrer"]
    assert headers.get_all("Strict-Transport-Security") == ["max-age=31536000"]


def test_through_the_proxy_only_invited_browsers_of_its_origin_get_the_scan(
    remote: Remote, tls: Tls
) -> None:
    key = remote.keys.observer_key
    assert key is not None
    proxy = remote.proxy
    invited = ViserWireClient(
        proxy.ws_url,
        ssl_context=tls.context,
        origin=proxy.public_url,
        local_storage={REMEMBERED_KEY: key},
    )
    stranger = ViserWireClient(proxy.ws_url, ssl_context=tls.context, origin=proxy.public_url)
    foreign = ViserWireClient(
        proxy.ws_url,
        ssl_context=tls.context,
        origin="https://attacker.example",
        local_storage={REMEMBERED_KEY: key},
    )
    # straight to the console's port, as a page on the bench PC could: not the proxy
    port = remote.app.console.server.get_port()
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        ViserWireClient(
            port, origin=f"http://127.0.0.1:{port}", local_storage={REMEMBERED_KEY: key}
        )
    assert refused.value.response.status_code == 403
    with invited, stranger, foreign:
        invited.wait_replay_done(WAIT_S)
        _wait(
            lambda: _clouds(invited) >= 3,
            f"the live cloud through the proxy ({len(invited.frames)} frames)",
        )
        assert foreign.closed.wait(WAIT_S)
        assert foreign.close_code == 1008
        assert foreign.bytes_received == 0
        assert not stranger.replay_done.is_set()
        assert not any(m.type.startswith("Scene") for m in stranger.messages)
        assert stranger.scene_names == set()
        # the browser's address is the proxy's X-Real-IP (loopback here, as it is)
        tallies = remote.app.console.guard.tallies
        assert all(t.address == "127.0.0.1" for t in tallies.values())
    _no_secrets_anywhere(remote)


def test_review_through_the_proxy_needs_the_key(tmp_path: Path, tls: Tls, remote: Remote) -> None:
    key = remote.keys.observer_key
    assert key is not None
    session_dir = remote.app.session.directory
    port = _free_port()
    proxy = start_proxy(tmp_path / "proxy", port, tls, remote.access_file)
    review: ReviewApp = open_review(
        session_dir, port=port, keys=remote.keys, public_url=proxy.public_url
    )
    try:
        with (
            ViserWireClient(
                proxy.ws_url,
                ssl_context=tls.context,
                origin=proxy.public_url,
                local_storage={REMEMBERED_KEY: key},
            ) as reviewer,
            ViserWireClient(
                proxy.ws_url, ssl_context=tls.context, origin=proxy.public_url
            ) as other,
        ):
            reviewer.wait_replay_done(WAIT_S)
            _wait(lambda: len(review.panels) == 1, "the reviewer's session panel")
            _wait(
                lambda: any(str(session_dir.name) in str(m.data) for m in reviewer.messages),
                "the session's name at the reviewer",
            )
            _wait(lambda: any(m.type == "GuiTextMessage" for m in other.messages), "the door")
            assert not other.replay_done.is_set()
            assert not any(str(session_dir.name) in str(m.data) for m in other.messages)
    finally:
        review.close()
        errors = proxy.stop()
    assert remote.keys.operator_token not in proxy.access_log() + errors
    assert key not in proxy.access_log() + errors


def test_only_the_proxy_is_believed_about_the_browsers_address(remote: Remote) -> None:
    """A local process on the console's port is not the proxy, whatever address it
    claims: without the proxy key its upgrade is refused (403); with it (what the written
    configuration sends) its X-Real-IP is the browser's address."""
    port = remote.app.console.server.get_port()
    origin = remote.proxy.public_url
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        ViserWireClient(port, origin=origin, headers={"X-Real-IP": "203.0.113.9"})
    assert refused.value.response.status_code == 403
    assert remote.keys.proxy_key is not None
    with ViserWireClient(
        port,
        origin=origin,
        headers={"X-Real-IP": "203.0.113.10", PROXY_HEADER: remote.keys.proxy_key},
    ) as proxied:
        guard = remote.app.console.guard
        _wait(lambda: any(t.address == "203.0.113.10" for t in guard.tallies.values()), "it")
        assert not proxied.closed.is_set()
    assert not any(t.address == "203.0.113.9" for t in guard.tallies.values())


def test_the_proxy_refuses_a_query_string_and_limits_one_addresss_requests(
    remote: Remote, tls: Tls
) -> None:
    """A URL with a query string (a key pasted into a link) never reaches the console,
    so no log line nginx writes holds it; one address sending faster than 20 requests a
    second (past a burst of 40) is answered 429."""
    import http.client
    import urllib.error
    import urllib.request

    pasted = "pasted-key-" + "x" * 16
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(f"{remote.proxy.public_url}/?key={pasted}", context=tls.context)
    assert refused.value.code == 404
    host, port = "localhost", int(remote.proxy.public_url.rsplit(":", 1)[1])
    connection = http.client.HTTPSConnection(host, port, context=tls.context, timeout=30)
    statuses = []
    try:
        for _ in range(100):  # one keep-alive connection: far faster than 20 a second
            connection.request("GET", "/")
            response = connection.getresponse()
            response.read()
            statuses.append(response.status)
    finally:
        connection.close()
    assert statuses[0] == 200 and 429 in statuses, statuses
    assert pasted not in remote.proxy.access_log()
    error_log = remote.proxy.folder / "error.log"
    assert pasted not in (error_log.read_text() if error_log.exists() else "")
