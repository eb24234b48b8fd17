"""A guard between viser's websocket and its message handlers.

viser 1.1 dispatches whatever a socket sends to its handlers: file parts for any input
(buffered until the socket leaves), form-dirty messages into the persistent replay
buffer from sockets that never registered, values of any type into ``type(value)(new)``
casts, and property updates that raise inside its handlers (a traceback in the log for
each). Its largest accepted frame is 50 MB. The guard sits in front of all of that.

How it is installed (the one place delineate reaches into viser's internals):
``viser.infra._infra._message_consumer``, the coroutine that reads one socket's frames
and hands each decoded message to viser's dispatch, is replaced (once per process) by
``_guarded_consumer``. For a socket of a server with a guard it

* caps the frame size (``max_frame_bytes``; the socket is closed with 1009 above it),
* decodes each frame itself (an undecodable one closes the socket with 1007, no
  traceback),
* passes on only the message types a browser sends, and for each type only what that
  socket may send (``ConsoleGuard.verdict``), and
* runs viser's handlers for what it passes on in tasks that catch what they raise.

``viser.infra._infra._message_producer``, which sends a socket its messages, is replaced
the same way by ``_guarded_producer``: nothing at all is sent to a socket whose
``Origin`` header is not one of the console's origins (it is closed with 1008), and the
shared scene (viser's broadcast buffer, with its replay of everything drawn so far) is
sent only once the socket is admitted (``ConsoleGuard.admit``: the observer key was
given). Until then a socket gets only what is queued for its own client: the key panel.

Sockets of servers without a guard are served by viser's own consumer and producer,
unchanged.
``tests/test_console_guard.py`` fails if a viser upgrade stops calling the consumer
this way (or renames what the guard relies on).

What each socket may send: before it registered (viser counts a browser as a client
from its first camera message), only a camera message. After that, GUI messages only
for elements of its own GUI or the shared one (and values only for enabled inputs,
of the input's own type; a bad value is answered with the "Refused" notification the
console gives for a bad range, and the browser's field is set back); file uploads only
to an upload control of its own that it started a transfer on, within
``max_upload_bytes``; scene messages only with finite numbers; never a share-tunnel
request. Every dropped message is counted (``ClientTally``) and logged, at most one
warning line per socket per ``WARN_INTERVAL_S``.

One module because the replaced consumer and producer and the verdicts they apply
are one boundary of trust: read together, they are all a socket may do.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hmac
import ipaddress
import logging
import math
import threading
import time
import typing
import weakref
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, cast

import msgspec
import viser
import viser.infra._infra as viser_infra
from viser import _gui_handles, _messages
from viser.infra import ClientId

from app.console.access.door import Door
from app.console.access.door import register as register_door
from app.console.access.keys import PROXY_HEADER
from app.console.access.link_meter import LinkMeter, MeteredSocket

log = logging.getLogger(__name__)

MAX_FRAME_BYTES = 1024 * 1024
"""Largest frame a browser may send, bytes. What a browser sends is small (a value, a
click, a camera pose: under 2 kB); the largest is an upload part (512 KiB, and the
console offers no upload). viser's own limit is 50 MB."""
MAX_UPLOAD_BYTES = 16 * 1024 * 1024
"""Largest file an upload control of the client's own may receive, bytes."""
MAX_TEXT_CHARS = 4096
"""Longest text value accepted for an input, characters."""
WARN_INTERVAL_S = 60.0
"""At most one warning line per socket in this time, s."""
NOTIFY_INTERVAL_S = 1.0
"""At most one refusal notification per client in this time, s."""
MAX_DETAIL_CHARS = 200
"""Longest detail of a drop that is kept or logged, characters."""
MAX_TALLIES = 1000
"""Tallies of sockets that left kept at most (the oldest go first)."""
UPLOAD_PART_BYTES = 512 * 1024
"""The browser's upload part size, bytes (``client/src/components/UploadButton.tsx``)."""

_FROM_BROWSERS: frozenset[str] = frozenset(
    {
        "ViewerCameraMessage",
        "GuiUpdateMessage",
        "GuiButtonHoldMessage",
        "GuiFormSubmitMessage",
        "GuiFormDirtyMessage",
        "FileTransferStartUpload",
        "FileTransferPart",
        "CommandTriggerMessage",
        "ScenePointerMessage",
        "SceneNodeClickMessage",
        "SceneNodeDragMessage",
        "TransformControlsUpdateMessage",
        "TransformControlsDragStartMessage",
        "TransformControlsDragEndMessage",
        "GetRenderResponseMessage",
        "LocalStorageGetItemResponseMessage",
    }
)
"""Message types viser's browser client sends (``client/src``), share-tunnel requests
left out: the console never opens a tunnel."""
_BROWSER_CLASSES: dict[Any, type] = {name: getattr(_messages, name) for name in _FROM_BROWSERS}


@dataclass
class ClientTally:
    """What one socket sent and what the guard did with it."""

    address: str
    """The socket's remote IP address."""
    port: int
    """The socket's remote TCP port."""
    received: int = 0
    """Frames read from the socket."""
    passed: int = 0
    """Messages handed to viser."""
    dropped: dict[str, int] = field(default_factory=dict)
    """Dropped messages by reason (its category: a fixed text, whatever was sent)."""
    details: dict[str, str] = field(default_factory=dict)
    """The last dropped message's details, by reason (at most ``MAX_DETAIL_CHARS``)."""
    refusals_shown: int = 0
    """Refusal notifications sent to the browser."""
    handler_errors: int = 0
    """Exceptions raised by viser's handlers for what was passed on."""
    _last_warning_s: float = -math.inf
    _suppressed: int = 0
    _last_notice_s: float = -math.inf


_BEFORE_ADMISSION: frozenset[str] = frozenset(
    {
        "ViewerCameraMessage",
        "GuiUpdateMessage",
        "GuiButtonHoldMessage",
        "LocalStorageGetItemResponseMessage",
    }
)
"""What a socket not yet admitted may send: its registration, its own key panel's
values and clicks, and the answer to the console asking for a remembered key."""

_GUARDS: weakref.WeakSet[ConsoleGuard] = weakref.WeakSet()
_ORIGINAL_CONSUMER: Callable[..., Coroutine[Any, Any, None]] | None = None
_ORIGINAL_PRODUCER: Callable[..., Coroutine[Any, Any, None]] | None = None
_INSTALL_LOCK = threading.Lock()


class ConsoleGuard:
    """The guard of one viser server; ``install_guard`` makes and installs it."""

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        max_frame_bytes: int = MAX_FRAME_BYTES,
        max_upload_bytes: int = MAX_UPLOAD_BYTES,
        clock: Callable[[], float] = time.monotonic,
        origins: frozenset[str] | None = None,
        admission: bool = False,
        forwarded_for: bool = False,
    ) -> None:
        """``origins``: the ``Origin`` values a socket may have (``None``: any; a socket
        without the header, which is not a browser, is let through). ``admission``:
        the shared scene waits for ``admit``. ``forwarded_for``: a socket from loopback
        is a reverse proxy's, and the browser's address is its ``X-Real-IP``."""
        self.server = server
        self.origins = origins
        self.admission = admission
        self.forwarded_for = forwarded_for
        self.proxy_key: str | None = None
        """The proxy key (set from the access keys): with one, only a socket carrying it
        is the proxy's."""
        self._admitted: set[int] = set()
        self._admit_events: dict[int, asyncio.Event] = {}
        self.refused_origins = 0
        """Sockets closed for a foreign ``Origin``."""
        self.max_frame_bytes = max_frame_bytes
        self.max_upload_bytes = max_upload_bytes
        self.clock = clock
        self.tallies: dict[int, ClientTally] = {}
        """Every socket seen, by viser's client id (kept after it leaves, for tests and
        post-mortems; a few hundred bytes each)."""
        self._registered: set[int] = set()
        self._uploads: dict[str, tuple[int, str, int]] = {}
        """Transfers this guard let start: uuid -> (client id, control uuid, bytes)."""
        self._lock = threading.Lock()
        self.closing = False
        """Set by ``close_doors``: every message is dropped and every socket closed."""
        self._tasks: set[asyncio.Task[None]] = set()
        self._websock = server._websock_server
        self._connections: dict[int, Any] = {}
        self._websockets: dict[int, Any] = {}
        """The websockets connection of each client id, for the door when it leaves."""
        self._meters: dict[int, LinkMeter] = {}
        self._metered: dict[int, MeteredSocket] = {}
        self.door = register_door(Door(self, proxy_only=forwarded_for))
        """The limits on sockets before admission (``door.py``)."""
        # Found by the guarded consumer and producer before any socket counts as known:
        # a socket registered below is then guarded, one before it is cut as unknown.
        _GUARDS.add(self)
        self._websock.on_client_connect(self._socket_opened)
        self._websock.on_client_disconnect(self._socket_closed)

    # -- bookkeeping -------------------------------------------------------------------

    def _socket_opened(self, connection: Any) -> None:
        self._connections[connection.client_id] = connection
        websocket = self._websock._live_connections.get(connection.client_id)
        if websocket is not None:
            self._websockets[connection.client_id] = websocket

    def link_meter(self, client_id: int) -> LinkMeter:
        """The meter of ``client_id``'s socket (made on first use; dropped when it
        closes)."""
        with self._lock:
            meter = self._meters.get(client_id)
            if meter is None:
                meter = self._meters[client_id] = LinkMeter()
            return meter

    def metered(self, client_id: int, websocket: Any) -> MeteredSocket:
        """``websocket`` of ``client_id`` wrapped in its meter (one wrapper per socket,
        shared by its two producers, so their pings are paced together)."""
        meter = self.link_meter(client_id)
        with self._lock:
            wrapped = self._metered.get(client_id)
            if wrapped is None or wrapped.inner is not websocket:
                wrapped = self._metered[client_id] = MeteredSocket(websocket, meter)
            return wrapped

    def unsent_messages(self, client_id: int) -> int:
        """Messages waiting in ``client_id``'s own (not the shared) viser buffer."""
        state = self._websock._client_state_from_id.get(client_id)
        if state is None:
            return 0
        return len(state.message_buffer.message_from_id)

    def _socket_closed(self, connection: Any) -> None:
        client_id = connection.client_id
        self._connections.pop(client_id, None)
        websocket = self._websockets.pop(client_id, None)
        if websocket is not None:
            self.door.closed(websocket)
        with self._lock:
            self._meters.pop(client_id, None)
            self._metered.pop(client_id, None)
            self._registered.discard(client_id)
            self._admitted.discard(client_id)
            self._admit_events.pop(client_id, None)
            for transfer in [t for t, (c, _, _) in self._uploads.items() if c == client_id]:
                del self._uploads[transfer]
            tally = self.tallies.get(client_id)
            live = set(self._websock._live_connections) | {client_id}
            for old in [c for c in self.tallies if c not in live][: -MAX_TALLIES or None]:
                del self.tallies[old]
        if tally is not None and tally._suppressed:
            log.warning(
                "client %d (%s) left; %d more of its messages were dropped since the last warning",
                client_id,
                tally.address,
                tally._suppressed,
            )

    def close_doors(self) -> None:
        """The console is stopping: cut every socket, and close each new one at once."""
        self.closing = True
        self.abort_sockets()

    def abort_sockets(self, *, only_unknown: bool = False) -> None:
        """Cut every browser's socket now (no closing handshake), from any thread;
        ``only_unknown``: only those opened before this guard was there."""
        loop = self._websock._background_event_loop
        if loop is None or loop.is_closed():
            return
        for client_id, connection in list(self._websock._live_connections.items()):
            if only_unknown and client_id in self._connections:
                continue
            try:
                loop.call_soon_threadsafe(connection.transport.abort)
            except RuntimeError:  # the loop closed meanwhile
                return

    def address_of(self, client_id: int) -> str | None:
        """The remote IP address of ``client_id``'s browser (through a trusted proxy:
        the one it reported), or ``None`` if it is gone."""
        connection = self._websock._live_connections.get(client_id)
        if connection is None:
            tally = self.tallies.get(client_id)
            return tally.address if tally is not None else None
        return self.peer_of(connection)[0]

    def peer_of(self, websocket: Any) -> tuple[str, int]:
        """(IP address, port) of the browser behind ``websocket``: the TCP peer, or
        for a proxy's socket (``forwarded_for``, from loopback) its ``X-Real-IP``."""
        host, port = _peer(websocket)
        request = getattr(websocket, "request", None)
        address = self.address_from(host, request.headers if request is not None else None)
        return (address, 0) if address != host else (host, port)

    def address_from(self, peer: str, headers: Any) -> str:
        """The browser's IP address for a socket from ``peer`` with these request
        ``headers``: ``peer``, or for the proxy's socket its last ``X-Real-IP``."""
        if self.is_proxy(peer, headers):
            values = headers.get_all("X-Real-IP")
            if values and _valid_ip(values[-1]):
                return values[-1]
        return peer

    def is_proxy(self, peer: str, headers: Any) -> bool:
        """Whether a socket from ``peer`` with these request ``headers`` is the https
        proxy's (``forwarded_for``): from loopback, and carrying the proxy key if the
        keys have one (another process on the machine is not the proxy)."""
        if not self.forwarded_for or not _is_loopback_ip(peer) or headers is None:
            return False
        if self.proxy_key is None:
            return True
        values = headers.get_all(PROXY_HEADER)
        return len(values) == 1 and hmac.compare_digest(
            values[0].strip().encode(), self.proxy_key.encode()
        )

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return self.server.get_port()

    def _client_id_of(self, websocket: Any) -> int | None:
        """viser's client id of the live ``websocket`` (``None``: not live)."""
        for client_id, connection in list(self._websock._live_connections.items()):
            if connection is websocket:
                return client_id
        return None

    def is_admitted_socket(self, websocket: Any) -> bool:
        """Whether the browser on ``websocket`` has been admitted."""
        client_id = self._client_id_of(websocket)
        return client_id is not None and self.is_admitted(client_id)

    def has_registered(self, websocket: Any) -> bool:
        """Whether the browser on ``websocket`` has registered (sent its camera)."""
        client_id = self._client_id_of(websocket)
        with self._lock:
            return client_id is not None and client_id in self._registered

    # -- admission ---------------------------------------------------------------------

    def origin_problem(self, websocket: Any) -> str | None:
        """Why ``websocket``'s ``Origin`` is refused, or ``None``."""
        if self.origins is None:
            return None
        request = getattr(websocket, "request", None)
        origins = request.headers.get_all("Origin") if request is not None else []
        if not origins:
            return None  # not a browser: browsers always send it on a websocket
        if len(origins) > 1:
            return "it sent more than one Origin"
        if origins[0].lower().rstrip("/") in self.origins:
            return None
        return f"its Origin {_short(origins[0])} is not this console's"

    def is_admitted(self, client_id: int) -> bool:
        """Whether ``client_id`` is sent the shared scene."""
        if not self.admission:
            return True
        with self._lock:
            return client_id in self._admitted

    def admit(self, client_id: int) -> None:
        """Let ``client_id``'s socket have the shared scene from now on (any thread)."""
        connection = self._websock._live_connections.get(client_id)
        if connection is not None:
            self.door.admitted(connection)
        with self._lock:
            self._admitted.add(client_id)
            event = self._admit_events.get(client_id)
        loop = self._websock._background_event_loop
        if event is not None and loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(event.set)
            except RuntimeError:  # the loop closed meanwhile
                pass

    def cut(self, client_ids: set[int]) -> None:
        """Cut these clients' sockets now (from any thread)."""
        loop = self._websock._background_event_loop
        if loop is None or loop.is_closed():
            return
        for client_id, connection in list(self._websock._live_connections.items()):
            if client_id in client_ids:
                try:
                    loop.call_soon_threadsafe(connection.transport.abort)
                except RuntimeError:
                    return

    async def _wait_admitted(self, client_id: int) -> None:
        if not self.admission:
            return
        with self._lock:
            if client_id in self._admitted:
                return
            event = self._admit_events.setdefault(client_id, asyncio.Event())
        await event.wait()

    def drop(self, client_id: int, reason: str, detail: str = "") -> None:
        """Count a dropped message and log it (rate-limited per socket). ``reason`` is
        ``"category: detail"``; the category, fixed text, is what is counted."""
        tally = self.tallies.get(client_id)
        if tally is None:
            return
        category, _, rest = reason.partition(": ")
        detail = _clip("; ".join(part for part in (rest, detail) if part))
        now = self.clock()
        with self._lock:
            tally.dropped[category] = tally.dropped.get(category, 0) + 1
            tally.details[category] = detail
            if now - tally._last_warning_s < WARN_INTERVAL_S:
                tally._suppressed += 1
                return
            tally._last_warning_s, more = now, tally._suppressed
            tally._suppressed = 0
        log.warning(
            "dropped a message from client %d (%s): %s%s%s",
            client_id,
            tally.address,
            category,
            f" ({detail})" if detail else "",
            f"; {more} more dropped since the last warning" if more else "",
        )

    # -- what may pass -----------------------------------------------------------------

    def verdict(self, client_id: int, message: Any) -> str | None:
        """``None`` if ``message`` may go to viser's handlers, else why not."""
        kind = type(message).__name__
        if kind not in _FROM_BROWSERS:
            return f"a {kind} (browsers do not send that)"
        if kind == "ViewerCameraMessage":
            with self._lock:
                self._registered.add(client_id)  # viser registers it on this message
            return None
        with self._lock:
            registered = client_id in self._registered
        if not registered:
            return f"a {kind} from a socket that never registered"
        if not self.is_admitted(client_id) and kind not in _BEFORE_ADMISSION:
            return f"a {kind} from a browser not admitted (no observer key yet)"
        if isinstance(message, _messages.GuiUpdateMessage):
            return self._gui_update_verdict(client_id, message)
        if isinstance(message, _messages.GuiButtonHoldMessage):
            handle = self._input(client_id, message.uuid)
            if not isinstance(handle, _gui_handles.GuiButtonHandle) or handle.disabled:
                return "a button hold for a button this client has no enabled button"
            return None
        if isinstance(message, (_messages.GuiFormSubmitMessage, _messages.GuiFormDirtyMessage)):
            if not isinstance(self._container(client_id, message.uuid), _gui_handles.GuiFormHandle):
                return f"a {kind} for a form this client does not have"
            return None
        if isinstance(message, _messages.CommandTriggerMessage):
            guis = self._guis(client_id)
            if not any(message.uuid in gui._command_handle_from_uuid for gui in guis):
                return "a command this client does not have"
            return None
        if isinstance(message, _messages.FileTransferStartUpload):
            return self._upload_start_verdict(client_id, message)
        if isinstance(message, _messages.FileTransferPart):
            return self._upload_part_verdict(client_id, message)
        if isinstance(message, _messages.ScenePointerMessage):
            if message.event_type == "click" and (
                message.ray_origin is None
                or message.ray_direction is None
                or len(message.screen_pos) < 1
            ):
                return "a scene click without a ray"
            if message.event_type == "rect-select" and len(message.screen_pos) != 2:
                return "a rectangle selection without two corners"
        return None

    def _guis(self, client_id: int) -> list[Any]:
        client = self.server._connected_clients.get(client_id)
        own = [client.gui] if client is not None else []
        return ([self.server.gui] if self.is_admitted(client_id) else []) + own

    def _input(self, client_id: int, uuid: str) -> Any:
        for gui in self._guis(client_id):
            handle = gui._gui_input_handle_from_uuid.get(uuid)
            if handle is not None and not handle._impl.removed:
                return handle
        return None

    def _container(self, client_id: int, uuid: str) -> Any:
        for gui in self._guis(client_id):
            handle = gui._container_handle_from_uuid.get(uuid)
            if handle is not None:
                return handle
        return None

    def _gui_update_verdict(
        self, client_id: int, message: _messages.GuiUpdateMessage
    ) -> str | None:
        handle = self._input(client_id, message.uuid)
        if handle is None:
            return "a value for an input this client does not have"
        if set(message.updates) != {"value"}:
            others = sorted(set(message.updates) - {"value"})[:3]
            named = ", ".join(_short(key) for key in others) or "nothing"
            return f"an update of something other than a value: {named}"
        if handle.disabled or not handle.visible:
            return f"a value for the disabled or hidden input {handle.label!r}"
        problem = value_problem(handle, message.updates["value"])
        if problem is None:
            return None
        self._refuse(client_id, handle, problem)
        return f"a bad value for {handle.label!r}: {problem}"

    def _refuse(self, client_id: int, handle: Any, problem: str) -> None:
        """Tell the browser its value was refused, and put its field back."""
        client = self.server._connected_clients.get(client_id)
        tally = self.tallies.get(client_id)
        if client is None or tally is None:
            return
        client._websock_connection.queue_message(
            _messages.GuiUpdateMessage(handle._impl.uuid, {"value": handle._impl.value})
        )
        now = self.clock()
        with self._lock:
            if now - tally._last_notice_s < NOTIFY_INTERVAL_S:
                return
            tally._last_notice_s = now
            tally.refusals_shown += 1
        client.add_notification(
            "Refused", f"{handle.label}: {problem}", color="yellow", auto_close_seconds=8.0
        )

    def _upload_start_verdict(
        self, client_id: int, message: _messages.FileTransferStartUpload
    ) -> str | None:
        client = self.server._connected_clients.get(client_id)
        handle = (
            client.gui._gui_input_handle_from_uuid.get(message.source_component_uuid)
            if client is not None
            else None
        )
        if not isinstance(handle, _gui_handles.GuiUploadButtonHandle) or handle.disabled:
            return "an upload to something that is not an upload control of this client"
        if not 0 <= message.size_bytes <= self.max_upload_bytes:
            return (
                f"an upload over the size limit: {message.size_bytes} bytes "
                f"(at most {self.max_upload_bytes})"
            )
        if message.part_count != math.ceil(message.size_bytes / UPLOAD_PART_BYTES):
            return "an upload whose part count does not match its size"
        with self._lock:
            if message.transfer_uuid in self._uploads:
                return "an upload that was already started"
            self._uploads[message.transfer_uuid] = (
                client_id,
                message.source_component_uuid,
                message.size_bytes,
            )
        return None

    def _upload_part_verdict(
        self, client_id: int, message: _messages.FileTransferPart
    ) -> str | None:
        with self._lock:
            started = self._uploads.get(message.transfer_uuid)
        if started is None or started[0] != client_id:
            return "an upload part of a transfer this client did not start"
        if len(message.content) > UPLOAD_PART_BYTES:
            return f"an upload part over {UPLOAD_PART_BYTES} bytes: {len(message.content)}"
        return None

    # -- the consumer ------------------------------------------------------------------

    async def consume(
        self,
        websocket: Any,
        client_id: int,
        message_class: type[_messages.Message],
        handle: Callable[[Any], None],
    ) -> None:
        """Read ``websocket``'s frames until it closes; what may pass goes to ``handle``."""
        websocket.protocol.max_message_size = self.max_frame_bytes
        host, port = self.peer_of(websocket)
        tally = self.tallies.setdefault(client_id, ClientTally(host, port))
        if self.closing:
            await _close(websocket, 1001, "the console is stopping")
        problem = self.origin_problem(websocket)
        if problem is not None:
            self.refused_origins += 1
            log.warning("refused a socket from %s: %s", host, problem)
            await _close(websocket, 1008, "origin not allowed")
        while True:
            raw = await websocket.recv()
            tally.received += 1
            if self.closing:
                self.drop(client_id, "a message while the console stops")
                await _close(websocket, 1001, "the console is stopping")
            if len(raw) > self.max_frame_bytes:  # one read before the cap was set
                self.drop(client_id, "a frame over the size limit", f"{len(raw)} bytes")
                await _close(websocket, 1009, "frame too big")
            if not isinstance(raw, bytes):
                self.drop(client_id, "a text frame")
                await _close(websocket, 1003, "binary frames only")
                continue
            try:
                mapping = msgspec.msgpack.decode(raw)
                cls = (
                    _BROWSER_CLASSES.get(mapping.get("type")) if isinstance(mapping, dict) else None
                )
                if cls is not None and (problem := _ill_typed(cls, mapping)) is not None:
                    self.drop(client_id, f"a malformed {cls.__name__}: {problem}")
                    continue
                message = message_class.deserialize(raw)
            except Exception as error:  # what msgpack or viser's constructors raise
                self.drop(client_id, "an undecodable frame", f"{type(error).__name__}")
                await _close(websocket, 1007, "undecodable message")
                continue
            try:
                reason = self.verdict(client_id, message)
            except Exception as error:  # a check that failed on odd input: drop, say why
                reason = f"a message the guard could not check: {type(error).__name__}: {error}"
            if reason is not None:
                self.drop(client_id, reason)
                continue
            tally.passed += 1
            handle(message)

    async def run_handler(self, client_id: int, call: Coroutine[Any, Any, None]) -> None:
        """Await one of viser's handlers; what it raises is counted and logged once."""
        try:
            await call
        except Exception as error:
            tally = self.tallies.get(client_id)
            if tally is not None:
                tally.handler_errors += 1
            detail = f"{type(error).__name__}: {error}"
            self.drop(client_id, "a message viser's handler failed on", detail)


def value_problem(handle: Any, value: Any) -> str | None:
    """Why ``value`` cannot be the value of the input ``handle``, or ``None``."""
    current = handle._impl.value
    if isinstance(handle, _gui_handles.GuiButtonHandle):
        return None if value is True else f"a click is true, got {_short(value)}"
    if isinstance(handle, (_gui_handles.GuiUploadButtonHandle, _gui_handles.GuiProgressBarHandle)):
        return "this control takes no value from the browser"
    if isinstance(current, bool):
        return None if isinstance(value, bool) else f"expected true or false, got {_short(value)}"
    if isinstance(current, (int, float)):
        return _number_problem(value, whole=isinstance(current, int))
    if isinstance(current, str):
        if not isinstance(value, str):
            return f"expected text, got {_short(value)}"
        if len(value) > MAX_TEXT_CHARS:
            return f"text of at most {MAX_TEXT_CHARS} characters, got {len(value)}"
        options = getattr(handle, "options", None)
        if options is not None and value not in options:
            return f"{_short(value)} is not one of the options"
        return None
    if isinstance(current, tuple):
        if not isinstance(value, (list, tuple)) or len(value) != len(current):
            return f"expected {len(current)} numbers, got {_short(value)}"
        for item, now in zip(value, current):
            problem = _number_problem(item, whole=isinstance(now, int))
            if problem is not None:
                return problem
        return None
    return "this control takes no value from the browser"


def _number_problem(value: Any, *, whole: bool) -> str | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"expected a number, got {_short(value)}"
    if not math.isfinite(value):
        return f"expected a finite number, got {value}"
    if whole and not float(value).is_integer():
        return f"expected a whole number, got {value}"
    return None


def _clip(text: str) -> str:
    return text if len(text) <= MAX_DETAIL_CHARS else text[: MAX_DETAIL_CHARS - 3] + "..."


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


_HINTS: dict[type, dict[str, Any]] = {}


def _ill_typed(cls: type, mapping: dict[str, Any]) -> str | None:
    """The first field of the message ``mapping`` (decoded msgpack, to become a
    ``cls``) whose value does not have the field's type (or is not a finite number),
    or ``None``. Checked before viser builds the message: its own conversion keeps
    values of the wrong type and prints a warning with values of the wrong shape."""
    hints = _HINTS.get(cls)
    if hints is None:
        every = typing.get_type_hints(cls)
        hints = _HINTS[cls] = {f.name: every[f.name] for f in dataclasses.fields(cast(Any, cls))}
    for name, hint in hints.items():
        if name not in mapping:
            continue  # a missing field: viser refuses the message itself
        value = mapping[name]
        if name == "updates" and isinstance(value, dict):
            if not all(isinstance(key, str) for key in value):
                return "updates: keys must be text"
            continue  # the values are checked against the input they are for
        try:
            msgspec.convert(value, hint)
        except msgspec.ValidationError as error:
            return f"{name}: {error}"
        except TypeError:  # a type msgspec does not model: viser checks it itself
            continue
        if not _finite(value):
            return f"{name}: not a finite number"
    return None


def _finite(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, (list, tuple)):
        return all(_finite(item) for item in value)
    return True


def _valid_ip(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _is_loopback_ip(text: str) -> bool:
    """Whether ``text`` is a loopback address (an IPv4 one mapped into IPv6 included,
    as a dual-stack listener sees an IPv4 peer)."""
    try:
        ip = ipaddress.ip_address(text)
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return ip.ipv4_mapped.is_loopback
    return ip.is_loopback


def _peer(websocket: Any) -> tuple[str, int]:
    address = websocket.remote_address
    if isinstance(address, (tuple, list)) and len(address) >= 2:
        return str(address[0]), int(address[1])
    return str(address), 0


async def _close(websocket: Any, code: int, reason: str) -> None:
    """Close ``websocket`` and discard what it had queued; raises ``ConnectionClosed``
    (viser's connection handler then tears the socket down)."""
    await websocket.close(code, reason)
    while True:
        await websocket.recv()


async def _guarded_consumer(
    websocket: Any, handle_message: Callable[[Any], None], message_class: type
) -> None:
    for guard in list(_GUARDS):
        for client_id, connection in list(guard._websock._live_connections.items()):
            if connection is websocket:
                dispatch = _guarded_dispatch(guard, client_id)
                await guard.consume(websocket, client_id, message_class, dispatch)
                return
    assert _ORIGINAL_CONSUMER is not None
    await _ORIGINAL_CONSUMER(websocket, handle_message, message_class)


def _guard_of(websocket: Any, client_id: int) -> ConsoleGuard | None:
    for guard in list(_GUARDS):
        if guard._websock._live_connections.get(client_id) is websocket:
            return guard
    return None


async def _guarded_producer(
    websocket: Any, buffer: Any, client_id: int, backlog_done_message: Any = None
) -> None:
    """viser's producer for ``buffer``, after the guard's checks: nothing for a socket
    of a foreign origin (its consumer closes it), and the shared scene only once the
    socket is admitted. Its sends are metered (``LinkMeter``)."""
    assert _ORIGINAL_PRODUCER is not None
    guard = _guard_of(websocket, client_id)
    if guard is not None:
        if guard.closing or guard.origin_problem(websocket) is not None:
            return
        if buffer is guard._websock._broadcast_buffer:
            await guard._wait_admitted(client_id)
        websocket = guard.metered(client_id, websocket)
    await _ORIGINAL_PRODUCER(
        websocket, buffer, client_id, backlog_done_message=backlog_done_message
    )


def _guarded_dispatch(guard: ConsoleGuard, client_id: int) -> Callable[[Any], None]:
    """viser's dispatch of one message (the server's handlers and the socket's own,
    each in a task, as viser does), with each handler's exceptions caught."""
    loop = asyncio.get_running_loop()

    def start(call: Coroutine[Any, Any, None]) -> None:
        task = loop.create_task(guard.run_handler(client_id, call))
        guard._tasks.add(task)  # the loop keeps only weak references to tasks
        task.add_done_callback(guard._tasks.discard)

    def dispatch(message: Any) -> None:
        start(guard._websock._handle_incoming_message(ClientId(client_id), message))
        connection = guard._connections.get(client_id)
        if connection is not None:
            start(connection._handle_incoming_message(ClientId(client_id), message))

    return dispatch


def _patch_viser() -> None:
    """Put the guard's consumer and producer in viser's place (once per process)."""
    global _ORIGINAL_CONSUMER, _ORIGINAL_PRODUCER
    if _ORIGINAL_CONSUMER is None:
        _ORIGINAL_CONSUMER = viser_infra._message_consumer
        viser_infra._message_consumer = _guarded_consumer  # type: ignore[assignment]
    if _ORIGINAL_PRODUCER is None:
        _ORIGINAL_PRODUCER = viser_infra._message_producer
        viser_infra._message_producer = _guarded_producer  # type: ignore[assignment]


def install_guard(server: viser.ViserServer, **limits: Any) -> ConsoleGuard:
    """Put a ``ConsoleGuard`` in front of ``server``'s handlers (``limits``: the
    guard's keyword arguments). Sockets opened before this are not guarded: call it
    right after making the server."""
    with _INSTALL_LOCK:
        _patch_viser()
        guard = ConsoleGuard(server, **limits)
    # viser listens from its constructor on: a socket that connected before the guard
    # was there is read by viser's own consumer. Cut it (browsers reconnect by themselves).
    guard.abort_sockets(only_unknown=True)
    return guard


def is_installed() -> bool:
    """Whether viser's socket reader and writer are the guard's (for the upgrade test)."""
    return (
        viser_infra._message_consumer is _guarded_consumer
        and viser_infra._message_producer is _guarded_producer
    )
