"""A raw websocket client that speaks viser 1.1.1's protocol as a browser does (no browser).

What it does, checked against the installed viser (``viser/infra/_infra.py``,
``viser/infra/_messages.py``, ``viser/_messages.py`` and the browser's
``client/src/WebsocketClientWorker.ts`` / ``BinaryMessageDecode.ts``):

* **Handshake:** websocket subprotocol ``viser-v{viser.__version__}``. Any other version is
  closed by the server with code 1002.
* **Registration:** the server counts a client as connected (``get_clients()``,
  ``on_client_connect``) only after its first ``ViewerCameraMessage``. The client sends
  one on connect, as the browser does. The server handles a connection's messages in
  order and registers the client before any later message is dispatched, so a message
  sent right after connecting already comes from a registered client. The server sends
  nothing back for the registration: ``ReplayDoneMessage`` may come before it, so a test
  that needs ``on_client_connect`` to have run must wait for that on the server side.
* **Server to client**, one websocket binary frame per window of messages::

      [u64 LE  size of the msgpack payload, uncompressed]
      [u64 LE  size of the zstd-compressed msgpack payload]
      [zstd(msgpack({"messages": [...], "timestampSec": float,
                     "binaryBufferLengths": [...]}))]
      [each binary buffer, 8-byte aligned from the start of the frame]

  Every message is a dict with a ``"type"`` key (the dataclass name in
  ``viser._messages``). numpy arrays inside it are placeholders
  ``{"__binary_index": i, "dtype": "<f2"}`` that point into the buffers. The arrays are
  flat: a (N, 3) point array arrives as 3N values. ``timestampSec`` is the server's
  ``time.perf_counter()`` while it encoded the window (before msgpack and zstd). On
  Linux that clock is ``CLOCK_MONOTONIC``, the same clock in every process on the host.
* **Client to server:** plain msgpack of the message dict (``Message.as_serializable_dict()``
  with arrays inlined as bytes). That is what the browser's ``msgpack.encode`` sends and
  what ``Message.deserialize`` reads.

Typical use in a test::

    with ViserWireClient(server.get_port()) as client:
        client.wait_replay_done()
        button = client.gui_id("Start", kind="GuiButtonMessage")
        client.click_button(button)

Times: ``received_s`` is ``time.time()`` (s, wall clock); ``received_perf_s`` is
``time.perf_counter()`` (s). Sizes are bytes.
"""

from __future__ import annotations

import dataclasses
import ssl
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, Literal

import msgspec.msgpack
import numpy as np
import viser
import websockets.exceptions
import websockets.sync.client
import zstandard
from viser import _messages
from websockets.typing import Subprotocol

Decode = Literal["full", "headers", "none"]
"""How much of each incoming frame to decode:

* ``"full"``: the messages and, for each array placeholder, a read-only numpy view
  of its buffer (flat, the placeholder's dtype);
* ``"headers"``: the messages with the placeholders left as they are (cheap: the
  msgpack part of a frame is small, the arrays are never touched);
* ``"none"``: nothing; only the frame's size and receive time are recorded.
"""

SUBPROTOCOL = f"viser-v{viser.__version__}"
"""The subprotocol the browser client of the installed viser sends."""

_MESSAGE_CLASSES: dict[str, type[_messages.Message]] = {
    cls.__name__: cls for cls in _messages.Message.get_subclasses()
}
"""viser's message dataclasses by wire type name."""


def is_placeholder(value: object) -> bool:
    """Whether ``value`` is a binary-array placeholder of the wire format."""
    return isinstance(value, dict) and "__binary_index" in value and "dtype" in value


@dataclasses.dataclass(frozen=True)
class WireFrame:
    """One websocket frame received from the server (one window of messages)."""

    index: int
    """Position of the frame in this connection, from 0."""
    nbytes: int
    """Size of the whole frame on the wire (without websocket framing), bytes."""
    received_s: float
    """``time.time()`` when the client had the whole frame, s."""
    received_perf_s: float
    """``time.perf_counter()`` when the client had the whole frame, s."""
    server_perf_s: float | None
    """The server's ``time.perf_counter()`` while it encoded the frame (``timestampSec``),
    s; ``None`` with ``decode="none"``."""
    message_types: tuple[str, ...]
    """Wire type names of the messages in the frame, in order (empty with ``"none"``)."""
    buffer_nbytes: tuple[int, ...]
    """Size of each binary buffer (``binaryBufferLengths``), bytes."""
    msgpack_nbytes: int
    """Size of the compressed msgpack part, bytes (0 with ``"none"``)."""


@dataclasses.dataclass(frozen=True)
class WireMessage:
    """One decoded server-to-client message."""

    type: str
    """Wire type name, e.g. ``"SceneNodeUpdateMessage"``."""
    data: dict[str, Any]
    """The message's fields (``"type"`` removed). Arrays are numpy views with
    ``decode="full"``, placeholders with ``"headers"``."""
    frame: WireFrame
    """The frame that carried it (its receive time and size)."""

    def buffer_nbytes(self, placeholder: Mapping[str, Any]) -> int:
        """Size of the array a placeholder in this message stands for, bytes."""
        return self.frame.buffer_nbytes[int(placeholder["__binary_index"])]


def tls_client_context(cafile: str | None = None) -> ssl.SSLContext:
    """A client context for ``wss://`` (trusting ``cafile``, or the system's CAs), at
    most TLS 1.2.

    websockets' threaded client starts its reader thread before it writes the upgrade
    request, so one SSL object is read and written from two threads at once. Under TLS
    1.3 the server's session tickets arrive after the TLS handshake, while the request
    is being written, and under load the request was sometimes never sent: the
    handshake hung (seen here through nginx: 597 bytes sent, the TLS handshake alone;
    websockets issue 1387 reports the same timeout). TLS 1.2 sends nothing after its
    handshake. The proxy offers both; Chromium's tests cover 1.3.
    """
    context = ssl.create_default_context(cafile=cafile)
    context.maximum_version = ssl.TLSVersion.TLSv1_2
    return context


class ViserWireClient:
    """A viser client on a raw websocket, with a receiver thread.

    ``target`` is a port on 127.0.0.1 or a ``ws://`` URL. ``decode`` says how much of
    each frame to decode (``Decode``); ``keep_messages`` whether to keep every
    decoded message in ``messages`` (a long stream of clouds with ``"full"`` keeps
    every array alive: turn it off or use ``"headers"`` for long runs). ``on_frame``
    is called in the receiver thread with each frame and its decoded messages (an
    empty list with ``"none"``); keep it quick. ``subprotocol`` overrides the version
    the client claims and ``send_initial_camera=False`` connects without
    registering, for tests of the server's handshake. ``source_ip`` binds this end to
    that address (any of 127.0.0.0/8 reaches a server on 127.0.0.1: a browser on
    another machine, as far as the server can tell).

    Connects on construction (``open_timeout_s``, s); ``close()`` or use it as a
    context manager.
    """

    def __init__(
        self,
        target: int | str,
        *,
        decode: Decode = "full",
        keep_messages: bool = True,
        on_frame: Callable[[WireFrame, list[WireMessage]], None] | None = None,
        subprotocol: str = SUBPROTOCOL,
        send_initial_camera: bool = True,
        open_timeout_s: float = 60.0,
        source_ip: str | None = None,
        origin: str | None = None,
        headers: Mapping[str, str] | Sequence[tuple[str, str]] | None = None,
        ssl_context: Any = None,
        local_storage: dict[str, str] | None = None,
    ) -> None:
        """``origin``: the ``Origin`` header a browser sends (``None``: none, as a script).
        ``headers``: more handshake headers (pairs may repeat a name). ``ssl_context``: for ``wss://``.
        ``local_storage``: the browser's local storage (viser's keys, unprefixed),
        which the client reads and writes as the server asks, as a browser does."""
        self.url = target if isinstance(target, str) else f"ws://127.0.0.1:{target}"
        self.local_storage: dict[str, str] = local_storage if local_storage is not None else {}
        self.decode: Decode = decode
        self.keep_messages = keep_messages
        self.on_frame = on_frame
        self.frames: list[WireFrame] = []
        """Every frame received, in order (always kept; they are small)."""
        self.messages: list[WireMessage] = []
        """Every decoded message, in order (when ``keep_messages``)."""
        self.bytes_received = 0
        """Total size of the frames received, bytes."""
        self.entities: dict[str, dict[str, WireMessage]] = {}
        """The entities the server has told this client about and not removed, by
        entity type (``"gui"``, ``"scene"``, ``"modal"``, ``"notification"``, ...)
        and id (uuid, or node name for the scene): the create message. A scene
        name shown in two scopes keeps the latest variant (see ``data["owner"]``)."""
        self.replay_done = threading.Event()
        """Set when ``ReplayDoneMessage`` arrives: the replay of the server's state
        has ended and what follows is live."""
        self.closed = threading.Event()
        """Set when the connection has ended, for whatever reason."""
        self.close_code: int | None = None
        self.close_reason: str | None = None
        self.error: BaseException | None = None
        """An exception that ended the receiver thread (not a normal close)."""
        self._decompressor = zstandard.ZstdDecompressor()
        self._lock = threading.Condition()
        self.sent = 0
        """Frames sent so far."""
        extra: dict[str, Any] = {}
        if source_ip is not None:
            extra["source_address"] = (source_ip, 0)
        if origin is not None:
            extra["origin"] = origin
        if headers:
            extra["additional_headers"] = (
                headers if isinstance(headers, Sequence) else dict(headers)
            )
        if ssl_context is not None:
            extra["ssl"] = ssl_context
        self._ws = websockets.sync.client.connect(
            self.url,
            subprotocols=[Subprotocol(subprotocol)],
            max_size=None,
            compression=None,  # viser's server turns compression off
            proxy=None,  # websockets would otherwise honour http(s)_proxy for loopback
            open_timeout=open_timeout_s,
            ping_interval=None,  # a browser never pings; it only answers the server's
            **extra,
        )
        self._thread = threading.Thread(
            target=self._receive_loop, name=f"viser-wire {self.url}", daemon=True
        )
        self._thread.start()
        if send_initial_camera:
            try:
                self.send_camera()
            except websockets.exceptions.ConnectionClosed:
                pass  # refused at once (a version mismatch): ``closed`` and ``close_code`` say so

    # -- lifecycle -----------------------------------------------------------------------

    def __enter__(self) -> ViserWireClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self, timeout_s: float = 5.0) -> None:
        """Close the connection and wait for the receiver thread (``timeout_s``, s)."""
        try:
            self._ws.close()
        finally:
            self._thread.join(timeout=timeout_s)

    def wait_replay_done(self, timeout_s: float = 60.0) -> None:
        """Wait until the server has replayed its state (``timeout_s``, s)."""
        if not self.replay_done.wait(timeout_s):
            raise TimeoutError(f"no ReplayDoneMessage from {self.url} within {timeout_s} s")

    # -- receiving -----------------------------------------------------------------------

    def _receive_loop(self) -> None:
        try:
            while True:
                data = self._ws.recv()
                received_perf_s = time.perf_counter()
                received_s = time.time()
                if isinstance(data, str):  # viser never sends text; keep the size only
                    data = data.encode()
                self._handle(data, received_s, received_perf_s)
        except websockets.exceptions.ConnectionClosed as closed:
            if closed.rcvd is not None:
                self.close_code, self.close_reason = closed.rcvd.code, closed.rcvd.reason
        except BaseException as error:  # a decoding bug: keep it for the test to see
            self.error = error
        finally:
            self.closed.set()
            with self._lock:
                self._lock.notify_all()

    def _handle(self, data: bytes, received_s: float, received_perf_s: float) -> None:
        decoded: list[WireMessage] = []
        if self.decode == "none":
            frame = WireFrame(
                index=len(self.frames),
                nbytes=len(data),
                received_s=received_s,
                received_perf_s=received_perf_s,
                server_perf_s=None,
                message_types=(),
                buffer_nbytes=(),
                msgpack_nbytes=0,
            )
            payload: dict[str, Any] = {"messages": []}
        else:
            raw_size = int.from_bytes(data[0:8], "little")
            zlen = int.from_bytes(data[8:16], "little")
            inner = self._decompressor.decompress(data[16 : 16 + zlen], max_output_size=raw_size)
            payload = msgspec.msgpack.decode(inner)
            lengths = tuple(int(n) for n in payload.get("binaryBufferLengths", ()))
            frame = WireFrame(
                index=len(self.frames),
                nbytes=len(data),
                received_s=received_s,
                received_perf_s=received_perf_s,
                server_perf_s=float(payload.get("timestampSec", float("nan"))),
                message_types=tuple(str(m.get("type")) for m in payload["messages"]),
                buffer_nbytes=lengths,
                msgpack_nbytes=zlen,
            )
            arrays: list[np.ndarray] | None = None
            if self.decode == "full":
                arrays = _buffer_views(data, 16 + zlen, lengths)
            for raw in payload["messages"]:
                kind = str(raw.pop("type"))
                fields = _resolve(raw, arrays) if arrays is not None else raw
                decoded.append(WireMessage(kind, fields, frame))
        with self._lock:
            self.frames.append(frame)
            self.bytes_received += frame.nbytes
            for message in decoded:
                self._track(message)
                if self.keep_messages:
                    self.messages.append(message)
            self._lock.notify_all()
        for message in decoded:
            self._answer_local_storage(message)
        if self.on_frame is not None:
            self.on_frame(frame, decoded)

    def _answer_local_storage(self, message: WireMessage) -> None:
        data = message.data
        if message.type == "LocalStorageSetItemMessage":
            self.local_storage[str(data["key"])] = str(data["value"])
        elif message.type == "LocalStorageRemoveItemMessage":
            self.local_storage.pop(str(data["key"]), None)
        elif message.type == "LocalStorageGetItemRequestMessage":
            try:
                self.send(
                    _messages.LocalStorageGetItemResponseMessage(
                        value=self.local_storage.get(str(data["key"])),
                        error=None,
                        request_uuid=str(data["request_uuid"]),
                    )
                )
            except websockets.exceptions.ConnectionClosed:
                pass

    def _track(self, message: WireMessage) -> None:
        if message.type == "ReplayDoneMessage":
            self.replay_done.set()
            return
        cls = _MESSAGE_CLASSES.get(message.type)
        if cls is None or cls.entity_type is None or cls.entity_id_field is None:
            return
        entity_id = message.data.get(cls.entity_id_field)
        if not isinstance(entity_id, str):
            return
        known = self.entities.setdefault(cls.entity_type, {})
        if cls.lifecycle_phase == "create":
            known[entity_id] = message
        elif cls.lifecycle_phase == "remove":
            known.pop(entity_id, None)

    # -- what the client was told --------------------------------------------------------

    @property
    def gui_ids(self) -> set[str]:
        """uuids of the GUI components (folders, buttons, sliders, markdown, ...) this
        client has been given and not told to remove."""
        with self._lock:
            return set(self.entities.get("gui", {}))

    @property
    def scene_names(self) -> set[str]:
        """Names of the scene nodes this client has been given and not told to remove."""
        with self._lock:
            return set(self.entities.get("scene", {}))

    def gui_component(self, uuid: str) -> WireMessage:
        """The create message of GUI component ``uuid`` (``KeyError`` if never given)."""
        with self._lock:
            return self.entities.get("gui", {})[uuid]

    def gui_id(self, label: str, *, kind: str | None = None) -> str:
        """uuid of the one GUI component with ``props["label"] == label`` (and wire type
        ``kind``, e.g. ``"GuiButtonMessage"``, if given); ``KeyError`` if there is none
        and ``LookupError`` if there are several."""
        with self._lock:
            found = [
                uuid
                for uuid, message in self.entities.get("gui", {}).items()
                if message.data.get("props", {}).get("label") == label
                and (kind is None or message.type == kind)
            ]
        if not found:
            raise KeyError(f"no GUI component labelled {label!r} ({kind or 'any kind'})")
        if len(found) > 1:
            raise LookupError(f"{len(found)} GUI components labelled {label!r}")
        return found[0]

    def messages_of(self, kind: str) -> list[WireMessage]:
        """The kept messages of wire type ``kind``, in order."""
        with self._lock:
            return [m for m in self.messages if m.type == kind]

    def wait_for(
        self,
        predicate: Callable[[WireMessage], bool],
        *,
        timeout_s: float = 10.0,
        since: int = 0,
    ) -> WireMessage:
        """The first kept message from index ``since`` on that satisfies ``predicate``,
        waiting up to ``timeout_s`` (s) for it. Needs ``keep_messages``."""
        if not self.keep_messages:
            raise RuntimeError("wait_for needs keep_messages=True")
        deadline = time.monotonic() + timeout_s
        index = since
        with self._lock:
            while True:
                while index < len(self.messages):
                    message = self.messages[index]
                    index += 1
                    if predicate(message):
                        return message
                left = deadline - time.monotonic()
                if left <= 0 or self.closed.is_set():
                    raise TimeoutError(f"no matching message from {self.url} in {timeout_s} s")
                self._lock.wait(left)

    def wait_for_type(
        self,
        kind: str,
        predicate: Callable[[WireMessage], bool] | None = None,
        *,
        timeout_s: float = 10.0,
        since: int = 0,
    ) -> WireMessage:
        """``wait_for`` a message of wire type ``kind`` (and ``predicate``)."""
        return self.wait_for(
            lambda m: m.type == kind and (predicate is None or predicate(m)),
            timeout_s=timeout_s,
            since=since,
        )

    # -- sending -------------------------------------------------------------------------

    def send(self, message: _messages.Message) -> None:
        """Send one of viser's message dataclasses, serialised as the browser does."""
        self.send_raw(message.as_serializable_dict())

    def send_raw(self, mapping: Mapping[str, Any]) -> None:
        """Send any mapping as a msgpack message (it should carry a ``"type"``); for
        messages viser has no dataclass for, or fields it would not allow."""
        self.send_bytes(msgspec.msgpack.encode(dict(mapping)))

    def send_bytes(self, data: bytes) -> None:
        """Send raw bytes as one binary websocket frame."""
        self._ws.send(data)
        self.sent += 1

    def send_text(self, text: str) -> None:
        """Send a text websocket frame (browsers of viser never do)."""
        self._ws.send(text)
        self.sent += 1

    @property
    def local_address(self) -> tuple[str, int]:
        """This end of the socket: (IP, TCP port), as the server sees it."""
        host, port = self._ws.socket.getsockname()[:2]
        return str(host), int(port)

    def send_camera(
        self,
        *,
        position: Sequence[float] = (0.0, -0.3, 0.25),
        wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
        look_at: Sequence[float] = (0.0, 0.0, 0.0),
        up_direction: Sequence[float] = (0.0, 0.0, 1.0),
        fov_rad: float = 0.8,
        near: float = 0.01,
        far: float = 1000.0,
        image_width: int = 1280,
        image_height: int = 720,
    ) -> None:
        """Send a ``ViewerCameraMessage`` (positions in the viewer's metres, ``wxyz`` a
        unit quaternion, OpenCV camera convention; image size in pixels). The first
        one registers the client."""
        self.send(
            _messages.ViewerCameraMessage(
                wxyz=_floats(wxyz, 4),  # type: ignore[arg-type]
                position=_floats(position, 3),  # type: ignore[arg-type]
                fov=float(fov_rad),
                near=float(near),
                far=float(far),
                image_height=int(image_height),
                image_width=int(image_width),
                look_at=_floats(look_at, 3),  # type: ignore[arg-type]
                up_direction=_floats(up_direction, 3),  # type: ignore[arg-type]
            )
        )

    def send_gui_update(self, uuid: str, updates: Mapping[str, Any]) -> None:
        """Send ``GuiUpdateMessage(uuid, updates)``: any GUI id, any property names and
        values (the browser only ever sends ``{"value": ...}``)."""
        self.send(_messages.GuiUpdateMessage(uuid=uuid, updates=dict(updates)))

    def click_button(self, uuid: str) -> None:
        """Press button ``uuid`` the way the browser does (``{"value": True}``)."""
        self.send_gui_update(uuid, {"value": True})

    def hold_button(self, uuid: str, frequency_hz: float) -> None:
        """Send one ``GuiButtonHoldMessage`` for button ``uuid`` at ``frequency_hz``."""
        self.send(_messages.GuiButtonHoldMessage(uuid=uuid, frequency=float(frequency_hz)))

    def scene_click(
        self,
        ray_origin: Sequence[float],
        ray_direction: Sequence[float],
        *,
        screen_pos: tuple[float, float] = (0.5, 0.5),
        modifier: _messages.KeyModifier | None = None,
    ) -> None:
        """A scene click (``ScenePointerMessage``, ``"click"``): the ray in world
        coordinates (viewer metres), the pixel as a 0–1 fraction, OpenCV convention."""
        self.send(
            _messages.ScenePointerMessage(
                event_type="click",
                ray_origin=_floats(ray_origin, 3),  # type: ignore[arg-type]
                ray_direction=_floats(ray_direction, 3),  # type: ignore[arg-type]
                screen_pos=((float(screen_pos[0]), float(screen_pos[1])),),
                modifier=modifier,
            )
        )

    def scene_rect_select(
        self,
        screen_min: tuple[float, float],
        screen_max: tuple[float, float],
        *,
        modifier: _messages.KeyModifier | None = None,
    ) -> None:
        """A rectangle selection (``ScenePointerMessage``, ``"rect-select"``), corners as
        0–1 screen fractions."""
        self.send(
            _messages.ScenePointerMessage(
                event_type="rect-select",
                ray_origin=None,
                ray_direction=None,
                screen_pos=(
                    (float(screen_min[0]), float(screen_min[1])),
                    (float(screen_max[0]), float(screen_max[1])),
                ),
                modifier=modifier,
            )
        )

    def node_click(
        self,
        name: str,
        *,
        ray_origin: Sequence[float] = (0.0, 0.0, 1.0),
        ray_direction: Sequence[float] = (0.0, 0.0, -1.0),
        screen_pos: tuple[float, float] = (0.5, 0.5),
        instance_index: int | None = None,
        modifier: _messages.KeyModifier | None = None,
        owner: str = "",
    ) -> None:
        """A click on scene node ``name`` (``SceneNodeClickMessage``); ``owner`` is the
        clicked variant's scope (``""``: the shared ``server.scene``)."""
        self.send(
            _messages.SceneNodeClickMessage(
                name=name,
                instance_index=instance_index,
                ray_origin=_floats(ray_origin, 3),  # type: ignore[arg-type]
                ray_direction=_floats(ray_direction, 3),  # type: ignore[arg-type]
                screen_pos=(float(screen_pos[0]), float(screen_pos[1])),
                modifier=modifier,
                owner=owner,
            )
        )

    def transform_controls_update(
        self,
        name: str,
        *,
        wxyz: Sequence[float],
        position: Sequence[float],
        owner: str = "",
    ) -> None:
        """Move transform gizmo ``name`` to a pose (viewer metres, parent frame), as a
        drag in the browser does. The browser enforces the gizmo's limits; this does
        not."""
        self.send(
            _messages.TransformControlsUpdateMessage(
                name=name,
                wxyz=_floats(wxyz, 4),  # type: ignore[arg-type]
                position=_floats(position, 3),  # type: ignore[arg-type]
                owner=owner,
            )
        )

    def request_share_url(self) -> None:
        """Ask the server for a public share tunnel (``ShareUrlRequest``), as the share
        button does."""
        self.send(_messages.ShareUrlRequest())


def _floats(values: Sequence[float], n: int) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if len(out) != n:
        raise ValueError(f"expected {n} values, got {len(out)}")
    return out


def _buffer_views(data: bytes, start: int, lengths: Sequence[int]) -> list[np.ndarray]:
    """Byte views of the binary buffers of a frame (8-byte aligned from the frame start,
    as ``viser.infra._infra._append_aligned_buffers`` lays them out)."""
    view = memoryview(data)
    views: list[np.ndarray] = []
    offset = start
    for length in lengths:
        offset += (8 - offset % 8) % 8
        views.append(np.frombuffer(view[offset : offset + length], dtype=np.uint8))
        offset += length
    if offset != len(data):
        raise ValueError(f"frame has {len(data)} bytes, buffers end at {offset}")
    return views


def _resolve(value: Any, arrays: list[np.ndarray]) -> Any:
    """``value`` with every placeholder replaced by a numpy view of its buffer."""
    if isinstance(value, dict):
        if is_placeholder(value):
            raw = arrays[int(value["__binary_index"])]
            return raw.view(np.dtype(value["dtype"]))
        return {k: _resolve(v, arrays) for k, v in value.items()}
    if isinstance(value, list):
        return [_resolve(v, arrays) for v in value]
    return value


def iter_placeholders(value: Any) -> Iterator[dict[str, Any]]:
    """Every binary placeholder inside a ``"headers"``-decoded message's data."""
    if isinstance(value, dict):
        if is_placeholder(value):
            yield value
            return
        for v in value.values():
            yield from iter_placeholders(v)
    elif isinstance(value, list):
        for v in value:
            yield from iter_placeholders(v)
