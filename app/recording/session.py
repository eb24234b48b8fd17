"""Crash-safe session store: one SQLite database (WAL) per session directory.

A session holds its metadata (bench and scene, calibration, model), its jobs with
their state history, every probe (target, timing, stop reason, features, prediction)
with its recordings as blobs (force trace, both audio channels), and the ordered event
log the review timeline replays. A probe is committed, in one transaction with its
blobs and its event, before anything else hears of it; a crash loses at most the probe
in flight. One process at a time writes a session: the writer holds an exclusive lock
on ``session.lock`` for as long as it is open (the operating system drops it when the
process dies). Opening a session after a crash marks the job that was running (or
paused) ``interrupted``, and so are the jobs still queued behind it, which never started:
``delineate scan --resume`` continues them in order.

One module because the writer, the reader and the lock share the schema and its
migrations: a change to one of them is a change to all three.
"""

from __future__ import annotations

import fcntl
import functools
import io
import json
import logging
import os
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from hardware.interfaces import (
    AudioClip,
    CameraIntrinsics,
    ProbeSettings,
    ProbeTrace,
    RgbdFrame,
    StopReason,
)

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
DB_NAME = "session.sqlite"
LOCK_NAME = "session.lock"
MIN_FREE_BYTES = 200 * 1024 * 1024
ACTIVE_STATES = ("queued", "running", "paused")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY,
    kind TEXT NOT NULL,
    spec TEXT NOT NULL,
    state TEXT NOT NULL,
    created_s REAL NOT NULL,
    updated_s REAL NOT NULL,
    message TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS job_history (
    job_id INTEGER NOT NULL REFERENCES jobs(id),
    time_s REAL NOT NULL,
    state TEXT NOT NULL,
    message TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS probes (
    id INTEGER PRIMARY KEY,
    job_id INTEGER NOT NULL REFERENCES jobs(id),
    idx INTEGER NOT NULL,
    x_mm REAL NOT NULL,
    y_mm REAL NOT NULL,
    started_s REAL NOT NULL,
    ended_s REAL NOT NULL,
    stop_reason TEXT NOT NULL,
    features TEXT NOT NULL,
    prediction TEXT,
    UNIQUE (job_id, idx)
);
CREATE TABLE IF NOT EXISTS blobs (
    probe_id INTEGER NOT NULL REFERENCES probes(id),
    name TEXT NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (probe_id, name)
);
CREATE TABLE IF NOT EXISTS keyframes (
    id INTEGER PRIMARY KEY,
    job_id INTEGER REFERENCES jobs(id),
    time_s REAL NOT NULL,
    serial TEXT NOT NULL,
    intrinsics TEXT NOT NULL,
    transform TEXT NOT NULL,
    color BLOB NOT NULL,
    depth BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    time_s REAL NOT NULL,
    kind TEXT NOT NULL,
    job_id INTEGER,
    probe_id INTEGER,
    payload TEXT NOT NULL
);
"""


class SessionError(Exception):
    """A session directory cannot be used (the message says why and what to do)."""


class SessionWriteError(SessionError):
    """Something could not be written into a session (a full disk, an I/O error); what
    was committed before it stays."""


def write_failure(directory: Path, error: BaseException) -> SessionWriteError:
    """The error for a session write that failed with ``error``: what happened, and what
    to do, in one line."""
    import errno

    text = str(error)
    if isinstance(error, sqlite3.IntegrityError):
        return SessionWriteError(
            f"the session {directory} refused a write as a duplicate ({text}): something "
            "other than this scan wrote into its database (the writer lock keeps out "
            "delineate's own commands, not a program editing the file). Everything committed "
            "before is kept; stop whatever else writes to it before scanning into it again"
        )
    full = "full" in text.lower() or getattr(error, "errno", None) == errno.ENOSPC
    what = "the disk is full" if full else f"a write failed ({text})"
    advice = (
        f"free some space, then `delineate scan --resume {directory}`"
        if full
        else "check the disk and its file system"
    )
    return SessionWriteError(
        f"the session {directory} could not be written: {what}. Everything committed "
        f"before is kept; {advice}"
    )


def default_sessions_dir() -> Path:
    """Per-user default place for sessions (``$XDG_DATA_HOME/delineate/sessions``)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "delineate" / "sessions"


def new_session_dir(parent: Path | None = None) -> Path:
    """A fresh, time-stamped session directory path (not created)."""
    parent = parent or default_sessions_dir()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    path = parent / stamp
    n = 1
    while path.exists():
        n += 1
        path = parent / f"{stamp}-{n}"
    return path


def _lock_path(directory: Path) -> Path:
    """The writer lock of the session in ``directory``: beside the database file itself
    (symbolic links resolved), so that no other path to the same database, a folder whose
    ``session.sqlite`` links to this one, takes another lock."""
    database = directory / DB_NAME
    if database.exists() or database.is_symlink():
        return database.resolve().parent / LOCK_NAME
    return directory.resolve() / LOCK_NAME


def _lock_writer(directory: Path) -> io.TextIOWrapper:
    """Take the session's writer lock (held until the returned file is closed). A
    database with more than one hard link is refused: another name of the same file
    would be another lock."""
    database = directory / DB_NAME
    if database.exists() and database.stat().st_nlink > 1:
        raise SessionError(
            f"{database} has {database.stat().st_nlink} hard links: a session is written "
            "through one path only; copy the session instead of linking it"
        )
    path = _lock_path(directory)
    handle = open(path, "a+", encoding="utf-8")  # held open: it is the lock
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.seek(0)
        owner = handle.read().strip() or "another process"
        handle.close()
        raise SessionError(
            f"{directory} is open for writing by {owner}: stop it first, or review the "
            "session read-only (delineate review)"
        ) from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"process {os.getpid()}")
    handle.flush()
    return handle


def session_in_use(directory: Path) -> bool:
    """Whether a live process holds the session open for writing."""
    path = _lock_path(directory)
    if not path.exists():
        return False
    try:
        with open(path, encoding="utf-8") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except OSError:
                return True
            fcntl.flock(handle, fcntl.LOCK_UN)
    except OSError:
        return False
    return False


def _check_writable(directory: Path) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SessionError(f"cannot create the session directory {directory}: {error}") from None
    if not os.access(directory, os.W_OK | os.X_OK):
        raise SessionError(
            f"the session directory {directory} is read-only: choose another with --session"
        )
    free = shutil.disk_usage(directory).free
    if free < MIN_FREE_BYTES:
        raise SessionError(
            f"only {free / 1e6:.0f} MB free where the session would go ({directory}); "
            f"at least {MIN_FREE_BYTES / 1e6:.0f} MB are needed"
        )


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def _unpng(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as image:
        return np.asarray(image)


def _npz(*, compress: bool = True, **arrays: Any) -> bytes:
    buffer = io.BytesIO()
    if compress:
        np.savez_compressed(buffer, **arrays)
    else:
        np.savez(buffer, **arrays)
    return buffer.getvalue()


def _unnpz(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:
        return {k: archive[k] for k in archive.files}


def encode_trace(trace: ProbeTrace) -> bytes:
    """A probe trace as compressed npz bytes (arrays plus JSON of the scalars)."""
    scalars = {
        "x_mm": trace.x_mm,
        "y_mm": trace.y_mm,
        "contact_index": trace.contact_index,
        "stop_index": trace.stop_index,
        "stop_reason": trace.stop_reason.value,
        "settings": asdict(trace.settings),
        "meta": trace.meta,
    }
    return _npz(
        time_s=trace.time_s,
        tool_z_mm=trace.tool_z_mm,
        force_n=trace.force_n,
        adc_counts=trace.adc_counts,
        scalars=np.frombuffer(json.dumps(scalars).encode(), dtype=np.uint8),
    )


def decode_trace(data: bytes) -> ProbeTrace:
    """Inverse of :func:`encode_trace`."""
    arrays = _unnpz(data)
    scalars = json.loads(arrays["scalars"].tobytes().decode())
    return ProbeTrace(
        x_mm=scalars["x_mm"],
        y_mm=scalars["y_mm"],
        time_s=arrays["time_s"],
        tool_z_mm=arrays["tool_z_mm"],
        force_n=arrays["force_n"],
        adc_counts=arrays["adc_counts"],
        contact_index=scalars["contact_index"],
        stop_index=scalars["stop_index"],
        stop_reason=StopReason(scalars["stop_reason"]),
        settings=ProbeSettings(**scalars["settings"]),
        meta=scalars["meta"],
    )


def encode_clip(clip: AudioClip) -> bytes:
    """Both microphone channels (float32) with their rate, start time and names."""
    info = {
        "rate_hz": clip.rate_hz,
        "start_s": clip.start_s,
        "channels": list(clip.channel_names),
        "overflowed": clip.overflowed,
    }
    # Microphone noise barely compresses (~7 %) and zlib would cost ~20 ms per probe.
    return _npz(
        compress=False,
        samples=clip.samples,
        info=np.frombuffer(json.dumps(info).encode(), np.uint8),
    )


def decode_clip(data: bytes) -> AudioClip:
    """Inverse of :func:`encode_clip`."""
    arrays = _unnpz(data)
    info = json.loads(arrays["info"].tobytes().decode())
    names = info["channels"]
    return AudioClip(
        samples=arrays["samples"],
        rate_hz=info["rate_hz"],
        start_s=info["start_s"],
        channel_names=(names[0], names[1]),
        overflowed=info["overflowed"],
    )


def _touch_height(trace: ProbeTrace) -> float | None:
    """Tool height at contact (or where the descent stopped without one), mm."""
    if trace.tool_z_mm.size == 0:
        return None
    at = trace.contact_index if trace.contact_index is not None else -1
    return float(trace.tool_z_mm[at])


class Session:
    """Writer of one session directory. Thread-safe; every write is its own transaction."""

    def __init__(
        self, directory: Path, connection: sqlite3.Connection, writer_lock: io.TextIOWrapper
    ) -> None:
        self.directory = directory
        self._db = connection
        self._lock = threading.Lock()
        self._writer_lock = writer_lock
        self.interrupted_jobs: list[int] = []

    @classmethod
    def _locked(cls, directory: Path) -> Session:
        writer_lock = _lock_writer(directory)
        try:
            return cls(directory, cls._connect(directory), writer_lock)
        except BaseException:
            writer_lock.close()
            raise

    @classmethod
    def create(cls, directory: Path, meta: dict[str, Any]) -> Session:
        """Make a new session in ``directory`` (refused if read-only, full or in use)."""
        _check_writable(directory)
        if (directory / DB_NAME).exists():
            raise SessionError(f"{directory} already holds a session: open it or choose another")
        session = cls._locked(directory)
        with session._lock, session._db:
            session._db.executescript(_SCHEMA)
            rows = {"schema_version": SCHEMA_VERSION, "created_s": time.time(), **meta}
            session._db.executemany(
                "INSERT INTO meta (key, value) VALUES (?, ?)",
                [(k, json.dumps(v)) for k, v in rows.items()],
            )
        return session

    @classmethod
    def open(cls, directory: Path) -> Session:
        """Open an existing session for writing (refused while another process has it
        open). Jobs left running, paused or queued by a process that stopped become
        ``interrupted``, oldest first in ``interrupted_jobs``."""
        if not (directory / DB_NAME).exists():
            raise SessionError(f"{directory} holds no session ({DB_NAME} is missing)")
        _check_writable(directory)
        session = cls._locked(directory)
        try:
            session._check_schema()
            session._interrupt_leftovers()
        except BaseException:
            session.close()
            raise
        return session

    def _interrupt_leftovers(self) -> None:
        now = time.time()
        why = {
            "running": ("the process stopped while the job was running", "found running"),
            "paused": ("the process stopped while the job was paused", "found paused"),
            "queued": ("the process stopped before the job started", "found queued"),
        }
        with self._lock, self._db:
            rows = self._db.execute(
                "SELECT id, state FROM jobs WHERE state IN ('running', 'paused', 'queued') "
                "ORDER BY id"
            ).fetchall()
            for job_id, state in rows:
                message, found = why[state]
                self._db.execute(
                    "UPDATE jobs SET state='interrupted', updated_s=?, message=? WHERE id=?",
                    (now, message, job_id),
                )
                self._db.execute(
                    "INSERT INTO job_history VALUES (?, ?, 'interrupted', ?)",
                    (job_id, now, f"{found} when the session was reopened"),
                )
            self.interrupted_jobs = [r[0] for r in rows]

    @staticmethod
    def _connect(directory: Path) -> sqlite3.Connection:
        try:
            db = sqlite3.connect(directory / DB_NAME, check_same_thread=False, timeout=10.0)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
        except sqlite3.DatabaseError as error:
            raise SessionError(f"{directory / DB_NAME} is not a usable session: {error}") from None
        return db

    def _check_schema(self) -> None:
        try:
            row = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        except sqlite3.DatabaseError as error:
            raise SessionError(f"{self.directory} is corrupt or not a session: {error}") from None
        if row is None or json.loads(row[0]) != SCHEMA_VERSION:
            raise SessionError(f"{self.directory}: unsupported session schema {row}")

    def close(self) -> None:
        """Checkpoint and close the database, and release the writer lock."""
        with self._lock:
            try:
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            except sqlite3.Error:
                pass
            self._db.close()
            self._writer_lock.close()

    # -- writing -------------------------------------------------------------------

    def _event(self, kind: str, job_id: int | None, probe_id: int | None, payload: dict) -> None:
        self._db.execute(
            "INSERT INTO events (time_s, kind, job_id, probe_id, payload) VALUES (?, ?, ?, ?, ?)",
            (time.time(), kind, job_id, probe_id, json.dumps(payload)),
        )

    def add_job(self, kind: str, spec: dict[str, Any]) -> int:
        """Store a job description (queued); returns its id."""
        now = time.time()
        with self._lock, self._db:
            cursor = self._db.execute(
                "INSERT INTO jobs (kind, spec, state, created_s, updated_s) VALUES (?, ?, ?, ?, ?)",
                (kind, json.dumps(spec), "queued", now, now),
            )
            job_id = int(cursor.lastrowid or 0)
        return job_id

    def set_job_state(
        self, job_id: int, state: str, message: str = "", *, continuable: bool = False
    ) -> None:
        """Record a job's new state in its row, its history and the event log;
        ``continuable``: a failure whose plan ``scan --resume`` may continue."""
        now = time.time()
        payload: dict[str, Any] = {"state": state, "message": message}
        if continuable:
            payload["continuable"] = True
        with self._lock, self._db:
            self._db.execute(
                "UPDATE jobs SET state=?, updated_s=?, message=? WHERE id=?",
                (state, now, message, job_id),
            )
            self._db.execute(
                "INSERT INTO job_history VALUES (?, ?, ?, ?)", (job_id, now, state, message)
            )
            self._event("job_state", job_id, None, payload)

    def record_probe(
        self,
        job_id: int,
        index: int,
        trace: ProbeTrace,
        clip: AudioClip | None,
        features: dict[str, float],
    ) -> int:
        """Commit one probe with its blobs and event; returns the probe id."""
        trace_blob = encode_trace(trace)
        clip_blob = encode_clip(clip) if clip is not None else None
        started = float(trace.time_s[0]) if trace.time_s.size else 0.0
        ended = float(trace.time_s[-1]) if trace.time_s.size else 0.0
        with self._lock, self._db:
            cursor = self._db.execute(
                "INSERT INTO probes (job_id, idx, x_mm, y_mm, started_s, ended_s, stop_reason, "
                "features) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    job_id,
                    index,
                    trace.x_mm,
                    trace.y_mm,
                    started,
                    ended,
                    trace.stop_reason.value,
                    json.dumps(features),
                ),
            )
            probe_id = int(cursor.lastrowid or 0)
            self._db.execute("INSERT INTO blobs VALUES (?, 'trace', ?)", (probe_id, trace_blob))
            if clip_blob is not None:
                self._db.execute("INSERT INTO blobs VALUES (?, 'audio', ?)", (probe_id, clip_blob))
            self._event(
                "probe",
                job_id,
                probe_id,
                {
                    "index": index,
                    "x_mm": trace.x_mm,
                    "y_mm": trace.y_mm,
                    "z_mm": _touch_height(trace),
                    "stop_reason": trace.stop_reason.value,
                    "features": features,
                },
            )
        return probe_id

    def record_prediction(
        self, probe_id: int, probabilities: dict[str, float], predicted: str
    ) -> None:
        """Attach a classifier's output to a stored probe."""
        payload = {"probabilities": probabilities, "predicted": predicted}
        with self._lock, self._db:
            self._db.execute(
                "UPDATE probes SET prediction=? WHERE id=?", (json.dumps(payload), probe_id)
            )
            job = self._db.execute("SELECT job_id FROM probes WHERE id=?", (probe_id,)).fetchone()
            self._event("prediction", job[0] if job else None, probe_id, payload)

    def record_keyframe(
        self,
        job_id: int | None,
        frame: RgbdFrame,
        transform: np.ndarray,
        *,
        tool_mm: tuple[float, float, float] | None = None,
    ) -> int:
        """Store an RGB-D keyframe (colour PNG, 16-bit depth PNG in mm) with its pose.
        ``tool_mm``: where the tool tip was (stage frame, mm) when the frame was taken,
        if known; kept in the keyframe's event (``tool_mm``) so a review can mask the
        tool out of the cloud as the live feed does."""
        color = _png(frame.color)
        depth = _png(np.clip(np.round(frame.depth_mm), 0, 65535).astype(np.uint16))
        intrinsics = asdict(frame.intrinsics)
        with self._lock, self._db:
            cursor = self._db.execute(
                "INSERT INTO keyframes (job_id, time_s, serial, intrinsics, transform, color, "
                "depth) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    job_id,
                    frame.time_s,
                    frame.serial,
                    json.dumps(intrinsics),
                    json.dumps(np.asarray(transform, dtype=float).tolist()),
                    color,
                    depth,
                ),
            )
            keyframe_id = int(cursor.lastrowid or 0)
            payload: dict[str, Any] = {"keyframe_id": keyframe_id}
            if tool_mm is not None:
                payload["tool_mm"] = [float(v) for v in tool_mm]
            self._event("keyframe", job_id, None, payload)
        return keyframe_id

    # -- reading back for resume ----------------------------------------------------

    def job(self, job_id: int) -> dict[str, Any]:
        """A job's row: id, kind, spec (dict), state, message."""
        return SessionReader.from_connection(self._db, self.directory).job(job_id)

    def next_index(self, job_id: int) -> int:
        """Index of the first target not yet probed (probes are committed in order)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT idx FROM probes WHERE job_id=? ORDER BY idx", (job_id,)
            ).fetchall()
        indices = [r[0] for r in rows]
        if indices != list(range(len(indices))):
            raise SessionError(f"job {job_id} has a gap or duplicate in its probes: {indices}")
        return len(indices)


def _reading(method: Callable[..., Any]) -> Callable[..., Any]:
    """A reader method whose database errors (a damaged file: bad pages, text that is not
    UTF-8) and undecodable rows become one ``SessionError`` that names the session."""

    @functools.wraps(method)
    def read(self: SessionReader, *args: Any, **kwargs: Any) -> Any:
        try:
            return method(self, *args, **kwargs)
        except sqlite3.DatabaseError as error:
            raise SessionError(f"{self.directory}: corrupt ({error})") from None

    return read


def _open_read_only(directory: Path) -> sqlite3.Connection:
    """The session's database, read-only. In a folder or file this process cannot write
    (an archive, a colleague's share) SQLite cannot make the WAL's shared-memory file, so
    it is opened as immutable instead: everything checkpointed is read."""
    path = directory / DB_NAME
    try:
        if not os.access(path, os.R_OK):
            raise SessionError(f"{directory}: cannot read {DB_NAME} (permission denied)")
    except OSError as error:
        raise SessionError(f"{directory}: cannot read {DB_NAME} ({error})") from None
    last: sqlite3.DatabaseError | None = None
    for query in ("mode=ro", "mode=ro&immutable=1"):
        db = sqlite3.connect(
            f"{path.resolve().as_uri()}?{query}", uri=True, check_same_thread=False
        )
        try:
            db.execute("SELECT count(*) FROM meta").fetchone()
            if "immutable" in query and Path(f"{path}-wal").exists():
                log.warning(
                    "%s is read-only: its last writes, still in %s-wal, cannot be read",
                    directory,
                    DB_NAME,
                )
            return db
        except sqlite3.OperationalError as error:
            db.close()
            last = error
            if "readonly" in str(error) or "unable to open" in str(error):
                continue  # a read-only folder: try immutable
            break
        except sqlite3.DatabaseError as error:
            db.close()
            last = error
            break
    raise SessionError(f"{directory}: corrupt or not a session ({last})")


class SessionReader:
    """Read-only access: ordered events for review, tables for training, blobs. Opens
    sessions in read-only folders too; a damaged one raises ``SessionError`` naming the
    session and, where it can, the row."""

    def __init__(self, directory: Path) -> None:
        try:
            present = (directory / DB_NAME).exists()
        except OSError as error:
            raise SessionError(f"{directory}: cannot look inside ({error})") from None
        if not present:
            raise SessionError(f"{directory} holds no session ({DB_NAME} is missing)")
        self.directory = directory
        self._db = _open_read_only(directory)

    def _json(self, text: Any, what: str) -> Any:
        try:
            return json.loads(text)
        except (TypeError, ValueError) as error:
            raise SessionError(
                f"{self.directory}: corrupt ({what} is not valid JSON: {error})"
            ) from None

    @classmethod
    def from_connection(cls, db: sqlite3.Connection, directory: Path) -> SessionReader:
        reader = cls.__new__(cls)
        reader.directory = directory
        reader._db = db
        return reader

    def close(self) -> None:
        self._db.close()

    @_reading
    def meta(self) -> dict[str, Any]:
        """The session's metadata."""
        return {
            k: self._json(v, f"meta {k!r}")
            for k, v in self._db.execute("SELECT key, value FROM meta")
        }

    @_reading
    def jobs(self) -> list[dict[str, Any]]:
        """Every job: id, kind, spec, state, message, probe count, history and whether a
        failed one can be continued (``continuable``)."""
        rows = self._db.execute("SELECT id FROM jobs ORDER BY id").fetchall()
        return [self.job(r[0]) for r in rows]

    @_reading
    def job(self, job_id: int) -> dict[str, Any]:
        row = self._db.execute(
            "SELECT id, kind, spec, state, message, created_s, updated_s FROM jobs WHERE id=?",
            (job_id,),
        ).fetchone()
        if row is None:
            raise SessionError(f"{self.directory} has no job {job_id}")
        count = self._db.execute("SELECT count(*) FROM probes WHERE job_id=?", (job_id,)).fetchone()
        history = self._db.execute(
            "SELECT time_s, state, message FROM job_history WHERE job_id=? ORDER BY rowid",
            (job_id,),
        ).fetchall()
        last_state = self._db.execute(
            "SELECT payload FROM events WHERE kind='job_state' AND job_id=? ORDER BY seq DESC "
            "LIMIT 1",
            (job_id,),
        ).fetchone()
        continuable = False
        if last_state is not None and row[3] == "failed":
            payload = self._json(last_state[0], f"job {row[0]}'s last state event")
            continuable = isinstance(payload, dict) and payload.get("continuable") is True
        return {
            "id": row[0],
            "kind": row[1],
            "spec": self._json(row[2], f"the spec of job {row[0]}"),
            "state": row[3],
            "message": row[4],
            "created_s": row[5],
            "updated_s": row[6],
            "probes": count[0],
            "history": [{"time_s": t, "state": s, "message": m} for t, s, m in history],
            "continuable": continuable,
        }

    @_reading
    def probes(self, job_id: int | None = None) -> list[dict[str, Any]]:
        """Probe rows in commit order: id, job, index, x, y, times, stop reason, features,
        prediction."""
        query = (
            "SELECT id, job_id, idx, x_mm, y_mm, started_s, ended_s, stop_reason, features, "
            "prediction FROM probes"
        )
        args: tuple = ()
        if job_id is not None:
            query += " WHERE job_id=?"
            args = (job_id,)
        rows = self._db.execute(query + " ORDER BY id", args).fetchall()
        return [
            {
                "id": r[0],
                "job_id": r[1],
                "index": r[2],
                "x_mm": r[3],
                "y_mm": r[4],
                "started_s": r[5],
                "ended_s": r[6],
                "stop_reason": r[7],
                "features": self._json(r[8], f"the features of probe {r[0]}"),
                "prediction": self._json(r[9], f"the prediction of probe {r[0]}") if r[9] else None,
            }
            for r in rows
        ]

    def events(self, skipped: list[str] | None = None) -> Iterator[dict[str, Any]]:
        """The event log in order (the review timeline replays it). ``skipped``: if
        given, an event whose payload or time is unreadable is left out and described
        there, instead of raising ``SessionError``."""
        try:
            for seq, t, kind, job, probe, payload in self._db.execute(
                "SELECT seq, time_s, kind, job_id, probe_id, payload FROM events ORDER BY seq"
            ):
                try:
                    decoded = self._json(payload, f"event {seq}")
                    if not isinstance(t, int | float) or not isinstance(decoded, dict):
                        raise SessionError(
                            f"{self.directory}: corrupt (event {seq} has no time or payload)"
                        )
                except SessionError as error:
                    if skipped is None:
                        raise
                    skipped.append(f"event {seq} ({kind}): {error}")
                    continue
                yield {
                    "seq": seq,
                    "time_s": t,
                    "kind": kind,
                    "job_id": job,
                    "probe_id": probe,
                    "payload": decoded,
                }
        except sqlite3.DatabaseError as error:
            raise SessionError(f"{self.directory}: corrupt ({error})") from None

    @_reading
    def _blob(self, probe_id: int, name: str) -> bytes | None:
        row = self._db.execute(
            "SELECT data FROM blobs WHERE probe_id=? AND name=?", (probe_id, name)
        ).fetchone()
        return None if row is None else bytes(row[0])

    def trace(self, probe_id: int) -> ProbeTrace:
        """The force trace of a stored probe."""
        data = self._blob(probe_id, "trace")
        if data is None:
            raise SessionError(f"probe {probe_id} has no stored trace")
        return decode_trace(data)

    def clip(self, probe_id: int) -> AudioClip | None:
        """Both microphone channels of a stored probe, if it had audio."""
        data = self._blob(probe_id, "audio")
        return None if data is None else decode_clip(data)

    def keyframe_index(self) -> list[tuple[int, int | None, float]]:
        """Every keyframe's id, job and time (s), without loading its images."""
        return [
            (int(k), j, float(t))
            for k, j, t in self._db.execute("SELECT id, job_id, time_s FROM keyframes ORDER BY id")
        ]

    def keyframe(self, keyframe_id: int) -> tuple[RgbdFrame, np.ndarray]:
        """One keyframe (depth in mm) and its ``T_stage_from_camera`` (4x4)."""
        row = self._db.execute(
            "SELECT id, time_s, serial, intrinsics, transform, color, depth FROM keyframes "
            "WHERE id=?",
            (keyframe_id,),
        ).fetchone()
        if row is None:
            raise SessionError(f"{self.directory} has no keyframe {keyframe_id}")
        return self._keyframe_row(row)

    def _keyframe_row(self, row: Any) -> tuple[RgbdFrame, np.ndarray]:
        kid, time_s, serial, intr, transform, color, depth = row
        info = json.loads(intr)
        info["coeffs"] = tuple(info["coeffs"])
        frame = RgbdFrame(
            color=_unpng(bytes(color)),
            depth_mm=_unpng(bytes(depth)).astype(np.float32),
            intrinsics=CameraIntrinsics(**info),
            time_s=time_s,
            frame_number=kid,
            serial=serial,
        )
        return frame, np.array(json.loads(transform))

    def keyframes(self) -> list[tuple[int, RgbdFrame, np.ndarray]]:
        """Every keyframe: id, the frame (depth in mm), and ``T_stage_from_camera`` (4x4)."""
        rows = self._db.execute(
            "SELECT id, time_s, serial, intrinsics, transform, color, depth FROM keyframes "
            "ORDER BY id"
        ).fetchall()
        return [(int(row[0]), *self._keyframe_row(row)) for row in rows]

    def feature_table(self) -> tuple[list[str], list[dict[str, Any]]]:
        """Columns and rows of the features table (one row per probe with features)."""
        rows = []
        names: list[str] = []
        for probe in self.probes():
            row = {
                "probe_id": probe["id"],
                "job_id": probe["job_id"],
                "index": probe["index"],
                "x_mm": probe["x_mm"],
                "y_mm": probe["y_mm"],
                "stop_reason": probe["stop_reason"],
                **probe["features"],
            }
            for key in row:
                if key not in names:
                    names.append(key)
            rows.append(row)
        return names, rows
