"""The trained models a review offers, checked in the background and loaded once.

A ``.skops`` file beside the sessions is untrusted (anyone with write access to a shared
folder can drop one there), so each is loaded and checked by ``analysis.models.load``
before it is offered. That takes a moment per file, and a browser's first page must not
wait for it: :class:`ModelShelf` checks new and changed files on one thread of its own,
offers each once it has passed, and keeps the model it loaded for re-classifying, so no
file is loaded twice.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from analysis.models import Model

log = logging.getLogger(__name__)

_Key = tuple[Path, int, int]
"""A file as checked: its path, modification time (ns) and size; a change is a new key."""
KEPT_MODELS = 8
"""Loaded models kept for re-classifying (the least recently used go first; an accepted
file whose model was let go is loaded again when used)."""


class ModelShelf:
    """The ``.skops`` models in ``directories`` (listed again on each call) plus the
    ``extra`` files, offered once ``analysis.models.load`` accepts them. Calling the
    shelf lists the models offered now and never waits for a check; ``on_change``
    listeners hear when a check has changed what is offered."""

    def __init__(self, directories: list[Path], extra: list[Path]) -> None:
        self.directories = list(directories)
        self.extra = list(extra)
        self._lock = threading.Lock()
        self._accepted: set[_Key] = set()
        self._loaded: OrderedDict[_Key, Model] = OrderedDict()
        self._refused: dict[_Key, str] = {}
        self._queued: set[_Key] = set()
        self._pending: list[_Key] = []
        self._wake = threading.Condition(self._lock)
        self._listeners: list[Callable[[], None]] = []
        self._closed = False
        self._thread: threading.Thread | None = None

    def __call__(self) -> list[Path]:
        """The models offered now (one per file name, the first found), in listing order;
        files not yet checked are queued for checking."""
        offered: dict[str, Path] = {}
        present: set[_Key] = set()
        for path in self._candidates():
            key = _key_of(path)
            if key is None:
                continue
            present.add(key)
            if path.name in offered:
                continue
            with self._lock:
                if key in self._accepted:
                    offered[path.name] = path
                elif key not in self._refused and key not in self._queued:
                    self._queue(key)
        with self._lock:  # files gone or rewritten: forget what was kept of them
            for table in (self._loaded, self._refused):
                for key in [k for k in table if k not in present]:
                    del table[key]
            self._accepted &= present
        return list(offered.values())

    def load(self, path: Path) -> Model:
        """The model in ``path``: the one its check loaded if the file is unchanged,
        otherwise loaded now (``ModelError`` if refused)."""
        from analysis.models import ModelError, load

        key = _key_of(path)
        with self._lock:
            if key is not None and key in self._loaded:
                self._loaded.move_to_end(key)
                return self._loaded[key]
            if key is not None and key in self._refused:
                raise ModelError(self._refused[key])
        model = load(path)
        if key is not None:
            with self._lock:
                self._keep(key, model)
        return model

    def _keep(self, key: _Key, model: Model) -> None:
        """Keep ``model`` as ``key``'s, the least recently used past ``KEPT_MODELS``
        let go (lock held)."""
        self._accepted.add(key)
        self._loaded[key] = model
        self._loaded.move_to_end(key)
        while len(self._loaded) > KEPT_MODELS:
            self._loaded.popitem(last=False)

    def on_change(self, listener: Callable[[], None]) -> Callable[[], None]:
        """Call ``listener`` (on the shelf's thread) after a check that changed what is
        offered; returns a function that stops it."""
        with self._lock:
            self._listeners.append(listener)

        def stop() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return stop

    def wait_checked(self, timeout_s: float) -> bool:
        """Queue every model file now there and wait until all are checked (``False`` if
        ``timeout_s`` passed first)."""
        self()
        with self._wake:
            return self._wake.wait_for(lambda: not self._queued, timeout_s)

    def close(self) -> None:
        """Stop checking; a check under way finishes on its own."""
        with self._wake:
            self._closed = True
            self._wake.notify_all()

    def _candidates(self) -> list[Path]:
        found = list(self.extra)
        for directory in self.directories:
            try:
                if directory.is_dir():
                    found += sorted(directory.glob("*.skops"))
            except OSError:  # a folder that went away or cannot be read: nothing there
                continue
        return [p for p in found if not p.name.startswith(".")]

    def _queue(self, key: _Key) -> None:
        """Queue ``key`` for the checking thread (started on first use); lock held."""
        self._queued.add(key)
        self._pending.append(key)
        if self._thread is None:
            self._thread = threading.Thread(target=self._check_all, name="models", daemon=True)
            self._thread.start()
        self._wake.notify_all()

    def _check_all(self) -> None:
        from analysis.models import ModelError, load

        while True:
            with self._wake:
                self._wake.wait_for(lambda: self._pending or self._closed)
                if self._closed:
                    return
                key = self._pending.pop(0)
            path = key[0]
            reason: str | None = None
            model: Model | None = None
            try:
                model = load(path)
            except ModelError as error:
                reason = str(error)
            except Exception as error:  # a file gone or unreadable mid-check
                reason = f"{path}: {type(error).__name__}: {error}"
            with self._wake:
                self._drop_older(path)
                if model is not None:
                    self._keep(key, model)
                else:
                    self._refused[key] = reason or f"{path} could not be loaded"
                    log.warning("not offering the model %s: %s", path, self._refused[key])
                self._queued.discard(key)
                listeners = list(self._listeners)
                self._wake.notify_all()
            for listener in listeners:
                try:
                    listener()
                except Exception:
                    log.exception("a model listing listener failed")

    def _drop_older(self, path: Path) -> None:
        """Forget earlier versions of ``path`` (lock held), so a file rewritten many
        times keeps one model in memory."""
        for table in (self._loaded, self._refused):
            for old in [k for k in table if k[0] == path]:
                del table[old]
        self._accepted = {k for k in self._accepted if k[0] != path}


def _key_of(path: Path) -> _Key | None:
    try:
        stat = path.stat()
    except OSError:
        return None
    return (path, stat.st_mtime_ns, stat.st_size)
