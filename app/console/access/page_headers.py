"""The security headers of the console's and review's page.

viser's page takes the address of its websocket from its own URL (``?websocket=``), so
a link to the real console's page could point the genuine page, with the genuine host
and certificate, at an attacker's server: the page would hand that server the observer
key it remembers, and run what it sends in the console's origin. The headers close that:

* ``Content-Security-Policy: connect-src 'self' blob: data:`` (the page may open sockets
  and fetches only to its own origin; viser decodes its own blobs and data URLs),
  ``frame-ancestors 'none'`` (no page frames it), ``base-uri 'none'``, ``form-action
  'none'`` and ``object-src 'none'``;
* ``X-Frame-Options: DENY`` for browsers without ``frame-ancestors``;
* ``Referrer-Policy: no-referrer``, so an invite link's key never leaves in a Referer;
* ``X-Content-Type-Options: nosniff``.

How they are added (the second place delineate reaches into viser's internals, beside
the socket guard): viser serves its page from the ``process_request`` hook of the
``websockets`` server it starts (``viser_http_server``), and keeps no handle on that
server. ``install()`` wraps ``websockets.asyncio.server.serve`` once per process so that
a server started with viser's hook also gets a ``process_response`` hook that adds the
headers to every plain HTTP response (never to a websocket upgrade). Call it before the
``ViserServer`` is made. ``tests/test_page_headers.py`` fails if a viser upgrade
serves its page another way.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import websockets.asyncio.server as ws_server

CONTENT_SECURITY_POLICY = (
    "connect-src 'self' blob: data:; frame-ancestors 'none'; base-uri 'none'; "
    "form-action 'none'; object-src 'none'"
)
HEADERS: dict[str, str] = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
}
"""What the console's page is served with (the written proxy configurations send the
same)."""
VISER_PAGE_HOOK = "viser_http_server"
"""The name of viser's ``process_request`` hook that serves its page."""

_LOCK = threading.Lock()
_ORIGINAL_SERVE: Callable[..., Any] | None = None


def add_headers(_connection: Any, _request: Any, response: Any) -> Any:
    """``process_response``: the page's headers on a plain HTTP response (a websocket
    upgrade, status 101, is left as it is)."""
    if response is not None and getattr(response, "status_code", 101) != 101:
        for name, value in HEADERS.items():
            if name not in response.headers:
                response.headers[name] = value
    return response


def _with_door(hook: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
    """viser's page hook, after the door's check of each websocket upgrade
    (``door.py``: caps and deadlines before admission, the proxy rule)."""
    from app.console.access import door

    def viser_http_server(connection: Any, request: Any) -> Any:
        if request.headers.get("Upgrade", "").lower() == "websocket":
            refused = door.check_upgrade(connection, request)
            if refused is not None:
                return refused
        return hook(connection, request)

    return viser_http_server


def _serve_with_headers(*args: Any, **kwargs: Any) -> Any:
    hook = kwargs.get("process_request")
    if getattr(hook, "__name__", "") == VISER_PAGE_HOOK and kwargs.get("process_response") is None:
        kwargs["process_response"] = add_headers
        kwargs["process_request"] = _with_door(hook)  # type: ignore[arg-type]
    assert _ORIGINAL_SERVE is not None
    return _ORIGINAL_SERVE(*args, **kwargs)


def install() -> None:
    """Make every viser server started from now on send ``HEADERS`` with its page."""
    global _ORIGINAL_SERVE
    with _LOCK:
        if _ORIGINAL_SERVE is None:
            _ORIGINAL_SERVE = ws_server.serve
            ws_server.serve = _serve_with_headers  # type: ignore[assignment]


def is_installed() -> bool:
    """Whether viser servers get the headers (for the upgrade test)."""
    return ws_server.serve is _serve_with_headers
