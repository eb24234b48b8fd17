"""A TCP proxy on loopback that makes one client's link slow, late or stalled.

What the server sends reaches the client at ``rate_bytes_per_s`` (a token bucket read
from the server socket in small chunks, so the server sees the backpressure a slow link
gives), ``delay_s`` later; ``pause()`` stops reading from the server altogether (a
browser tab that froze), ``resume()`` reads again. The socket buffers on the slow side
are small (``buffer_bytes``), as a router's queue is, so the link's own queue does not
hide the backlog. What the client sends goes through unshaped.

    with ShapedLink(server_port, rate_bytes_per_s=1.25e6) as link:
        client = ViserWireClient(link.port)
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque

CHUNK_BYTES = 4096


class ShapedLink:
    """See the module docstring; ``port`` is where clients connect."""

    def __init__(
        self,
        target_port: int,
        *,
        rate_bytes_per_s: float | None = None,
        delay_s: float = 0.0,
        buffer_bytes: int = 32_768,
        target_host: str = "127.0.0.1",
    ) -> None:
        self.target = (target_host, target_port)
        self.rate_bytes_per_s = rate_bytes_per_s
        self.delay_s = delay_s
        self.buffer_bytes = buffer_bytes
        self.bytes_down = 0
        self._running = threading.Event()
        self._running.set()
        self._flowing = threading.Event()
        self._flowing.set()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._listener.getsockname()[1])
        self._sockets: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._spawn(self._accept_loop)

    def __enter__(self) -> ShapedLink:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def pause(self) -> None:
        """Stop reading from the server (the client's side of the link freezes)."""
        self._flowing.clear()

    def resume(self) -> None:
        self._flowing.set()

    def close(self) -> None:
        self._running.clear()
        self._flowing.set()
        for sock in [self._listener, *self._sockets]:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
        for thread in self._threads:
            thread.join(timeout=2.0)

    # -- internals -----------------------------------------------------------------------

    def _spawn(self, target: object, *args: object) -> None:
        thread = threading.Thread(target=target, args=args, daemon=True)  # type: ignore[arg-type]
        self._threads.append(thread)
        thread.start()

    def _accept_loop(self) -> None:
        while self._running.is_set():
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            upstream = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            upstream.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.buffer_bytes)
            client.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.buffer_bytes)
            # as the console's own sockets: no Nagle wait for the ACK of the previous
            # chunk (with the client's delayed ACK, ~40 ms on a frame's last chunk)
            for sock in (client, upstream):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            try:
                upstream.connect(self.target)
            except OSError:
                client.close()
                continue
            self._sockets += [client, upstream]
            self._spawn(self._pump_up, client, upstream)
            self._spawn(self._pump_down, upstream, client)

    def _pump_up(self, source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            _shut(sink)

    def _pump_down(self, source: socket.socket, sink: socket.socket) -> None:
        late: deque[tuple[float, bytes]] = deque()
        ready = threading.Condition()
        done = threading.Event()

        def writer() -> None:
            try:
                while True:
                    with ready:
                        while not late and not done.is_set():
                            ready.wait()
                        if not late:
                            return
                        when, data = late.popleft()
                    wait = when - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    sink.sendall(data)
            except OSError:
                pass
            finally:
                _shut(sink)

        self._spawn(writer)
        next_read = time.monotonic()
        try:
            while self._running.is_set():
                self._flowing.wait()
                if self.rate_bytes_per_s is not None:
                    wait = next_read - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                data = source.recv(CHUNK_BYTES)
                if not data:
                    break
                self.bytes_down += len(data)
                now = time.monotonic()
                if self.rate_bytes_per_s is not None:
                    next_read = max(next_read, now) + len(data) / self.rate_bytes_per_s
                with ready:
                    late.append((now + self.delay_s, data))
                    ready.notify()
        except OSError:
            pass
        finally:
            done.set()
            with ready:
                ready.notify()


def _shut(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_WR)
    except OSError:
        pass
