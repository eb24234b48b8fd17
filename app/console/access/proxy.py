"""The nginx configuration that puts TLS in front of a console on loopback.

``delineate proxy`` writes two files from the same server block:

* ``delineate-nginx-site.conf``: for the machine's own nginx (copy it into
  ``/etc/nginx/conf.d/`` and reload); and
* ``nginx.conf``: a whole configuration that runs nginx on its own, without root,
  from the folder it is in (``nginx -p DIR -c nginx.conf``), which the tests run as
  it is.

What the block does, and why:

* WebSocket upgrade (``Upgrade``/``Connection`` passed on, HTTP/1.1 upstream).
* ``proxy_buffering off``: each frame goes to the browser as the console sends it,
  so the console's per-socket backlog is the browser's real one.
* Long read/send timeouts (an observer can watch a quiet bench for an hour).
* ``X-Real-IP``: the browser's address, which the console's login limits key by. The
  console believes it only with ``--public-url``, from loopback, and only on a socket
  that carries the proxy key (``X-Delineate-Proxy``, from the access file): another
  process on the machine is not the proxy. The files hold that key, so they are
  written readable by their owner only.
* Per address at most ``CONNECTIONS_PER_ADDRESS`` connections and ``REQUESTS_PER_S``
  requests a second (a burst of ``REQUEST_BURST``), answered 429 above: one address
  cannot fill nginx's connections however many sockets it opens.
* No query string: delineate's pages and sockets never use one, so a URL with one is
  refused (404) before it reaches the console. A query string could only carry what
  someone pasted into a link (a key), which nginx's error log would otherwise record
  with every upstream failure.
* An access log without query strings or headers: no key or token can land in it.
* TLS 1.2 and 1.3 only, HSTS, no referrer.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from app.console.access.keys import PROXY_HEADER, origin_of
from app.console.access.page_headers import CONTENT_SECURITY_POLICY

SITE_FILE = "delineate-nginx-site.conf"
STANDALONE_FILE = "nginx.conf"
CONNECTIONS_PER_ADDRESS = 32
"""Connections nginx holds at once for one client address (a browser opens up to 6 for a
page plus one socket per tab)."""
REQUESTS_PER_S = 20
"""Requests a second nginx takes from one client address (a page load is about 10)."""
REQUEST_BURST = 40
"""Requests above the rate one address may send at once before nginx answers 429."""


@dataclass(frozen=True)
class ProxySettings:
    """One console behind one nginx server block."""

    public_url: str
    """The ``https://host[:port]`` browsers use (give the console the same)."""
    console_port: int
    """The console's port on 127.0.0.1."""
    certificate: Path
    """PEM certificate chain of ``public_url``'s host."""
    certificate_key: Path
    """PEM private key of the certificate."""
    access_log: Path | None = None
    """Where nginx logs requests (default: nginx's own folder, ``delineate.access.log``)."""
    listen_host: str | None = None
    """The address nginx listens on (``None``: every interface, as a lab needs)."""
    proxy_key: str | None = None
    """The access file's proxy key, sent to the console on every request (``None``:
    none; the console then believes any loopback socket's ``X-Real-IP``)."""

    def __post_init__(self) -> None:
        origin = origin_of(self.public_url)
        if not origin.startswith("https://"):
            raise ValueError(f"the proxy serves https: {self.public_url!r} is not https://")
        if not 1 <= self.console_port <= 65535:
            raise ValueError(f"console port {self.console_port} is not a TCP port")
        name = self.server_name
        if not re.fullmatch(r"[A-Za-z0-9.-]+|\[?[0-9A-Fa-f:.]+\]?", name):
            raise ValueError(f"{name!r} is not a host name nginx can serve")
        if self.listen_host is not None and not re.fullmatch(r"[0-9A-Fa-f:.]+", self.listen_host):
            raise ValueError(f"listen host {self.listen_host!r} is not an IP address")
        if self.proxy_key is not None and not re.fullmatch(r"[A-Za-z0-9_-]{16,}", self.proxy_key):
            raise ValueError("the proxy key must be 16 or more letters, digits, '-' or '_'")

    @property
    def listen_port(self) -> int:
        """The TCP port nginx listens on (the public URL's; 443 without one)."""
        return urlsplit(self.public_url).port or 443

    @property
    def server_name(self) -> str:
        """The host of ``public_url`` (an IPv6 address in brackets, as in ``Host``)."""
        host = urlsplit(self.public_url).hostname or "_"
        return f"[{host}]" if ":" in host else host


def _quoted(path: Path) -> str:
    text = str(path)
    if any(c in text for c in "\"';{}\n") or not text:
        raise ValueError(f"{text!r} cannot be written into an nginx configuration")
    return f'"{text}"'


def http_context(settings: ProxySettings, access_log: str) -> str:
    """What goes in nginx's ``http`` context: the upgrade map, the log format and the
    server block."""
    port = settings.listen_port
    host = settings.listen_host
    listen = f"{f'[{host}]' if host and ':' in host else host}:{port}" if host else str(port)
    proof = (
        f'        proxy_set_header {PROXY_HEADER} "{settings.proxy_key}";  # the proxy key\n'
        if settings.proxy_key is not None
        else ""
    )
    return f"""\
# delineate console behind nginx (written by `delineate proxy`): TLS here, the
# console on 127.0.0.1:{settings.console_port}. Start the console with
#   delineate serve --public-url {origin_of(settings.public_url)}
map $http_upgrade $delineate_connection {{
    default upgrade;
    ''      close;
}}
# no query string and no headers: nothing secret can be logged
log_format delineate '$remote_addr [$time_local] "$request_method $uri $server_protocol" '
                     '$status $body_bytes_sent $request_time';
# one address cannot fill nginx's connections or flood the console
limit_conn_zone $binary_remote_addr zone=delineate_connections:1m;
limit_req_zone $binary_remote_addr zone=delineate_requests:1m rate={REQUESTS_PER_S}r/s;

server {{
    listen {listen} ssl;
    server_name {settings.server_name};

    ssl_certificate     {_quoted(settings.certificate)};
    ssl_certificate_key {_quoted(settings.certificate_key)};
    ssl_protocols       TLSv1.2 TLSv1.3;
    ssl_session_cache   shared:delineate_tls:1m;

    access_log {access_log} delineate;
    add_header Strict-Transport-Security "max-age=31536000" always;
    add_header Content-Security-Policy "{CONTENT_SECURITY_POLICY}" always;
    add_header X-Frame-Options DENY always;
    add_header Referrer-Policy no-referrer always;
    add_header X-Content-Type-Options nosniff always;
    client_max_body_size 1m;

    limit_conn delineate_connections {CONNECTIONS_PER_ADDRESS};
    limit_req zone=delineate_requests burst={REQUEST_BURST} nodelay;
    limit_conn_status 429;
    limit_req_status 429;

    location / {{
        # delineate never uses a query string: one is refused here, so nothing pasted
        # into a link (a key) reaches the console or nginx's error log
        if ($args) {{
            return 404;
        }}
        proxy_pass http://127.0.0.1:{settings.console_port};
        proxy_http_version 1.1;
        proxy_set_header Upgrade $http_upgrade;
        proxy_set_header Connection $delineate_connection;
        proxy_set_header Host $host;
        proxy_set_header X-Real-IP $remote_addr;
        proxy_set_header X-Forwarded-Proto https;
{proof}        # the console's own page headers, sent once, by nginx (error pages included)
        proxy_hide_header Content-Security-Policy;
        proxy_hide_header X-Frame-Options;
        proxy_hide_header Referrer-Policy;
        proxy_hide_header X-Content-Type-Options;
        proxy_buffering off;
        proxy_request_buffering off;
        proxy_buffer_size 256k;  # a socket's frames pass through it: a live cloud fits
        proxy_buffers 4 256k;  # (unused without buffering; nginx wants them larger)
        proxy_connect_timeout 5s;
        proxy_read_timeout 1h;
        proxy_send_timeout 1h;
        tcp_nodelay on;
    }}
}}
"""


def site_config(settings: ProxySettings) -> str:
    """The file for the machine's nginx (``/etc/nginx/conf.d/``)."""
    log = _quoted(settings.access_log or Path("/var/log/nginx/delineate.access.log"))
    return http_context(settings, log)


def standalone_config(settings: ProxySettings, folder: Path) -> str:
    """A whole nginx configuration that runs from ``folder`` without root."""
    log = _quoted(settings.access_log or folder / "delineate.access.log")
    inner = "".join(
        f"    {line}" if line.strip() else line
        for line in http_context(settings, log).splitlines(keepends=True)
    )
    return f"""\
# Run with: nginx -p {folder} -c {folder / STANDALONE_FILE}
# (stop with: nginx -p {folder} -c {folder / STANDALONE_FILE} -s quit)
worker_processes 1;
pid {_quoted(folder / "nginx.pid")};
error_log {_quoted(folder / "error.log")} warn;
events {{
    worker_connections 1024;
}}
http {{
    client_body_temp_path {_quoted(folder / "temp" / "body")};
    proxy_temp_path {_quoted(folder / "temp" / "proxy")};
    fastcgi_temp_path {_quoted(folder / "temp" / "fastcgi")};
    uwsgi_temp_path {_quoted(folder / "temp" / "uwsgi")};
    scgi_temp_path {_quoted(folder / "temp" / "scgi")};
{inner}}}
"""


def write_proxy_files(settings: ProxySettings, folder: Path) -> list[Path]:
    """Write the site file and the standalone configuration into ``folder`` (made if
    needed, with its ``temp`` folder); returns their paths."""
    folder = folder.resolve()
    (folder / "temp").mkdir(parents=True, exist_ok=True)
    site = folder / SITE_FILE
    standalone = folder / STANDALONE_FILE
    for path, text in (
        (site, site_config(settings)),
        (standalone, standalone_config(settings, folder)),
    ):
        path.touch(mode=0o600)
        path.chmod(0o600)  # it holds the proxy key
        path.write_text(text, encoding="utf-8")
    return [site, standalone]
