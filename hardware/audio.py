"""The two contact microphones on a USB audio interface, through PortAudio (sounddevice).

``MicrophoneInput`` implements ``hardware.interfaces.AudioInput`` like the simulated
microphones: a PortAudio input stream runs from construction to :meth:`close` and fills
a preallocated ring buffer with the last ``buffer_s`` seconds of both channels;
``clip(t0, t1)`` cuts a window out of it by HOST time (``time.monotonic()``).

How sample times are put on the host clock
------------------------------------------

The callback only copies the block into the ring and stores one *anchor* per block:
its first sample index, PortAudio's ``inputBufferAdcTime`` and ``currentTime`` (both on
the stream's clock, ``stream.time``, which may be CLOCK_MONOTONIC or wall-clock time
depending on the backend), the host time at which the callback ran, the overflow flag
and the current stream-to-host clock offset (step 1). Steps 2 and 3 happen in ``clip``:

1. Stream clock -> host clock: each callback gives a pair (``currentTime``, host time)
   whose difference is the offset plus the callback's scheduling delay (>= 0), so the
   callback keeps a running *minimum* of that difference over the last 1-2 s (two
   1-s epochs; a step of the stream clock is forgotten within 2 s).
2. ADC times: each anchor gives the host time of sample 0 of a linear timeline,
   ``a_k = adc_k + offset_k - index_k / rate``; ``clip`` takes the *median* of ``a_k``
   over the blocks within 0.5 s of the window, so one jittery timestamp does not move
   the window, and device-clock drift (ppm) and lost samples (overflows) only matter
   locally. A sample's host time is ``a + index / rate``: every clip is uniformly
   spaced at the nominal rate.
3. Sample counting, as a check and as the fallback: a block cannot reach its callback
   before its last sample was captured, so ``c = min_k(host_time_k - (index_k +
   frames_k) / rate)`` over the same blocks is an upper bound on ``a``, late only by
   the least callback delay (1-2 ms here). ``clip`` uses the ADC median when it lies in
   ``[c - latency - 10 ms, c]``, ``c`` when it is later (the backend under-reports its
   delay), and ``c`` when it is far earlier or the backend gives 0 for the ADC time
   (some do). PulseAudio's monitor source over-reports by ~0.1 s until its sink starts
   playing, then jumps: without the check, clips would be off by that much.

Accuracy measured against the PulseAudio null sink of the tests (within the stream's
first seconds too): a click is found 8.5 +- 0.2 ms before the time PortAudio expected
it to play (3 ms before with a 'low' latency output), and always after the host time
at which it was handed to PulseAudio. A USB interface under ALSA derives its ADC times
from the hardware pointer and should do better; that is not measured here.

Windows that are not (yet) in the buffer: ``clip`` waits up to ``max_wait_s`` (0.5 s)
for a window ending slightly in the future or whose tail is still in flight (the
worker asks for the clip right after a probe ends); after that, or at once for a
window that ends further ahead or has left the ring buffer, it raises
:class:`AudioWindowError`. If the stream died (device unplugged, PortAudio error, no
callback for ``stall_timeout_s``), a window needing samples that will never arrive
raises ``DeviceDisconnectedError``; windows recorded before remain readable.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from types import ModuleType
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from hardware.errors import DeviceDisconnectedError, DeviceMissingError
from hardware.interfaces import AudioClip

log = logging.getLogger(__name__)

SampleFormat = Literal["float32", "int32", "int16"]
_SCALE: dict[str, float] = {"float32": 1.0, "int32": 1.0 / 2**31, "int16": 1.0 / 2**15}

OFFSET_EPOCH_S = 1.0
"""Length of one epoch of the running minimum of (host time - stream time), s."""
ANCHOR_MARGIN_S = 0.5
"""Blocks this close to a clip's window (s) take part in its timeline estimate."""
ADC_SLACK_S = 0.01
"""ADC times claiming samples older than the input latency plus this (s) are not trusted."""
MIN_BLOCK_FRAMES = 64
"""Smallest block the anchor ring is sized for; smaller blocks shorten the buffer."""
CLOSE_WAIT_S = 2.0
"""How long closing waits for PortAudio to stop the stream, s (it takes milliseconds)."""


class AudioWindowError(ValueError):
    """A clip's window is not in the ring buffer: too old, or not recorded yet."""

    def __init__(self, message: str, *, pending: bool) -> None:
        super().__init__(message)
        self.pending = pending
        """True when the window's end has not been recorded yet (it may still arrive)."""


def _sounddevice() -> ModuleType:
    """Import sounddevice, turning a missing PortAudio library into a clear error."""
    try:
        import sounddevice
    except OSError as error:  # the Python package is there, libportaudio is not
        raise DeviceMissingError(
            f"cannot load PortAudio ({error}); install it (Debian/Ubuntu: "
            "apt install libportaudio2) to use the microphones"
        ) from None
    return sounddevice


def rescan_audio_devices() -> None:
    """Make PortAudio list the audio devices again, if it has listed them already.

    PortAudio enumerates devices once, when it initialises (``sounddevice``'s first
    import); an interface that appeared later (plugged in, or the hardware twin's
    PulseAudio daemon, which ALSA's ``pulse`` device needs running) is unknown to it
    until then. Streams open in this process stop: call it before opening any. Uses
    sounddevice's ``_terminate``/``_initialize``, the only way it offers."""
    import sys

    sd = sys.modules.get("sounddevice")
    if sd is None:  # not initialised yet: its first import will list them
        return
    sd._terminate()  # type: ignore[attr-defined]
    sd._initialize()  # type: ignore[attr-defined]


def list_audio_inputs() -> list[dict[str, Any]]:
    """Audio input devices PortAudio sees, for ``delineate devices``.

    Each entry: ``index`` (int), ``name`` (str), ``hostapi`` (str, e.g. ``ALSA``),
    ``max_input_channels`` (int) and ``default_samplerate_hz`` (float). Devices
    plugged in after PortAudio initialised (at the first import) are not listed.
    """
    sd = _sounddevice()
    hostapis = sd.query_hostapis()
    return [
        {
            "index": int(info["index"]),
            "name": str(info["name"]),
            "hostapi": str(hostapis[info["hostapi"]]["name"]),
            "max_input_channels": int(info["max_input_channels"]),
            "default_samplerate_hz": float(info["default_samplerate"]),
        }
        for info in sd.query_devices()
        if info["max_input_channels"] > 0
    ]


def _describe_inputs() -> str:
    inputs = list_audio_inputs()
    if not inputs:
        return "PortAudio sees no audio input devices at all"
    return "input devices: " + "; ".join(
        f"[{d['index']}] {d['name']} ({d['hostapi']}, {d['max_input_channels']} in)" for d in inputs
    )


class AudioRing:
    """The last ``buffer_s`` seconds of two channels with per-block timestamps.

    Thread-safe: one producer (the PortAudio callback) calls :meth:`write`, any
    thread calls :meth:`clip`. Storage is preallocated; ``write`` copies the block and
    records one anchor row, nothing more. See the module docstring for the timing.
    """

    def __init__(
        self,
        rate_hz: float,
        buffer_s: float,
        *,
        channel_names: tuple[str, str] = ("left", "right"),
        latency_s: float = 0.0,
        min_block_frames: int = MIN_BLOCK_FRAMES,
    ) -> None:
        if rate_hz <= 0 or buffer_s <= 0:
            raise ValueError("rate_hz and buffer_s must be > 0")
        self.rate_hz = float(rate_hz)
        self.buffer_s = float(buffer_s)
        self.channel_names = channel_names
        self.latency_s = latency_s
        """Input latency (s): ADC times more than this (+10 ms) before delivery are not trusted."""
        self._capacity = int(math.ceil(buffer_s * rate_hz))
        self._data = np.zeros((self._capacity, 2), dtype=np.float32)
        self._written = 0
        n_anchors = self._capacity // max(1, min_block_frames) + 16
        self._a_index = np.zeros(n_anchors, dtype=np.int64)
        self._a_frames = np.zeros(n_anchors, dtype=np.int64)
        self._a_adc = np.zeros(n_anchors, dtype=np.float64)
        self._a_offset = np.zeros(n_anchors, dtype=np.float64)
        self._a_host = np.zeros(n_anchors, dtype=np.float64)
        self._a_overflow = np.zeros(n_anchors, dtype=bool)
        self._anchors = 0
        self._epoch_start = -math.inf
        self._min_now = math.inf
        self._min_prev = math.inf
        self.overflows = 0
        """Number of blocks that arrived with an input-overflow flag."""
        self.last_write_host_s: float | None = None
        """Host time of the latest :meth:`write` call (``None`` before the first)."""
        self._cond = threading.Condition()

    def write(
        self,
        block: npt.NDArray[Any],
        *,
        adc_time_s: float,
        current_time_s: float,
        host_time_s: float,
        overflow: bool = False,
        scale: float = 1.0,
    ) -> None:
        """Append one block of shape (frames, 2); samples are stored as ``block * scale``.

        ``adc_time_s`` is the stream-clock time of the block's first sample (0 when
        unknown), ``current_time_s`` the stream-clock time and ``host_time_s`` the host
        time at which the callback ran, ``overflow`` PortAudio's input-overflow flag.
        """
        frames = int(block.shape[0])
        with self._cond:
            if frames > self._capacity:  # keep the newest samples of a huge block
                dropped = frames - self._capacity
                self._written += dropped
                adc_time_s += dropped / self.rate_hz if adc_time_s > 0 else 0.0
                block, frames = block[dropped:], self._capacity
            start = self._written % self._capacity
            first = min(frames, self._capacity - start)
            self._write_slice(start, block[:first], scale)
            if first < frames:
                self._write_slice(0, block[first:], scale)
            difference = host_time_s - current_time_s
            if host_time_s - self._epoch_start >= OFFSET_EPOCH_S:
                self._epoch_start = host_time_s
                self._min_prev, self._min_now = self._min_now, difference
            else:
                self._min_now = min(self._min_now, difference)
            row = self._anchors % self._a_index.shape[0]
            self._a_index[row] = self._written
            self._a_frames[row] = frames
            self._a_adc[row] = adc_time_s if current_time_s > 0 else 0.0
            self._a_offset[row] = min(self._min_now, self._min_prev)
            self._a_host[row] = host_time_s
            self._a_overflow[row] = overflow
            self._anchors += 1
            self._written += frames
            self.overflows += bool(overflow)
            self.last_write_host_s = host_time_s
            self._cond.notify_all()

    def _write_slice(self, start: int, block: npt.NDArray[Any], scale: float) -> None:
        target = self._data[start : start + block.shape[0]]
        if scale == 1.0:
            target[...] = block
        else:
            np.multiply(block, scale, out=target, casting="unsafe")

    def wait_for_write(self, timeout_s: float) -> None:
        """Block until the next :meth:`write` or ``timeout_s`` (s), whichever is first."""
        with self._cond:
            self._cond.wait(timeout_s)

    def _snapshot(self) -> dict[str, Any] | None:
        with self._cond:
            count = min(self._anchors, self._a_index.shape[0])
            if count == 0:
                return None
            rows = np.arange(self._anchors - count, self._anchors) % self._a_index.shape[0]
            return {
                "written": self._written,
                "index": self._a_index[rows],
                "frames": self._a_frames[rows],
                "adc": self._a_adc[rows],
                "offset": self._a_offset[rows],
                "host": self._a_host[rows],
                "overflow": self._a_overflow[rows],
            }

    def _timeline(self, s: dict[str, Any], t_start_s: float, t_end_s: float) -> float:
        """Host time (s) of sample index 0 on the local linear timeline around a window."""
        index = s["index"].astype(np.float64)
        rate = self.rate_hz
        # A block cannot have been captured after its callback ran: an upper bound on a.
        bound = s["host"] - (index + s["frames"]) / rate
        usable = s["adc"] > 0
        a = np.where(usable, s["adc"] + s["offset"] - index / rate, bound)
        if not usable.any():  # no ADC times from this backend: count samples only
            usable = np.ones_like(usable)
        start = a + index / rate
        near = usable & (start + s["frames"] / rate >= t_start_s - ANCHOR_MARGIN_S)
        near &= start <= t_end_s + ANCHOR_MARGIN_S
        if not near.any():  # outside the recorded timeline: extrapolate from its nearest end
            rows = np.flatnonzero(usable)
            near[rows[:32] if t_end_s < start[rows[0]] else rows[-32:]] = True
        counted = float(bound[near].min())
        if s["adc"][near].any():
            stamped = float(np.median(a[near]))
            if stamped >= counted - self.latency_s - ADC_SLACK_S:
                return min(stamped, counted)
        return counted

    def clip(self, t_start_s: float, t_end_s: float) -> AudioClip:
        """Both channels between two host times (s), shape (N, 2) float32, no waiting.

        Raises :class:`AudioWindowError` when the window is not wholly in the buffer
        (``pending=True`` if its end has not been recorded yet).
        """
        if not t_end_s > t_start_s:
            raise ValueError(f"audio clip needs t_end_s > t_start_s (got {t_start_s}, {t_end_s})")
        snapshot = self._snapshot()
        if snapshot is None:
            raise AudioWindowError("no audio has been recorded yet", pending=True)
        a = self._timeline(snapshot, t_start_s, t_end_s)
        rate = self.rate_hz
        first = int(round((t_start_s - a) * rate))
        last = max(first + 1, int(round((t_end_s - a) * rate)))
        index = snapshot["index"]
        overflowed = bool((snapshot["overflow"] & (index >= first) & (index <= last)).any())
        with self._cond:
            oldest = max(self._written - self._capacity, int(index[0]))
            newest = self._written
            if first >= oldest and last <= newest:
                rows = np.arange(first, last) % self._capacity
                samples = self._data[rows]
        if first < oldest:
            where = (
                f"has left the {self.buffer_s:g} s ring buffer"
                if oldest > 0
                else "was not recorded (the input started then)"
            )
            raise AudioWindowError(
                f"audio before t={a + oldest / rate:.3f} s {where} (asked for "
                f"{t_start_s:.3f}-{t_end_s:.3f} s)",
                pending=False,
            )
        if last > newest:
            raise AudioWindowError(
                f"audio up to t={t_end_s:.3f} s has not been recorded yet (the newest sample "
                f"is at t={a + newest / rate:.3f} s)",
                pending=True,
            )
        return AudioClip(
            samples=samples,
            rate_hz=rate,
            start_s=a + first / rate,
            channel_names=self.channel_names,
            overflowed=overflowed,
        )


class MicrophoneInput:
    """Two contact microphones on a PortAudio input device (implements ``AudioInput``).

    ``device`` is a device index, (part of) its name as in ``sounddevice`` (space
    separated substrings of ``"name, hostapi"``), or ``None`` for the default input.
    ``channels`` picks the two device inputs (0-based) for ``channel_names``; ``2``
    means ``(0, 1)``. ``dtype`` is the sample format asked of PortAudio (virtual ALSA
    devices behind ``plug`` are only bit-exact with ``int16``); clips are always float32
    in [-1, 1]. ``latency`` and ``blocksize`` go to ``sounddevice.InputStream``.
    The stream starts at once and records until :meth:`close`.

    Raises ``DeviceMissingError`` (naming the input devices there are) when the device
    is not found, has too few input channels or cannot be opened.
    """

    def __init__(
        self,
        device: str | int | None = None,
        *,
        rate_hz: float = 48_000.0,
        channels: tuple[int, int] | int = (0, 1),
        buffer_s: float = 120.0,
        channel_names: tuple[str, str] = ("left", "right"),
        dtype: SampleFormat = "float32",
        blocksize: int = 0,
        latency: float | Literal["low", "high"] = "high",
        max_wait_s: float = 0.5,
        stall_timeout_s: float = 2.0,
        start_timeout_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        sd = _sounddevice()
        if isinstance(channels, int):
            if channels != 2:
                raise ValueError("channels must be 2 or a pair of device input indices")
            channels = (0, 1)
        if len(channels) != 2 or min(channels) < 0:
            raise ValueError(f"channels must be two device input indices >= 0 (got {channels})")
        if dtype not in _SCALE:
            raise ValueError(f"dtype must be one of {sorted(_SCALE)} (got {dtype!r})")
        self.max_wait_s = max_wait_s
        self.stall_timeout_s = stall_timeout_s
        self.start_timeout_s = start_timeout_s
        self.clock = clock
        self._scale = _SCALE[dtype]
        info = self._find_device(sd, device, max(channels) + 1)
        self.device_name: str = str(info["name"])
        self.device_index: int = int(info["index"])
        self._closing = False
        self._stream_error: str | None = None
        opened = max(channels) + 1
        self._select: list[int] | None = None if channels == (0, 1) else list(channels)
        try:
            self._stream = sd.InputStream(
                device=self.device_index,
                samplerate=rate_hz,
                channels=opened,
                dtype=dtype,
                blocksize=blocksize,
                latency=latency,
                callback=self._callback,
                finished_callback=self._finished,
            )
        except (sd.PortAudioError, ValueError) as error:
            raise DeviceMissingError(
                f"cannot open audio input [{self.device_index}] {self.device_name!r} with "
                f"{opened} channels at {rate_hz:g} Hz ({error}); is another program using "
                f"it, and does it support that rate? {_describe_inputs()}"
            ) from None
        self.latency_s = float(self._stream.latency)
        """Input latency PortAudio reports, s."""
        self._ring = AudioRing(
            float(self._stream.samplerate),
            buffer_s,
            channel_names=channel_names,
            latency_s=self.latency_s,
            min_block_frames=blocksize or MIN_BLOCK_FRAMES,
        )
        self._started_s = clock()
        self._stream.start()

    @staticmethod
    def _find_device(sd: ModuleType, device: str | int | None, needed: int) -> dict[str, Any]:
        try:
            info = sd.query_devices(device, kind="input")
        except (ValueError, sd.PortAudioError) as error:
            what = "no default audio input" if device is None else f"audio input {device!r}"
            raise DeviceMissingError(
                f"{what} not found ({error}). {_describe_inputs()}. Plug in the USB audio "
                "interface, or choose one of these by index or (part of) its name."
            ) from None
        if info["max_input_channels"] < needed:
            raise DeviceMissingError(
                f"audio input [{info['index']}] {info['name']!r} has "
                f"{info['max_input_channels']} input channel(s); the two microphones need "
                f"{needed}. {_describe_inputs()}"
            )
        return info

    def _callback(self, indata: Any, frames: int, time_info: Any, status: Any) -> None:
        host = self.clock()
        block = indata if self._select is None else indata[:, self._select]
        self._ring.write(
            block,
            adc_time_s=float(time_info.inputBufferAdcTime),
            current_time_s=float(time_info.currentTime),
            host_time_s=host,
            overflow=bool(status.input_overflow),
            scale=self._scale,
        )

    def _finished(self) -> None:
        if not self._closing:
            self._stream_error = (
                "the PortAudio stream ended by itself (device unplugged, or its driver or "
                "sound server failed)"
            )

    @property
    def rate_hz(self) -> float:
        """Sample rate, Hz."""
        return self._ring.rate_hz

    @property
    def channel_names(self) -> tuple[str, str]:
        """Names of the two channels, in column order."""
        return self._ring.channel_names

    @property
    def overflows(self) -> int:
        """Blocks that arrived with PortAudio's input-overflow flag so far."""
        return self._ring.overflows

    def _dead(self) -> str | None:
        """Why no more samples will arrive, or ``None`` while the stream is healthy."""
        if self._closing:
            return "the microphone input was closed"
        if self._stream_error is None and not self._stream.active:
            self._stream_error = "the PortAudio stream is no longer active"
        if self._stream_error is not None:
            return self._stream_error
        now = self.clock()
        last = self._ring.last_write_host_s
        if last is None and now - self._started_s > self.start_timeout_s:
            return f"no audio arrived in the {now - self._started_s:.1f} s since the stream started"
        if last is not None and now - last > self.stall_timeout_s:
            return f"no audio arrived for {now - last:.1f} s"
        return None

    @property
    def last_block_s(self) -> float | None:
        """Host time (s) at which the newest block arrived; ``None`` before the first."""
        return self._ring.last_write_host_s

    def wait_ready(self, timeout_s: float = 5.0) -> None:
        """Block until the first samples arrive; ``DeviceDisconnectedError`` after ``timeout_s``.

        Some backends (PulseAudio) take over a second to deliver the first block.
        """
        deadline = self.clock() + timeout_s
        while self._ring.last_write_host_s is None:
            reason = self._dead()
            if reason is None and self.clock() > deadline:
                reason = f"no audio arrived within {timeout_s:g} s of opening it"
            if reason is not None:
                raise DeviceDisconnectedError(
                    f"audio input {self.device_name!r} delivers no samples: {reason}. Check "
                    "that the USB audio interface is connected and not used by another program."
                )
            self._ring.wait_for_write(0.05)

    def clip(self, t_start_s: float, t_end_s: float) -> AudioClip:
        """Both channels between two host times (s): samples (N, 2) float32 in [-1, 1].

        Waits up to ``max_wait_s`` for a window whose end is not recorded yet. Raises
        :class:`AudioWindowError` for a window that left the buffer or did not arrive in
        time, ``DeviceDisconnectedError`` when it needs samples from after the device
        stopped delivering. ``overflowed`` is set when PortAudio reported an input
        overflow within (or at the edges of) the window.
        """
        deadline = self.clock() + self.max_wait_s
        while True:
            try:
                return self._ring.clip(t_start_s, t_end_s)
            except AudioWindowError as error:
                if not error.pending:
                    raise
                if self._closing:
                    raise DeviceDisconnectedError(
                        f"audio input {self.device_name!r} is closed, so that window will "
                        f"never be recorded; open a new MicrophoneInput. ({error})"
                    ) from None
                reason = self._dead()
                if reason is not None:
                    last = self._ring.last_write_host_s
                    since = "" if last is None else f" at t={last:.3f} s"
                    raise DeviceDisconnectedError(
                        f"audio input {self.device_name!r} stopped delivering samples{since}: "
                        f"{reason}. Check the USB audio interface (cable, power), then "
                        "restart the session to reopen it; audio recorded before then is "
                        f"still readable. ({error})"
                    ) from None
                remaining = deadline - self.clock()
                if remaining <= 0 or t_end_s > deadline:
                    raise AudioWindowError(
                        f"{error}; waited {self.max_wait_s - max(remaining, 0.0):.2f} s (at "
                        f"most {self.max_wait_s:g} s); ask for windows that have ended",
                        pending=True,
                    ) from None
                self._ring.wait_for_write(min(remaining, 0.05))

    def close(self) -> None:
        """Stop the stream and release the device; recorded audio stays readable."""
        if self._closing:
            return
        self._closing = True

        def stop() -> None:
            try:
                self._stream.abort()
                self._stream.close()
            except Exception as error:  # a stream whose device is gone may fail to stop
                log.warning("closing audio input %r: %s", self.device_name, error)

        # PortAudio's abort of a stream whose server died can block (seen once in a
        # loaded test run, on a killed PulseAudio daemon): it gets CLOSE_WAIT_S on a
        # thread of its own, and a caller that is shutting down is not held by it.
        closer = threading.Thread(target=stop, name=f"close {self.device_name}", daemon=True)
        closer.start()
        closer.join(CLOSE_WAIT_S)
        if closer.is_alive():
            log.warning(
                "audio input %r did not stop within %g s (its device is gone); left behind",
                self.device_name,
                CLOSE_WAIT_S,
            )

    def __enter__(self) -> MicrophoneInput:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
