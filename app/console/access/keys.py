"""Who may reach the console at all: the access file (observer key and operator token)
and the web origins a browser's socket may come from.

The access file is TOML, readable by its owner only (mode 0600)::

    observer_key = "..."     # lets a browser watch (and review)
    operator_token = "..."   # lets one browser command the bench
    proxy_key = "..."        # optional: what the https proxy proves itself with

``delineate serve`` and ``delineate review`` read it (making it on first use) and keep
watching it: ``delineate access rotate`` writes new values, and a running console
cuts every browser that was let in with the old ones. Nothing here is ever logged.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import os
import secrets
import stat
import tempfile
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from hardware.errors import SceneError
from hardware.sim.fields import load_toml

log = logging.getLogger(__name__)

PROXY_HEADER = "X-Delineate-Proxy"
"""The request header in which the https proxy sends the proxy key."""
MIN_SECRET_CHARS = 16
"""Shortest observer key or operator token accepted from the access file, characters."""
WATCH_INTERVAL_S = 1.0
"""How often a running console looks at the access file, s."""
_SECRET_ALPHABET = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")


class AccessError(ValueError):
    """The access file or an origin is unusable; the message says why and what to do."""


@dataclass(frozen=True)
class Keys:
    """The secrets of one console: ``observer_key`` (``None``: anyone who reaches the
    port may watch) and ``operator_token``."""

    observer_key: str | None
    operator_token: str
    proxy_key: str | None = None
    """What the https proxy ``delineate proxy`` configured sends in ``PROXY_HEADER``:
    only a socket carrying it is the proxy's, whose ``X-Real-IP`` is believed
    (``None``: every loopback socket is, as before the proxy had a key)."""

    def admits(self, attempt: str) -> bool:
        """Whether ``attempt`` is the observer key (constant time)."""
        if self.observer_key is None:
            return True
        return hmac.compare_digest(attempt.strip().encode(), self.observer_key.encode())

    def is_proxy(self, presented: str | None) -> bool:
        """Whether ``presented`` (a socket's ``PROXY_HEADER``) is the proxy key
        (constant time); ``False`` without a proxy key."""
        if self.proxy_key is None or presented is None:
            return False
        return hmac.compare_digest(presented.strip().encode(), self.proxy_key.encode())

    def is_operator_token(self, attempt: str) -> bool:
        """Whether ``attempt`` is the operator token (constant time)."""
        return hmac.compare_digest(attempt.strip().encode(), self.operator_token.encode())


def new_secret() -> str:
    """A fresh key or token: 128 random bits, URL-safe (22 characters)."""
    return secrets.token_urlsafe(16)


def default_access_file() -> Path:
    """``$XDG_CONFIG_HOME/delineate/access.toml`` (``~/.config`` without it)."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "delineate" / "access.toml"


def _check_secret(name: str, value: object, path: Path) -> str:
    if not isinstance(value, str):
        raise AccessError(f"{path}: {name} must be text")
    if len(value) < MIN_SECRET_CHARS:
        raise AccessError(
            f"{path}: {name} is {len(value)} characters; at least {MIN_SECRET_CHARS} are "
            "needed (delineate access rotate writes good ones)"
        )
    if not set(value) <= _SECRET_ALPHABET:
        raise AccessError(f"{path}: {name} may hold only letters, digits, '-' and '_'")
    return value


def read_keys(path: Path) -> Keys:
    """The keys in the access file at ``path``; ``AccessError`` if it is missing,
    readable by others than its owner, or malformed (nothing is changed)."""
    try:
        info = path.stat()
    except FileNotFoundError:
        raise AccessError(f"{path} does not exist (delineate access rotate makes it)") from None
    if not stat.S_ISREG(info.st_mode):
        raise AccessError(f"{path} is not a regular file")
    if info.st_mode & 0o077:
        raise AccessError(
            f"{path} can be read by other users (mode {stat.S_IMODE(info.st_mode):o}); "
            f"make it private with: chmod 600 {path}"
        )
    try:
        table = load_toml(path)
    except SceneError as error:
        raise AccessError(f"not a valid access file: {error}") from None
    unknown = sorted(set(table) - {"observer_key", "operator_token", "proxy_key"})
    if unknown:
        raise AccessError(f"{path}: unknown entries {', '.join(unknown)}")
    for name in ("observer_key", "operator_token"):
        if name not in table:
            raise AccessError(f"{path}: {name} is missing")
    return Keys(
        observer_key=_check_secret("observer_key", table["observer_key"], path),
        operator_token=_check_secret("operator_token", table["operator_token"], path),
        proxy_key=(
            _check_secret("proxy_key", table["proxy_key"], path) if "proxy_key" in table else None
        ),
    )


def write_keys(path: Path, keys: Keys) -> None:
    """Write ``keys`` to ``path`` atomically, readable by its owner only (its folder
    is made private too if this makes it)."""
    if keys.observer_key is None:
        raise AccessError("an access file always holds an observer key")
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    text = f'observer_key = "{keys.observer_key}"\noperator_token = "{keys.operator_token}"\n'
    if keys.proxy_key is not None:
        text += f'proxy_key = "{keys.proxy_key}"\n'
    descriptor, temporary = tempfile.mkstemp(prefix=".access-", dir=path.parent)
    try:
        os.fchmod(descriptor, 0o600)
        with os.fdopen(descriptor, "w", encoding="utf-8") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def load_or_create_keys(path: Path) -> tuple[Keys, bool]:
    """The keys at ``path``, made with fresh secrets if the file does not exist yet;
    and whether it was made now."""
    if not path.exists():
        keys = Keys(observer_key=new_secret(), operator_token=new_secret())
        write_keys(path, keys)
        return keys, True
    return read_keys(path), False


def rotate_keys(path: Path, *, observer: bool = True, operator: bool = True) -> Keys:
    """Replace the observer key and/or the operator token at ``path`` with fresh ones
    (a missing file is made; a broken one is replaced if both are); returns the new
    keys."""
    partial = not (observer and operator)
    old = read_keys(path) if partial and path.exists() else None
    if old is None and path.exists():
        try:
            old_proxy = read_keys(path).proxy_key
        except AccessError:
            old_proxy = None
    else:
        old_proxy = old.proxy_key if old is not None else None
    keys = Keys(
        observer_key=new_secret() if observer or old is None else old.observer_key,
        operator_token=new_secret() if operator or old is None else old.operator_token,
        proxy_key=old_proxy,  # the proxy's configuration keeps working
    )
    write_keys(path, keys)
    return keys


def keys_with_proxy_key(path: Path) -> Keys:
    """The keys at ``path`` (made if missing) with a proxy key, made now if they had
    none (``delineate proxy`` writes it into the proxy's configuration)."""
    keys, _ = load_or_create_keys(path)
    if keys.proxy_key is None:
        keys = Keys(keys.observer_key, keys.operator_token, proxy_key=new_secret())
        write_keys(path, keys)
    return keys


class KeyWatcher:
    """Follows the access file: ``keys`` is what it holds now, and ``on_change(keys)``
    runs (on the watcher's thread) when it changed. A file made unusable meanwhile is
    reported once through ``on_error`` and the old keys stay."""

    def __init__(
        self,
        path: Path,
        keys: Keys,
        on_change: Callable[[Keys], None],
        *,
        on_error: Callable[[str], None] = lambda _message: None,
        interval_s: float = WATCH_INTERVAL_S,
    ) -> None:
        self.path = path
        self.keys = keys
        self._on_change = on_change
        self._on_error = on_error
        self._interval_s = interval_s
        self._stamp = self._read_stamp()
        self._last_error = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="access-file", daemon=True)

    def _read_stamp(self) -> tuple[int, int, int] | None:
        try:
            info = self.path.stat()
        except OSError:
            return None
        return (info.st_ino, info.st_mtime_ns, info.st_size)

    def start(self) -> KeyWatcher:
        self._thread.start()
        return self

    def check(self) -> bool:
        """Look at the file now; returns whether the keys changed."""
        stamp = self._read_stamp()
        if stamp == self._stamp:
            return False
        try:
            keys = read_keys(self.path)
        except AccessError as error:
            if str(error) != self._last_error:
                self._last_error = str(error)
                self._on_error(str(error))
            return False
        self._stamp, self._last_error = stamp, ""
        if keys == self.keys:
            return False
        self.keys = keys
        try:
            self._on_change(keys)
        except Exception:  # the watcher must outlive one failed hand-over
            log.exception("applying the new access keys failed")
        return True

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            self.check()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)


# -- origins ---------------------------------------------------------------------------

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")


def origin_of(url: str) -> str:
    """The web origin of ``url`` as a browser sends it in ``Origin``:
    ``scheme://host[:port]``, lower case, without a default port. ``AccessError``
    for anything but an http(s) URL with a host."""
    parts = urlsplit(url.strip())
    scheme = parts.scheme.lower()
    if scheme not in ("http", "https") or not parts.hostname:
        raise AccessError(f"{url!r} is not an http:// or https:// address with a host")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise AccessError(f"{url!r}: give the origin only (scheme, host and port), no path")
    try:
        port = parts.port
    except ValueError:
        raise AccessError(f"{url!r} has an invalid port") from None
    host = parts.hostname.lower()
    if ":" in host:
        host = f"[{host}]"
    default = {"http": 80, "https": 443}[scheme]
    return f"{scheme}://{host}" + (f":{port}" if port not in (None, default) else "")


def allowed_origins(
    host: str, port: int, *, public_url: str | None = None, urls: Iterable[str] = ()
) -> frozenset[str]:
    """The origins a browser's socket may come from, for a console listening on
    ``host:port``: its public origin (``public_url``, what a proxy in front serves);
    without one, the origins of ``urls`` (the addresses it prints) and, when it
    listens on loopback (or on every interface), the loopback origins."""
    if public_url is not None:
        return frozenset({origin_of(public_url)})
    origins = {origin_of(url) for url in urls}
    if is_loopback(host) or host in ("0.0.0.0", "::", ""):  # a wildcard includes loopback
        origins |= {origin_of(f"http://{name}:{port}") for name in LOOPBACK_HOSTS}
    return frozenset(origins)


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or address to listen on) is this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
