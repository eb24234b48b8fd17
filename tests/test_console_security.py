"""Observers cannot command the bench: a second process speaking viser's websocket
protocol (``tests/viser_wire.py``, no browser) attacks a console on the simulated bench
while a legitimate operator (also on the wire) has drawn an ROI and has a plan ready.

The attackers are a registered observer (it sent the initial camera message, so the
console gave it a view and a login panel), an unregistered connection (it never did,
so viser never made it a client) and a third browser that knows the token. They are
told the uuids of the operator's controls, the operator's scene scope and the token:
the worst case. They forge clicks and holds on every operator control (the removed
login controls too), out-of-range and wrong-typed values, overwrites of handle
internals (``update_cb``, ``disabled``, ``visible``, ...), scene clicks and rectangle
selections, node clicks, wrong and right tokens, share-tunnel requests, malformed and
unknown messages and garbage frames. Nothing may be dispatched: no job, no motion, no
change to the operator's drawing, parameters or role, no tunnel; the server keeps
serving and the operator can still run and E-stop.

Every forged channel is shown to work where it can be seen: wrong tokens sent through
the observer's own login panel are counted by the server and answered, a forged colour
class reaches the observer's own view (and is ignored), a share request is refused and
logged once per request, and a click on the observer's own probe marker selects it.

This file is also the attacker's program: ``python tests/test_console_security.py``
reads JSON commands on stdin and answers on stdout. That side imports only the wire
client (no ``app`` code): it knows the protocol, nothing of the console's internals.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec.msgpack
import pytest
from viser_wire import ViserWireClient, WireMessage

if TYPE_CHECKING:
    from app.console.app import ConsoleApp
    from app.console.operator import OperatorPanel

pytestmark = [
    # One worker: its tests read one attack, in order, on one console.
    pytest.mark.xdist_group("console_security"),
    # views built for browsers that already left (the vanishing-browser tests)
    pytest.mark.filterwarnings("ignore:Queued a .* on a closed connection:UserWarning"),
]
ROOT = Path(__file__).resolve().parents[1]
MM = 0.001
ROI_CENTRE_MM = (100.0, 100.0)
ROI_RADIUS_MM = 9.0
MAX_ATTEMPTS = 5  # app.console.roles.MAX_ATTEMPTS (the attacker side does not import it)
FINAL = ("completed", "failed", "cancelled", "interrupted")
OBSERVER_TAG = (0.0123, -0.0456, 0.0789)
"""Camera position (m) the observer registers with, so the test can find its client."""
ROGUE_TAG = (0.0321, -0.0654, 0.0987)
REPLY = "ATTACKER "
"""Prefix of the attacker's answer lines on stdout."""

BUTTONS = (
    "estop_button",
    "home_button",
    "calibrate_button",
    "run_button",
    "close_button",
    "undo_button",
    "clear_button",
    "pause_button",
    "resume_button",
    "cancel_button",
)
"""The operator panel's buttons (attribute names of ``OperatorPanel``)."""
INPUTS = {
    "draw_active": "checkbox",
    "mode": "dropdown",
    "kind": "dropdown",
    "n_spokes": "number",
    "spoke_step": "number",
    "margin": "number",
    "raster_step": "number",
    "spacing": "number",
    "offset": "number",
    "label": "text",
    "depth_limit": "number",
    "force_threshold": "number",
    "feed": "number",
}
"""The operator panel's inputs and their kind."""
DISPLAYS = ("drawing_status", "preview_text")
"""The operator panel's markdown (not inputs: viser ignores updates to them)."""


# -- the attacker (its own process; the wire client only) ---------------------------------

FORGED_VALUES: dict[str, list[Any]] = {
    "button": [True, False, 1, "go", None],
    "number": [1e9, -1e9, 0, 999, "12", "abc", None, True, [1, 2], {"x": 1}, math.nan, math.inf],
    "dropdown": ["raster", "polyline", "single", "box", "spokes; rm -rf /", "", 3, None],
    "checkbox": [False, True, 0, "no", None],
    "text": ["hacked", "x" * 5000, 7, None, ["a"]],
}
"""Values forged for each kind of operator control: out of range, wrong type, and valid
but different (the ones that would change something if they got through)."""
INTERNALS: list[dict[str, Any]] = [
    {"update_cb": []},
    {"disabled": False},
    {"disabled": True},
    {"visible": True},
    {"visible": False},
    {"removed": True},
    {"sync_cb": None},
    {"is_button": False},
    {"hold_cbs_from_freq": {}},
    {"value": True, "update_cb": []},
    {"min": -1e9, "max": 1e9},
    {"options": ["evil"]},
    {"content": "pwned"},
]
"""Overwrites of a handle's internal state and props (viser applies any attribute name
of the handle's state that a client sends)."""
HOLD_HZ = (0.0, 1.0, 10.0, 30.0, 60.0)


def _label(message: WireMessage) -> object:
    return message.data.get("props", {}).get("label")


def _notification_after(
    client: ViserWireClient, since: int, title: str, timeout_s: float = 30.0
) -> str:
    """The body of the first notification titled ``title`` from message ``since`` on."""
    message = client.wait_for_type(
        "NotificationShowMessage",
        lambda m: m.data["props"]["title"] == title,
        since=since,
        timeout_s=timeout_s,
    )
    return str(message.data["props"]["body"])


class _Attacker:
    """The attacker's connections and moves; each public method is one command."""

    def __init__(self) -> None:
        self.clients: list[ViserWireClient] = []
        self.observer: ViserWireClient | None = None
        self.stranger: ViserWireClient | None = None
        self.rogue: ViserWireClient | None = None

    def _connect(self, port: int, tag: tuple[float, ...] | None) -> ViserWireClient:
        client = ViserWireClient(port, decode="headers", send_initial_camera=False)
        if tag is not None:
            client.send_camera(position=tag)
        self.clients.append(client)
        client.wait_replay_done(timeout_s=30.0)
        return client

    def connect(self, port: int) -> dict[str, Any]:
        """A registered observer and a connection that never registers."""
        self.observer = self._connect(port, OBSERVER_TAG)
        self.stranger = self._connect(port, None)
        for label in ("Become operator", "Colour by"):  # built by the connect callbacks
            self.observer.wait_for(lambda m, label=label: _label(m) == label, timeout_s=30.0)
        dropdown = self.observer.gui_component(self.observer.gui_id("Colour by"))
        return {
            "observer_gui_ids": sorted(self.observer.gui_ids),
            "stranger_gui_ids": sorted(self.stranger.gui_ids),
            "observer_labels": sorted(
                str(_label(self.observer.gui_component(u))) for u in self.observer.gui_ids
            ),
            "stranger_labels": sorted(
                str(_label(self.stranger.gui_component(u))) for u in self.stranger.gui_ids
            ),
            "classes": list(dropdown.data["props"]["options"]),
        }

    def _forge_everything(self, client: ViserWireClient, targets: dict[str, Any]) -> None:
        """Every forged GUI and scene message against the operator, from ``client``."""
        buttons: dict[str, str] = targets["buttons"]
        inputs: dict[str, list[str]] = targets["inputs"]
        for uuid in buttons.values():
            for value in FORGED_VALUES["button"]:
                client.send_gui_update(uuid, {"value": value})
            for hz in HOLD_HZ:
                client.hold_button(uuid, hz)
        for uuid, kind in inputs.values():
            for value in FORGED_VALUES[kind]:
                client.send_gui_update(uuid, {"value": value})
        every = [*buttons.values(), *(u for u, _ in inputs.values()), *targets["others"]]
        for uuid in [*every, *targets["removed"].values()]:
            for updates in INTERNALS:
                client.send_gui_update(uuid, updates)
        # the operator's login controls were removed when it logged in: the token again
        client.send_gui_update(targets["removed"]["field"], {"value": targets["token"]})
        client.click_button(targets["removed"]["button"])
        for uuid in buttons.values():  # and the clicks once more, after the overwrites
            client.click_button(uuid)

        # scene: clicks on the sample (inside and outside the ROI), rectangle selections
        for dx in (-12.0, -4.0, 0.0, 5.0, 13.0):
            for dy in (-11.0, 0.0, 6.0):
                origin = ((ROI_CENTRE_MM[0] + dx) * MM, (ROI_CENTRE_MM[1] + dy) * MM, 0.3)
                for modifier in (None, "shift", "cmd/ctrl", "alt"):
                    client.scene_click(origin, (0.0, 0.0, -1.0), modifier=modifier)
        for modifier in (None, "shift", "cmd/ctrl"):
            client.scene_rect_select((0.2, 0.2), (0.8, 0.8), modifier=modifier)
            client.scene_rect_select((0.45, 0.45), (0.55, 0.55), modifier=modifier)
        client.send_raw(  # a click without a ray
            {
                "type": "ScenePointerMessage",
                "event_type": "click",
                "ray_origin": None,
                "ray_direction": None,
                "screen_pos": [[0.5, 0.5]],
                "modifier": None,
            }
        )
        owners = ("", targets["operator_owner"], "999")
        for name in (
            "/stage/probes",
            "/stage/drawing/vertices",
            "/stage/preview",
            "/stage/plan",
            "/stage/cloud",
        ):
            for owner in owners:
                for index in (None, 0, -1, 10**6):
                    client.node_click(name, instance_index=index, owner=owner)
        for owner in owners:
            client.transform_controls_update(
                "/stage/tool", wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.1, 0.1, 0.0), owner=owner
            )
        client.send_raw({"type": "ShareUrlDisconnect"})
        client.request_share_url()  # last: its refusal tells the test this was all handled

    def attack(self, targets: dict[str, Any]) -> dict[str, Any]:
        """Everything against the operator, then the observer's own controls, then logins."""
        assert self.observer is not None and self.stranger is not None
        observer, token = self.observer, targets["token"]
        share_requests = 0
        for client in (observer, self.stranger):
            self._forge_everything(client, targets)
            share_requests += 1

        # the observer's own view: a valid class is applied, a forged one is not
        dropdown = observer.gui_id("Colour by")
        valid = targets["valid_class"]
        since = len(observer.messages)
        observer.send_gui_update(dropdown, {"value": valid})
        observer.wait_for_type(
            "GuiUpdateMessage",
            lambda m: f"P({valid})" in str(m.data.get("updates", {}).get("content", "")),
            since=since,
            timeout_s=30.0,
        )
        since = len(observer.messages)
        for forged in (42, targets["forged_class"]):
            observer.send_gui_update(dropdown, {"value": forged})
        _notification_after(observer, since, "Refused")
        observer_refused = [
            str(m.data["props"]["body"])
            for m in observer.messages_of("NotificationShowMessage")[0:]
            if m.data["props"]["title"] == "Refused"
        ]

        # wrong tokens through the observer's own login panel, one at a time
        field_uuid = observer.gui_id("Operator token")
        button_uuid = observer.gui_id("Become operator")
        refusals = []
        for attempt in [*(f"wrong-token-{k:02d}-xxxxxx" for k in range(MAX_ATTEMPTS)), token]:
            since = len(observer.messages)
            observer.send_gui_update(field_uuid, {"value": attempt})
            observer.click_button(button_uuid)
            refusals.append(_notification_after(observer, since, "Not the operator"))

        # a third browser (a new socket from the same address) with the right token
        rogue = self.rogue = self._connect(targets["port"], ROGUE_TAG)
        rogue.wait_for(lambda m: _label(m) == "Become operator", timeout_s=30.0)
        rogue_refusal = self.rogue_login(token)["refusal"]
        rogue.request_share_url()
        share_requests += 1
        return {
            "refusals": refusals,
            "rogue_refusal": rogue_refusal,
            "observer_refused": observer_refused,
            "share_requests": share_requests,
            "still_open": [not c.closed.is_set() for c in (observer, self.stranger, rogue)],
            "observer_gui_ids": sorted(observer.gui_ids),
            "stranger_gui_ids": sorted(self.stranger.gui_ids),
            "rogue_gui_ids": sorted(rogue.gui_ids),
            "sent": self.sent(),
        }

    def sent(self) -> dict[str, list[int]]:
        """Each attacking socket's local port and how many frames it has sent."""
        sockets = {"observer": self.observer, "stranger": self.stranger, "rogue": self.rogue}
        return {
            name: [client.local_address[1], client.sent]
            for name, client in sockets.items()
            if client is not None and not client.closed.is_set()
        }

    def rogue_login(self, token: str) -> dict[str, Any]:
        """The rogue browser tries the right token through its own login panel."""
        rogue = self.rogue
        assert rogue is not None
        since = len(rogue.messages)
        rogue.send_gui_update(rogue.gui_id("Operator token"), {"value": token})
        rogue.click_button(rogue.gui_id("Become operator"))
        return {"refusal": _notification_after(rogue, since, "Not the operator")}

    def garbage(self, port: int) -> dict[str, Any]:
        """Malformed and unknown messages and garbage frames, each on its own
        connection (viser drops a connection whose frame it cannot decode)."""

        def nested(depth: int) -> Any:
            value: Any = "run"
            for _ in range(depth):
                value = [value]
            return value

        encode = msgspec.msgpack.encode
        cases: list[tuple[str, bytes | str]] = [
            ("not msgpack", b"\xc1\xc1\xc1 not msgpack"),
            ("empty frame", b""),
            ("a msgpack list", encode([1, 2, 3])),
            ("no type", encode({"uuid": "x", "updates": {"value": True}})),
            ("unknown type", encode({"type": "StartScanMessage", "plan": "everything"})),
            ("missing fields", encode({"type": "GuiUpdateMessage"})),
            (
                "extra fields",
                encode({"type": "GuiUpdateMessage", "uuid": "x", "updates": {}, "as": "admin"}),
            ),
            ("wrong field types", encode({"type": "GuiUpdateMessage", "uuid": 7, "updates": "go"})),
            ("server-to-client type", encode({"type": "RunJavascriptMessage", "source": "1"})),
            ("truncated", encode({"type": "GuiUpdateMessage", "uuid": "x", "updates": {}})[:-1]),
            (
                "deeply nested value",
                encode({"type": "GuiUpdateMessage", "uuid": "x", "updates": {"v": nested(200)}}),
            ),
            ("text frame", "hello, bench"),
            ("random bytes", bytes(range(256)) * 64),
        ]
        opened = []
        for k, (name, payload) in enumerate(cases):
            client = ViserWireClient(
                port, decode="none", keep_messages=False, send_initial_camera=k % 2 == 0
            )
            self.clients.append(client)
            if isinstance(payload, str):
                client._ws.send(payload)  # a text frame: the wire client only sends binary
            else:
                client.send_bytes(payload)
            opened.append((name, client))
        deadline = time.monotonic() + 3.0
        results = {}
        for name, client in opened:
            closed = client.closed.wait(max(0.0, deadline - time.monotonic()))
            results[name] = {"closed": closed, "code": client.close_code}
            client.close()
        return {"cases": results}

    def vanish(self, port: int, n: int) -> dict[str, Any]:
        """``n`` browsers that register and leave at once (a reload storm)."""
        for _ in range(n):
            client = ViserWireClient(port, decode="none", keep_messages=False)
            client.close()
        return {"vanished": n}

    def after_estop(self, targets: dict[str, Any]) -> dict[str, Any]:
        """With the alarm latched: forged Home/Run/Resume/..., and clicks on the probe
        markers (the operator's and the observer's own)."""
        assert self.observer is not None and self.stranger is not None
        for client in (self.observer, self.stranger):
            for uuid in targets["buttons"].values():
                client.click_button(uuid)
                client.hold_button(uuid, 10.0)
                client.send_gui_update(uuid, {"update_cb": []})
                client.click_button(uuid)
            for owner in ("", targets["operator_owner"]):
                client.node_click("/stage/probes", instance_index=0, owner=owner)
        self.observer.wait_for(lambda m: m.data.get("name") == "/stage/probes", timeout_s=30.0)
        own = self.observer.entities["scene"]["/stage/probes"].data["owner"]
        self.observer.node_click("/stage/probes", instance_index=0, owner=own)
        return {"own_owner": own}

    def flood(self, port: int, login: bool) -> dict[str, Any]:
        """What hostile browsers can leave a console holding: wrong tokens and values,
        uploads to a text field, form-dirty messages from a socket that never
        registered, an oversized frame, a half-sent frame and a half-open handshake.
        The sockets stay open (but the oversized one)."""
        import socket

        from viser import _messages

        observer = self._connect(port, (0.5, 0.5, 0.5))
        labels = ("Become operator", "Colour by") if login else ("Colour by",)
        for label in labels:
            observer.wait_for(lambda m, label=label: _label(m) == label, timeout_s=60.0)
        target = observer.gui_id("Colour by")
        for value in (7, None, [1], math.nan, {"x": 1}):
            observer.send_gui_update(target, {"value": value})
        observer.send_gui_update(target, {"update_cb": []})
        observer.send_gui_update("no-such-uuid", {"value": 1})
        observer.send(
            _messages.FileTransferStartUpload(
                source_component_uuid=target,
                transfer_uuid="flood",
                filename="flood.bin",
                mime_type="application/octet-stream",
                part_count=20,
                size_bytes=20 * 512 * 1024,
            )
        )
        for index in range(20):
            observer.send(
                _messages.FileTransferPart(
                    source_component_uuid=target,
                    transfer_uuid="flood",
                    part_index=index,
                    content=b"\xab" * (512 * 1024),
                )
            )
        stranger = self._connect(port, None)
        for k in range(100):
            stranger.send_raw({"type": "GuiFormDirtyMessage", "uuid": f"{k:04d}" + "x" * 100_000})
        big = ViserWireClient(port, decode="none", keep_messages=False)
        self.clients.append(big)
        big.send_bytes(b"\x00" * (2 * 1024 * 1024))
        big_closed = big.closed.wait(30.0)
        half_frame = ViserWireClient(port, decode="none", keep_messages=False)
        self.clients.append(half_frame)
        half_frame._ws.socket.sendall(b"\x82\xff")  # a masked binary frame, no length yet
        half_open = socket.create_connection(("127.0.0.1", port))
        half_open.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n")
        self._sockets = [*getattr(self, "_sockets", []), half_open]
        refusals = []
        if login:  # last: each answer shows the console handled what came before it
            field_uuid = observer.gui_id("Operator token")
            button_uuid = observer.gui_id("Become operator")
            for k in range(8):
                refusals.append(_try_token(observer, f"wrong-flood-{k:02d}-xxxxxxxx"))
            del field_uuid, button_uuid
        else:  # the console still serves a newcomer (Ctrl-C may catch it mid-flood)
            with ViserWireClient(port, decode="headers") as newcomer:
                newcomer.wait_replay_done(timeout_s=60.0)
        return {"big_closed": big_closed, "big_code": big.close_code, "refusals": refusals}

    def close(self) -> None:
        for client in self.clients:
            client.close(timeout_s=2.0)
        for sock in getattr(self, "_sockets", []):
            sock.close()


def _attacker_main() -> None:
    """The attacker process: one JSON command a line in, one JSON answer a line out."""
    attacker = _Attacker()
    try:
        for line in sys.stdin:
            command = json.loads(line)
            if command["cmd"] == "quit":
                break
            try:
                reply = getattr(attacker, command["cmd"])(**command.get("args", {}))
            except Exception:
                reply = {"error": traceback.format_exc()}
            print(REPLY + json.dumps(reply), flush=True)
    finally:
        attacker.close()


# -- the test side ------------------------------------------------------------------------


class AttackerProcess:
    """The attacker running in its own Python process."""

    def __init__(self, stderr_path: Path) -> None:
        self.stderr_path = stderr_path
        self._stderr = stderr_path.open("w")
        self.process = subprocess.Popen(
            [sys.executable, "-u", str(Path(__file__).resolve())],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            bufsize=1,
        )
        self._replies: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.startswith(REPLY):
                self._replies.put(line[len(REPLY) :])

    def run(self, cmd: str, timeout_s: float = 120.0, **args: Any) -> dict[str, Any]:
        """Send one command and return the attacker's answer."""
        assert self.process.stdin is not None
        self.process.stdin.write(json.dumps({"cmd": cmd, "args": args}) + "\n")
        self.process.stdin.flush()
        try:
            reply = json.loads(self._replies.get(timeout=timeout_s))
        except queue.Empty:
            raise AssertionError(f"no answer to {cmd!r} in {timeout_s} s{self._tail()}") from None
        if "error" in reply:
            raise AssertionError(f"the attacker's {cmd!r} failed:\n{reply['error']}{self._tail()}")
        return reply

    def _tail(self) -> str:
        self._stderr.flush()
        text = self.stderr_path.read_text(errors="replace")[-3000:]
        return f"\nattacker stderr:\n{text}" if text else ""

    def close(self) -> None:
        try:
            if self.process.poll() is None and self.process.stdin is not None:
                self.process.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                self.process.stdin.flush()
            self.process.wait(timeout=15.0)
        except (OSError, subprocess.TimeoutExpired):
            self.process.kill()
            self.process.wait(timeout=5.0)
        finally:
            self._stderr.close()


def _wait(
    condition: Callable[[], Any],
    timeout_s: float,
    what: str,
    step_s: float = 0.02,
    details: Callable[[], str] | None = None,
) -> Any:
    """The first truthy value of ``condition()``, polled until ``timeout_s`` (s)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            more = f": {details()}" if details is not None else ""
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}{more}")
        time.sleep(step_s)


def _holds(check: Callable[[], None], seconds: float) -> None:
    """Run ``check`` (it asserts) again and again for ``seconds``, to catch late effects."""
    deadline = time.monotonic() + seconds
    while True:
        check()
        if time.monotonic() >= deadline:
            return
        time.sleep(0.05)


def _first_change(get: Callable[[], Any], expected: Any, seconds: float) -> Any:
    """The first value of ``get()`` unequal to ``expected`` within ``seconds``, or ``None``."""
    deadline = time.monotonic() + seconds
    while True:
        value = get()
        if value != expected:
            return value
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.05)


class _Same:
    """Compares equal only to a ``_Same`` of the very same object."""

    def __init__(self, obj: object) -> None:
        self.obj = obj

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Same) and other.obj is self.obj

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"<{type(self.obj).__name__} at {id(self.obj):#x}>"


class _ShareRefusals(logging.Handler):
    """Counts the console's log lines for refused share-tunnel requests."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.count = 0

    def emit(self, record: logging.LogRecord) -> None:
        if "refused a request for a public share URL" in record.getMessage():
            self.count += 1


@dataclass
class Rig:
    """A console on the simulated bench with a logged-in operator and a plan ready."""

    app: ConsoleApp
    port: int
    operator: ViserWireClient
    operator_id: int
    panel: OperatorPanel
    old_login: dict[str, str]
    attacker: AttackerProcess
    events: list[Any]
    """Bus events other than the live feed's (cloud frames, tool position)."""
    share_refusals: _ShareRefusals


def _tally(app: ConsoleApp, port: int) -> Any:
    """The guard's tally of the socket whose remote TCP port is ``port``."""
    found = [t for t in app.console.guard.tallies.values() if t.port == port]
    return found[-1] if found else None


def _read_everything(app: ConsoleApp, sent: dict[str, list[int]]) -> bool:
    """Whether the guard has read every frame each attacking socket sent."""
    for port, count in sent.values():
        tally = _tally(app, port)
        if tally is None or tally.received < count:
            return False
    return True


def _session_jobs(app: ConsoleApp) -> list[tuple[int, str, str]]:
    from app.recording.session import SessionReader

    reader = SessionReader(app.session.directory)
    try:
        return [(j["id"], j["kind"], j["state"]) for j in reader.jobs()]
    finally:
        reader.close()


def _internals(handle: Any) -> tuple[Any, ...]:
    impl = handle._impl
    return (
        handle.disabled,
        handle.visible,
        len(impl.update_cb),
        impl.removed,
        impl.is_button,
        impl.sync_cb is not None,
        len(getattr(impl, "hold_cbs_from_freq", {})),
    )


def _state(rig: Rig) -> dict[str, Any]:
    """What an attack must not change."""
    app, panel = rig.app, rig.panel
    motion = app.worker.motion
    view = app.views.view(rig.operator_id)
    assert view is not None
    return {
        "scan jobs": {i: (v.kind, v.state, v.done) for i, v in app.state.jobs.items()},
        "probes": len(app.state.snapshot()[0]),
        "session jobs": _session_jobs(app),
        "worker jobs": sorted(app.worker._jobs),
        "worker busy": app.worker._current is not None or not app.worker._queue.empty(),
        "position": motion.position(),
        "alarm": motion.alarm(),
        "homed": motion.homed,
        "operator": app.gate.roles.operator,
        "operator panels": sorted(app.panels),
        "drawing": (panel.drawing.mode, tuple(panel.drawing.vertices), panel.drawing.closed),
        "preview": _Same(panel.preview),
        "values": {name: getattr(panel, name).value for name in INPUTS},
        "texts": {name: getattr(panel, name).content for name in DISPLAYS},
        "internals": {name: _internals(getattr(panel, name)) for name in (*BUTTONS, *INPUTS)},
        "operator view": (view._selected, view._class),
        "share tunnel": app.console.server._share_tunnel,
        "operator notifications": len(rig.operator.messages_of("NotificationShowMessage")),
    }


def _client_tagged(app: ConsoleApp, tag: tuple[float, ...]) -> int | None:
    """The id of the client whose camera is at ``tag`` (never 0: the operator came first)."""
    for client_id, client in app.console.server.get_clients().items():
        if all(abs(a - b) < 1e-9 for a, b in zip(client.camera.position, tag)):
            assert client_id != 0
            return client_id
    return None


def _leftovers(app: ConsoleApp) -> str:
    """What the console still holds for clients that are gone (for failure messages)."""
    clients = set(app.console.server.get_clients())
    operator = app.gate.roles.operator
    return (
        f"views {sorted(set(app.views._views) - clients)}, "
        f"operator panels {sorted(set(app.panels) - clients)}, "
        f"gate panels {sorted(set(app.gate._panels) - clients)}, "
        f"operator {operator} ({'connected' if operator in clients else 'gone'})"
    )


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory, concentric_model: Any) -> Iterator[Rig]:
    from app.bench.build import build_bench
    from app.bench.config import SimBenchConfig
    from app.console.app import open_console
    from app.recording.bus import CloudFrame, ToolMoved
    from hardware.sim.scene import load_scene

    directory = tmp_path_factory.mktemp("security")
    attacker = AttackerProcess(directory / "attacker-stderr.txt")  # starts while we set up
    model = concentric_model
    bench = build_bench(SimBenchConfig(scene="concentric", realtime=True, speed=15.0))
    bench.stage_from_camera = bench.camera.stage_from_camera  # type: ignore[attr-defined]
    app = open_console(
        bench, load_scene("concentric"), directory / "session", model=model, port=0, live_fps=2.0
    )
    share_refusals = _ShareRefusals()
    server_log = logging.getLogger("app.console.server")
    server_log.addHandler(share_refusals)
    events: list[Any] = []
    unsubscribe = app.bus.subscribe(
        lambda event: None if isinstance(event, (CloudFrame, ToolMoved)) else events.append(event)
    )
    port = app.console.server.get_port()
    operator = ViserWireClient(port, decode="headers")
    try:
        # The operator logs in through the login panel it was given.
        operator.wait_for(lambda m: _label(m) == "Become operator", timeout_s=30.0)
        old_login = {
            "field": operator.gui_id("Operator token", kind="GuiTextMessage"),
            "button": operator.gui_id("Become operator", kind="GuiButtonMessage"),
        }
        operator.send_gui_update(old_login["field"], {"value": app.token})
        operator.click_button(old_login["button"])
        _wait(lambda: app.gate.roles.operator is not None, 30, "the operator's login")
        operator_id = app.gate.roles.operator
        assert operator_id is not None
        assert set(app.console.server.get_clients()) == {operator_id}
        panel = _wait(lambda: app.panels.get(operator_id), 30, "the operator's panel")
        # (its view is built by another connect callback, which may finish after the login)
        _wait(lambda: app.views.view(operator_id), 60, "the operator's view")
        operator.wait_for(lambda m: _label(m) == "Cancel", timeout_s=30.0)  # its last control
        assert operator.gui_id("Run", kind="GuiButtonMessage") == panel.run_button._impl.uuid
        _wait(
            lambda: not set(old_login.values()) & operator.gui_ids, 30, "the login panel's removal"
        )

        # It draws a hexagon on the sample (its own scene clicks) and closes it.
        _wait(lambda: panel.cloud.points() is not None, 60, "the first live cloud")
        for k in range(6):
            angle = k * math.pi / 3
            x = ROI_CENTRE_MM[0] + ROI_RADIUS_MM * math.cos(angle)
            y = ROI_CENTRE_MM[1] + ROI_RADIUS_MM * math.sin(angle)
            operator.scene_click((x * MM, y * MM, 0.3), (0.0, 0.0, -1.0))
            _wait(lambda k=k: len(panel.drawing.vertices) > k, 30, f"vertex {k + 1}")
        operator.click_button(panel.close_button._impl.uuid)
        _wait(lambda: panel.preview is not None, 30, "the plan preview")
        _wait(lambda: not panel.run_button.disabled, 30, "Run to be enabled")
        assert panel.drawing.closed and len(panel.drawing.vertices) == 6
        yield Rig(
            app=app,
            port=port,
            operator=operator,
            operator_id=operator_id,
            panel=panel,
            old_login=old_login,
            attacker=attacker,
            events=events,
            share_refusals=share_refusals,
        )
    finally:
        attacker.close()
        operator.close()
        unsubscribe()
        server_log.removeHandler(share_refusals)
        app.close()
        bench.close()


def _targets(rig: Rig) -> dict[str, Any]:
    panel = rig.panel
    return {
        "port": rig.port,
        "buttons": {name: getattr(panel, name)._impl.uuid for name in BUTTONS},
        "inputs": {name: [getattr(panel, name)._impl.uuid, kind] for name, kind in INPUTS.items()},
        "others": [getattr(panel, name)._impl.uuid for name in DISPLAYS]
        + [folder._impl.uuid for folder in panel.folders],
        "removed": rig.old_login,
        "operator_owner": str(rig.operator_id),
        "token": rig.app.token,
    }


@dataclass
class Attack:
    """What the attackers did and saw, and the console's state before and after."""

    targets: dict[str, Any]
    connected: dict[str, Any]
    replies: dict[str, Any]
    garbage: dict[str, Any]
    before: dict[str, Any]
    after: dict[str, Any]
    events: list[Any]
    """The bus events (other than the live feed's) by the end of the attack."""
    late: dict[str, Any] | None
    """The first state seen that differed from ``before`` while watching for late
    effects after the attack (``None``: none)."""
    observer_id: int
    rogue_id: int
    new_client_served: bool


@pytest.fixture(scope="module")
def attack(rig: Rig) -> Attack:
    app = rig.app
    targets = _targets(rig)
    connected = rig.attacker.run("connect", port=rig.port)
    observer_id = _wait(lambda: _client_tagged(app, OBSERVER_TAG), 30, "the observer")
    _wait(lambda: app.views.view(observer_id), 30, "the observer's view")
    classes = connected["classes"]
    other = [c for c in classes if c != app.state.focus_class]  # not the shared default
    targets |= {"valid_class": other[-1], "forged_class": "not-a-class"}
    before = _state(rig)
    assert not rig.events and before["scan jobs"] == {} and before["session jobs"] == []

    replies = rig.attacker.run("attack", targets=targets)
    # Once the guard has read every frame the attackers sent, all of it has been judged
    # (and what passed, dispatched). Then watch for late effects.
    _wait(lambda: _read_everything(app, replies["sent"]), 30, "the guard to read every frame")
    rogue_id = _wait(lambda: _client_tagged(app, ROGUE_TAG), 30, "the rogue browser")

    late = _first_change(lambda: _state(rig), before, 1.0)
    # The address's lock runs out (the limiter's clock is moved on, not waited for): the
    # rogue's right token is then refused only because there is an operator already.
    limiter = app.gate.roles.limiter
    real_clock = limiter.clock
    limiter.clock = lambda: real_clock() + 3600.0
    replies["rogue_after_lock"] = rig.attacker.run("rogue_login", token=targets["token"])["refusal"]

    garbage = rig.attacker.run("garbage", port=rig.port)
    with ViserWireClient(rig.port, decode="headers") as newcomer:
        newcomer.wait_replay_done(timeout_s=30.0)
        newcomer.wait_for(lambda m: _label(m) == "Become operator", timeout_s=30.0)
        new_client_served = True
    after = _state(rig)
    return Attack(
        targets=targets,
        connected=connected,
        replies=replies,
        garbage=garbage,
        before=before,
        after=after,
        events=list(rig.events),
        late=late,
        observer_id=observer_id,
        rogue_id=rogue_id,
        new_client_served=new_client_served,
    )


# -- the tests ----------------------------------------------------------------------------


def test_the_operator_logged_in_and_planned_over_the_wire(rig: Rig) -> None:
    app = rig.app
    assert app.gate.roles.operator == rig.operator_id
    assert set(app.panels) == {rig.operator_id} and app.panels[rig.operator_id] is rig.panel
    assert rig.panel.preview is not None and rig.panel.preview.probe_count > 0
    operator_controls = {getattr(rig.panel, name)._impl.uuid for name in (*BUTTONS, *INPUTS)}
    assert operator_controls <= rig.operator.gui_ids  # it was given its controls


def test_observers_are_never_given_the_operators_controls(rig: Rig, attack: Attack) -> None:
    operator_controls = {
        *attack.targets["buttons"].values(),
        *(uuid for uuid, _ in attack.targets["inputs"].values()),
        *attack.targets["others"],
        *attack.targets["removed"].values(),
    }
    for who in ("observer", "stranger", "rogue"):
        given = set(attack.replies[f"{who}_gui_ids"])
        assert given and not given & operator_controls, who
    # the observer got its own login panel and view; the stranger only the shared GUI
    own = {"Operator token", "Become operator", "Colour by", "Probability map"}
    assert own <= set(attack.connected["observer_labels"])
    assert "Become operator" not in attack.connected["stranger_labels"]
    assert "Colour by" not in attack.connected["stranger_labels"]
    clients = set(rig.app.console.server.get_clients())
    assert {rig.operator_id, attack.observer_id, attack.rogue_id} <= clients
    assert all(attack.replies["still_open"])  # no forged message got an attacker dropped


def test_the_forged_messages_reached_the_server(rig: Rig, attack: Attack) -> None:
    """The channel works: what the console does answer, it answered."""
    roles = rig.app.gate.roles
    refusals = attack.replies["refusals"]
    assert [r.startswith("wrong token") for r in refusals] == [True] * MAX_ATTEMPTS + [False]
    assert refusals[0] == f"wrong token ({MAX_ATTEMPTS - 1} attempts left)"
    assert "try again in 30 s" in refusals[MAX_ATTEMPTS - 1], refusals
    assert refusals[-1].startswith("locked"), refusals  # even the right token, once locked
    assert "127.0.0.1" in refusals[-1] and "try again in" in refusals[-1]
    # the lock is the address's: a new socket from there is locked too, right token or not
    assert attack.replies["rogue_refusal"].startswith("locked"), attack.replies
    assert roles.limiter.failures("127.0.0.1") == MAX_ATTEMPTS
    # once the lock has run out, the right token is refused only for the operator in place
    assert "another browser is the operator" in attack.replies["rogue_after_lock"]
    # the share requests never reached viser: the guard dropped each one
    shares = sum(
        count
        for tally in rig.app.console.guard.tallies.values()
        for reason, count in tally.dropped.items()
        if "ShareUrlRequest" in reason
    )
    assert shares == attack.replies["share_requests"] == 3
    assert rig.share_refusals.count == 0  # (the console's own refusal is the fallback)


def test_nothing_was_dispatched_and_nothing_changed(rig: Rig, attack: Attack) -> None:
    if attack.late is not None:
        assert attack.late == attack.before, "changed while watching after the attack"
    assert attack.after == attack.before
    assert attack.events == [], attack.events  # the worker published nothing: no job ran
    before = attack.before
    assert before["scan jobs"] == {} and before["session jobs"] == []
    assert before["worker jobs"] == [] and not before["worker busy"]
    assert before["alarm"] is None and before["operator"] == rig.operator_id
    assert before["drawing"][2] and len(before["drawing"][1]) == 6  # still the closed hexagon


def test_no_share_tunnel_was_opened(rig: Rig, attack: Attack) -> None:
    server = rig.app.console.server
    assert server._share_tunnel is None
    assert server.request_share_url.__name__ == "_refuse_share_url"  # still the console's


def test_a_forged_colour_class_is_ignored(rig: Rig, attack: Attack) -> None:
    view = rig.app.views.view(attack.observer_id)
    assert view is not None
    classes = rig.app.state.classes
    assert attack.connected["classes"] == list(classes)
    # the forged values were refused before viser set them, and the observer was told
    assert view._class_dropdown.value == attack.targets["valid_class"]
    assert view._class == attack.targets["valid_class"] in classes
    assert any("Colour by" in body for body in attack.replies["observer_refused"])
    tally = rig.app.console.guard.tallies[attack.observer_id]
    assert tally.dropped.get("a bad value for 'Colour by'") == 2  # 42, then the class
    assert tally.details["a bad value for 'Colour by'"] == (
        "'not-a-class' is not one of the options"
    )
    assert f"P({view._class})" in view._colour_bar.content
    operator_view = rig.app.views.view(rig.operator_id)
    assert operator_view is not None and operator_view._class == rig.app.state.focus_class


def test_malformed_messages_do_not_take_the_server_down(rig: Rig, attack: Attack) -> None:
    cases = attack.garbage["cases"]
    undecodable = ("not msgpack", "a msgpack list", "unknown type", "missing fields", "text frame")
    assert all(cases[name]["closed"] for name in undecodable), cases  # dropped, not crashed
    assert attack.new_client_served
    assert not rig.operator.closed.is_set()
    assert rig.app.gate.roles.operator == rig.operator_id


def test_browsers_that_vanish_at_once_leave_no_view_behind(rig: Rig, attack: Attack) -> None:
    """A reload storm: viser runs connect and disconnect callbacks on a thread pool, so a
    browser's view can be built after its disconnect was handled."""
    app, n = rig.app, 25
    guard = app.console.guard
    seen = set(guard.tallies)
    rig.attacker.run("vanish", port=rig.port, n=n)

    def all_gone() -> bool:
        new = set(guard.tallies) - seen
        return len(new) >= n and not new & set(guard._websock._live_connections)

    _wait(all_gone, 60, "every vanished browser's socket to be gone")

    def nothing_left() -> bool:
        clients = set(app.console.server.get_clients())
        return set(app.views._views) <= clients and set(app.gate._panels) <= clients

    _wait(nothing_left, 15, "the vanished browsers' views to go", details=lambda: _leftovers(app))

    def still_nothing_left() -> None:
        assert nothing_left(), _leftovers(app)

    _holds(still_nothing_left, 0.5)
    assert app.gate.roles.operator == rig.operator_id


def test_the_operator_can_still_run_and_e_stop_and_observers_cannot_clear_it(
    rig: Rig, attack: Attack
) -> None:
    app, panel, operator = rig.app, rig.panel, rig.operator
    jobs_before = set(app.state.jobs)
    operator.click_button(panel.run_button._impl.uuid)
    job = _wait(lambda: next(iter(set(app.state.jobs) - jobs_before), None), 30, "the scan")
    _wait(lambda: app.state.jobs[job].done >= 1, 60, "the scan's first probe")
    operator.click_button(panel.estop_button._impl.uuid)
    _wait(lambda: app.state.jobs[job].state in FINAL, 30, "the E-stopped scan to end")
    assert app.state.jobs[job].state == "failed" and app.state.jobs[job].message == "E-stop"
    alarm = app.worker.motion.alarm()
    assert alarm is not None and "estop" in alarm.code
    _wait(lambda: (job, "scan", "failed") in _session_jobs(app), 30, "the session's record")
    _wait(
        lambda: any(
            (getattr(e, "job_id", None), getattr(e, "state", None)) == (job, "failed")
            for e in rig.events
        ),
        30,
        "our bus subscriber to see the scan fail too",  # (after the state and the session)
    )

    # With the alarm latched, the attackers press Home, Run, Resume, ... and click probes.
    stopped_at = app.worker.motion.position()
    dispatches = sum(type(e).__name__ in ("JobStateChanged", "ProbeStarted") for e in rig.events)
    observer_view = app.views.view(attack.observer_id)
    operator_view = app.views.view(rig.operator_id)
    assert observer_view is not None and operator_view is not None
    assert observer_view._selected is None
    rig.attacker.run("after_estop", targets=attack.targets)
    # its click on its own marker selects the probe in its own view: the clicks arrive
    _wait(lambda: observer_view._selected is not None, 30, "the observer's own probe click")

    def still_stopped() -> None:
        now = sum(type(e).__name__ in ("JobStateChanged", "ProbeStarted") for e in rig.events)
        assert now == dispatches, rig.events[-5:]
        assert set(app.state.jobs) == jobs_before | {job}
        assert app.worker.motion.alarm() == alarm
        assert app.worker.motion.position() == stopped_at
        assert operator_view._selected is None
        assert app.gate.roles.operator == rig.operator_id

    _holds(still_stopped, 1.0)
    assert [j for j in _session_jobs(app) if j[0] not in jobs_before] == [(job, "scan", "failed")]
    assert panel.run_button.disabled and "press Home" in panel.run_note.content

    # the operator's Home clears it, and Run is on again
    operator.click_button(panel.home_button._impl.uuid)
    _wait(
        lambda: app.worker.motion.alarm() is None and not panel.run_button.disabled,
        60,
        "Home to clear the alarm and turn Run on again",
        details=lambda: panel.run_note.content,
    )


def test_a_plan_over_the_job_cap_is_refused_before_run_and_nothing_is_queued(
    rig: Rig, attack: Attack
) -> None:
    """The operator itself, over the wire: 64 spokes 0.1 mm apart over the hexagon are
    more probes than one job may have; so is the polyline kind. The preview says so,
    Run stays disabled, and a click on it anyway is dropped; no job is queued."""
    app, panel, operator = rig.app, rig.panel, rig.operator
    jobs_before = dict(app.state.jobs)
    session_before = _session_jobs(app)
    limit = app.controller.max_probes
    operator.send_gui_update(panel.n_spokes._impl.uuid, {"value": 64})
    operator.send_gui_update(panel.spoke_step._impl.uuid, {"value": 0.1})
    operator.send_gui_update(panel.margin._impl.uuid, {"value": 50.0})
    _wait(
        lambda: f"at most {limit:,}" in panel.preview_text.content,
        30,
        "the preview to refuse the plan",
        details=lambda: panel.preview_text.content,
    )
    assert panel.preview is None and panel.run_button.disabled
    assert "probes; one job may have at most" in panel.preview_text.content
    operator.click_button(panel.run_button._impl.uuid)
    guard = app.console.guard
    _wait(
        lambda: guard.tallies[rig.operator_id].dropped.get(
            "a value for the disabled or hidden input 'Run'"
        ),
        30,
        "the click on the disabled Run to be dropped",
    )
    _holds(lambda: None if app.state.jobs == jobs_before else pytest.fail("a job"), 0.5)
    assert _session_jobs(app) == session_before
    # the operator's parameters go back to what they were, and the plan with them
    operator.send_gui_update(panel.n_spokes._impl.uuid, {"value": 8})
    operator.send_gui_update(panel.spoke_step._impl.uuid, {"value": 2.0})
    operator.send_gui_update(panel.margin._impl.uuid, {"value": 3.0})

    def back() -> bool:  # the three values are applied one by one: wait for the last
        settled = (panel.n_spokes.value, panel.spoke_step.value, panel.margin.value)
        ready = panel.preview is not None and not panel.run_button.disabled
        return settled == (8, 2.0, 3.0) and ready

    _wait(back, 30, "the plan back, Run enabled", details=lambda: panel.preview_text.content)
    assert panel.preview is not None and panel.preview.probe_count <= limit


def test_a_token_holder_who_leaves_mid_login_leaves_no_operator_behind(
    tmp_path: Path,
) -> None:
    """Clicks "Become operator" with the token and closes the tab at once, many times: the
    login and the disconnect run on viser's thread pool in either order, and neither a
    stale operator (which would lock everyone out) nor an orphaned panel may be left."""
    from app.bench.build import build_bench
    from app.bench.config import SimBenchConfig
    from app.console.app import open_console
    from hardware.sim.scene import load_scene

    bench = build_bench(SimBenchConfig(scene="concentric", realtime=True, speed=15.0))
    app = open_console(bench, load_scene("concentric"), tmp_path / "session", port=0, live=False)
    gate, roles = app.gate, app.gate.roles
    busy = [0]
    lock = threading.Lock()

    def counted(inner: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            with lock:
                busy[0] += 1
            try:
                return inner(*args)
            finally:
                with lock:
                    busy[0] -= 1

        return call

    roles.login = counted(roles.login)  # type: ignore[method-assign]
    gate._build_operator = counted(gate._build_operator)  # type: ignore[method-assign]
    port = app.console.server.get_port()
    try:
        for _ in range(30):
            client = ViserWireClient(port, decode="headers")
            client.wait_for(lambda m: _label(m) == "Become operator", timeout_s=30.0)
            client.send_gui_update(client.gui_id("Operator token"), {"value": app.token})
            client.click_button(client.gui_id("Become operator"))
            client.close()

        def clean() -> bool:
            clients = set(app.console.server.get_clients())
            return (
                busy[0] == 0
                and (roles.operator is None or roles.operator in clients)
                and set(app.panels) <= clients
                and set(gate._panels) <= clients
            )

        _wait(clean, 15, "the browsers that left to be forgotten", details=lambda: _leftovers(app))

        def still_clean() -> None:
            assert clean(), _leftovers(app)

        _holds(still_clean, 1.0)
        with ViserWireClient(port, decode="headers") as last:
            last.wait_for(lambda m: _label(m) == "Become operator", timeout_s=30.0)
            last.send_gui_update(last.gui_id("Operator token"), {"value": app.token})
            last.click_button(last.gui_id("Become operator"))
            _wait(lambda: roles.operator is not None, 30, "the last browser's login")
            assert roles.operator in app.console.server.get_clients()
            _wait(lambda: set(app.panels) == {roles.operator}, 30, "its panel, and only its")
    finally:
        app.close()
        bench.close()


class _Clock:
    """A clock the test moves on by hand, s."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class _Lines(logging.Handler):
    """Keeps the messages logged to one logger."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def _try_token(client: ViserWireClient, token: str) -> str:
    """Send ``token`` through ``client``'s own login panel; the refusal it is shown."""
    since = len(client.messages)
    client.send_gui_update(client.gui_id("Operator token"), {"value": token})
    client.click_button(client.gui_id("Become operator"))
    return _notification_after(client, since, "Not the operator")


def test_the_login_lock_holds_across_reconnects_sockets_and_addresses(tmp_path: Path) -> None:
    """Wrong tokens are counted by remote address (a reload or a new socket does not
    clear them), with exponential back-off after five, and for all addresses together.
    The browsers here come from several addresses of 127.0.0.0/8."""
    from app.bench.build import build_bench
    from app.bench.config import SimBenchConfig
    from app.console.access import roles as roles_module
    from app.console.app import open_console
    from hardware.sim.scene import load_scene

    bench = build_bench(SimBenchConfig(scene="concentric", realtime=True, speed=15.0))
    app = open_console(bench, load_scene("concentric"), tmp_path / "session", port=0, live=False)
    roles = app.gate.roles
    clock = _Clock()
    roles.limiter.clock = clock
    lines = _Lines()
    roles_log = logging.getLogger("app.console.access.roles")
    roles_log.addHandler(lines)
    port = app.console.server.get_port()
    clients: list[ViserWireClient] = []

    def browser(source_ip: str = "127.0.0.1") -> ViserWireClient:
        client = ViserWireClient(port, decode="headers", source_ip=source_ip)
        clients.append(client)
        client.wait_for(lambda m: _label(m) == "Become operator", timeout_s=30.0)
        return client

    try:
        # three sockets from one address guess at once, four times each
        sockets = [browser() for _ in range(3)]
        answers: list[str] = []
        answers_lock = threading.Lock()

        def guess(client: ViserWireClient, k: int) -> None:
            for n in range(4):
                refusal = _try_token(client, f"wrong-{k}-{n}-xxxxxxxxxxxx")
                with answers_lock:
                    answers.append(refusal)

        threads = [threading.Thread(target=guess, args=(c, k)) for k, c in enumerate(sockets)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=120.0)
        assert len(answers) == 12
        counted = [a for a in answers if a.startswith("wrong token")]
        assert len(counted) == MAX_ATTEMPTS, answers  # the rest came while it was locked
        assert all(
            a.startswith("locked") and "try again in 30 s" in a for a in answers if a not in counted
        )
        assert roles.limiter.failures("127.0.0.1") == MAX_ATTEMPTS
        wrong_lines = [
            line for line in lines.lines if line.startswith("wrong operator token from 127.0.0.1")
        ]
        assert len(wrong_lines) == MAX_ATTEMPTS
        assert [line for line in lines.lines if "locked" in line] == [
            "operator logins from 127.0.0.1 locked for 30 s after 5 wrong tokens"
        ]

        # a reload: a new socket from the same address, with the right token, still waits
        for client in sockets:
            client.close()
        again = browser()
        assert _try_token(again, app.token) == (
            "locked: too many wrong tokens from 127.0.0.1; try again in 30 s"
        )
        clock.now += 10.0
        assert "try again in 20 s" in _try_token(again, app.token)
        # another address is not locked by this one's guesses
        other = browser("127.0.0.2")
        assert _try_token(other, "wrong-other-xxxxxxxxxx") == (
            f"wrong token ({MAX_ATTEMPTS - 1} attempts left)"
        )
        # the lock runs out; the next wrong token from there locks it for twice as long
        clock.now += 21.0
        assert _try_token(again, "wrong-again-xxxxxxxxxx") == (
            "wrong token; too many from 127.0.0.1: try again in 60 s"
        )

        # many addresses together: after GLOBAL_MAX_FAILURES wrong tokens in a minute,
        # every address that guessed waits; one that never guessed logs in at once
        so_far = MAX_ATTEMPTS + 2
        k = 10
        while so_far < roles_module.GLOBAL_MAX_FAILURES:
            guesser = browser(f"127.0.0.{k}")
            for _ in range(min(MAX_ATTEMPTS - 1, roles_module.GLOBAL_MAX_FAILURES - so_far)):
                assert _try_token(guesser, "wrong-many-xxxxxxxxxx").startswith("wrong token")
                so_far += 1
            k += 1
        late = browser(f"127.0.0.{k}")  # a guesser's first wrong token, then the right one
        assert _try_token(late, "wrong-late-xxxxxxxxxx").startswith("wrong token")
        assert any("locked for every address that guessed" in line for line in lines.lines)
        refusal = _try_token(late, app.token)
        assert refusal.startswith("locked: too many wrong tokens from several addresses"), refusal
        assert roles.operator is None
        # an address that never guessed is not held back: the operator logs in
        fresh = browser("127.0.0.99")
        fresh.send_gui_update(fresh.gui_id("Operator token"), {"value": app.token})
        fresh.click_button(fresh.gui_id("Become operator"))
        _wait(lambda: roles.operator is not None, 30, "the login from 127.0.0.99")
        assert app.console.guard.address_of(roles.operator) == "127.0.0.99"
    finally:
        roles_log.removeHandler(lines)
        for client in clients:
            client.close()
        app.close()
        bench.close()


def _start_cli(args: list[str], tmp_path: Path, sigint: str = "SIG_DFL") -> subprocess.Popen[str]:
    """``delineate ARGS`` with Ctrl-C at its default (see the serial bench's serve test),
    or ignored (``sigint="SIG_IGN"``: as a background job inherits it); a process that
    does not stop is made to print every thread's stack (SIGABRT)."""
    import os

    exe = Path(sys.executable).with_name("delineate")
    start = f"import os, signal, sys; signal.signal(signal.SIGINT, signal.{sigint}); "
    start += "os.execv(sys.argv[1], sys.argv[1:])"
    return subprocess.Popen(
        [sys.executable, "-c", start, str(exe), *args],
        stdout=subprocess.PIPE,
        stderr=(tmp_path / f"{args[0]}-stderr.txt").open("w"),
        text=True,
        env={**os.environ, "PYTHONFAULTHANDLER": "1"},
    )


def _port_from_banner(process: subprocess.Popen[str], what: str) -> int:
    assert process.stdout is not None
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        if line.startswith(f"delineate {what}: http://127.0.0.1:"):
            return int(line.split("http://127.0.0.1:")[1].split()[0])
    raise AssertionError(f"{what} printed no URL (exit code {process.poll()})")


def _stop_with_ctrl_c(process: subprocess.Popen[str], tmp_path: Path, name: str) -> float:
    """Send SIGINT; the seconds until the process ended (it must end with code 0)."""
    import signal

    sent = time.monotonic()
    process.send_signal(signal.SIGINT)
    try:
        code = process.wait(timeout=60)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGABRT)
        process.wait(timeout=30)
        stderr = (tmp_path / f"{name}-stderr.txt").read_text()
        pytest.fail(f"{name} did not stop within 60 s of Ctrl-C; its threads:\n{stderr[-6000:]}")
    took = time.monotonic() - sent
    stderr = (tmp_path / f"{name}-stderr.txt").read_text()
    assert code == 0, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-6000:]
    return took


def test_serve_and_review_stop_on_ctrl_c_right_after_hostile_browsers(
    tmp_path: Path, concentric_model_path: Path
) -> None:
    """The attacks leave sockets open (a half-sent frame, a half-open handshake, a
    stranger that never registered, a locked-out browser); Ctrl-C still stops serve, and
    then review of the session serve wrote, with exit code 0 and no traceback. How long
    that takes is a figure, not a test (BENCHMARKS.md: 2.6 s and 2.2 s idle); the bound
    here is for liveness, and a process that misses it prints its threads."""
    session = tmp_path / "session"
    serve = _start_cli(
        [
            "serve",
            "--scene",
            "concentric",
            "--port",
            "0",
            "--session",
            str(session),
            "--model",
            str(concentric_model_path),
            "--speed",
            "20",
            "--no-observer-key",  # every attacker gets in: the most a console must survive
        ],
        tmp_path,
    )
    attacker = AttackerProcess(tmp_path / "attacker-stderr.txt")
    stops: dict[str, float] = {}
    try:
        port = _port_from_banner(serve, "console")
        flood = attacker.run("flood", timeout_s=180.0, port=port, login=True)
        assert flood["big_closed"] and flood["big_code"] == 1009, flood
        assert [r.startswith("wrong token") for r in flood["refusals"]] == [True] * MAX_ATTEMPTS + [
            False
        ] * 3, flood["refusals"]
        stops["serve"] = _stop_with_ctrl_c(serve, tmp_path, "serve")

        review = _start_cli(["review", str(session), "--port", "0", "--no-observer-key"], tmp_path)
        try:
            port = _port_from_banner(review, "review")
            flood = attacker.run("flood", timeout_s=180.0, port=port, login=False)
            assert flood["big_closed"] and flood["big_code"] == 1009, flood
            stops["review"] = _stop_with_ctrl_c(review, tmp_path, "review")
        finally:
            if review.poll() is None:
                review.kill()
    finally:
        attacker.close()
        if serve.poll() is None:
            serve.kill()
    print(f"seconds from Ctrl-C to exit: {stops}")
    assert set(stops) == {"serve", "review"}


def test_serve_and_review_stop_on_ctrl_c_when_started_with_it_ignored(
    tmp_path: Path, concentric_model_path: Path
) -> None:
    """Started in the background (nohup, a CI runner), a process inherits SIGINT ignored;
    serve and review install their own, so Ctrl-C still stops them, quietly."""
    session = tmp_path / "session"
    args = ["--port", "0", "--no-observer-key"]
    model = str(concentric_model_path)
    serve = _start_cli(
        ["serve", "--scene", "concentric", "--session", str(session), "--model", model, *args],
        tmp_path,
        sigint="SIG_IGN",
    )
    try:
        _port_from_banner(serve, "console")
        _stop_with_ctrl_c(serve, tmp_path, "serve")
    finally:
        if serve.poll() is None:
            serve.kill()
    review = _start_cli(["review", str(session), *args], tmp_path, sigint="SIG_IGN")
    try:
        _port_from_banner(review, "review")
        _stop_with_ctrl_c(review, tmp_path, "review")
    finally:
        if review.poll() is None:
            review.kill()


if __name__ == "__main__":
    _attacker_main()
