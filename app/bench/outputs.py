"""Where the CLI may write: never into a session, never over a file it did not make.

``train --out``, ``export --out``, ``calibrate --out`` and ``report --out`` check their
target here before any work is done: a path inside a session directory (one holding
``session.sqlite``) is refused, and so is an existing file or folder that is not of the
command's own kind; one of its own kind is replaced only with ``--force``. A folder
``report`` or ``export`` writes keeps a manifest of their files (:data:`MANIFEST_NAME`):
anything else in it makes them refuse, naming it. What they
write goes through :func:`write_atomically`, so a crash leaves the old file or the new
one, never half of either.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

SESSION_DATABASE = "session.sqlite"


class OutputError(ValueError):
    """A command was asked to write where it must not; nothing was written."""


def session_holding(path: Path) -> Path | None:
    """The session directory ``path`` is in (or is), or ``None``."""
    for candidate in (path, *path.parents):
        try:
            if (candidate / SESSION_DATABASE).is_file():
                return candidate
        except OSError:  # an unreadable parent: not a session we can see
            continue
    return None


def check_output(
    path: Path,
    *,
    what: str,
    is_own: Callable[[Path], bool],
    force: bool,
    directory: bool = False,
    foreign: Callable[[Path], list[str]] | None = None,
) -> Path:
    """Refuse (``OutputError``, nothing written) ``path`` as the output of a command that
    writes ``what``, if it lies in a session, or exists and is not ``what`` (``is_own``),
    or is ``what`` and ``force`` is off. ``directory``: the output is a folder, and an
    empty existing one is fine; ``foreign(folder)`` names what in it the command did not
    write, for the refusal. Returns the path, resolved."""
    resolved = path.expanduser().resolve()
    session = session_holding(resolved if resolved.exists() else resolved.parent)
    if session is not None:
        raise OutputError(
            f"{path} is inside the session {session}: a session is written only by the "
            f"bench; write the {what} somewhere else"
        )
    if not resolved.exists() and not resolved.is_symlink():
        return resolved
    if directory:
        if not resolved.is_dir():
            raise OutputError(f"{path} exists and is not a folder; choose another --out")
        if not any(resolved.iterdir()):
            return resolved
    elif resolved.is_dir():
        raise OutputError(f"{path} is a folder; --out names the {what} file to write")
    a_what = f"{'an' if what[0] in 'aeiou' else 'a'} {what}"
    if not is_own(resolved):
        strangers = foreign(resolved) if foreign is not None and resolved.is_dir() else []
        if strangers:
            raise foreign_files_error(path, what, strangers)
        raise OutputError(
            f"{path} exists and is not {a_what} delineate wrote: it is left alone; "
            "choose another --out"
        )
    if not force:
        raise OutputError(f"{path} already holds {a_what}; --force replaces it")
    return resolved


def foreign_files_error(folder: Path, command: str, names: list[str]) -> OutputError:
    """The refusal of ``folder`` as ``command``'s output because it holds ``names``,
    which ``command`` did not write (the first five named)."""
    shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
    return OutputError(
        f"{folder} holds what {command} did not write ({shown}): it is left alone; "
        "move those away or choose another --out"
    )


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def write_atomically(path: Path) -> Iterator[Path]:
    """A temporary file beside ``path`` to write to by name; on success it replaces
    ``path`` in one rename (after an fsync), on failure it is removed and ``path`` is
    left as it was."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    os.close(handle)
    temporary = Path(name)
    try:
        yield temporary
        os.chmod(temporary, 0o666 & ~_umask())
        with open(temporary, "rb") as written:
            os.fsync(written.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


@contextmanager
def write_directory_atomically(path: Path) -> Iterator[Path]:
    """A temporary folder beside ``path`` to fill; on success it takes ``path``'s place
    (an old ``path`` is moved aside first and removed after), on failure it is removed
    and ``path`` is left as it was."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    old: Path | None = None
    try:
        yield temporary
        os.chmod(temporary, 0o777 & ~_umask())
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / path.name)
        os.replace(temporary, path)
    except BaseException:
        if old is not None and (old / path.name).exists() and not path.exists():
            os.replace(old / path.name, path)  # put the old one back
        raise
    finally:
        shutil.rmtree(temporary, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def move_into(files: list[Path], folder: Path, *, force: bool) -> None:
    """Move ``files`` (written elsewhere on the same file system) into ``folder``, each in
    one rename. A name ``folder`` already holds is refused (``OutputError``, nothing
    moved) unless ``force``; the check comes first, for all of them."""
    taken = [f.name for f in files if (folder / f.name).exists()]
    if taken and not force:
        shown = ", ".join(taken[:3]) + (" ..." if len(taken) > 3 else "")
        raise OutputError(f"{folder} already holds {shown}; --force replaces them")
    for file in files:
        os.replace(file, folder / file.name)


def is_model_file(path: Path) -> bool:
    """Whether ``path`` is a model file ``train`` wrote (one ``load`` accepts)."""
    from analysis.models import is_loadable

    return path.suffix == ".skops" and is_loadable(path) is None


def is_calibration_file(path: Path) -> bool:
    """Whether ``path`` is a calibration file ``calibrate`` wrote."""
    from app.bench.calibration import CalibrationError, load_calibration

    try:
        load_calibration(path)
    except (CalibrationError, OSError, ValueError):
        return False
    return True


EXPORT_PATTERNS = ("features.csv", "features.parquet", "*.wav", "*.ply", "*.mcap")


MANIFEST_NAME = ".delineate-manifest.json"
"""The list a folder-writing command (``report``, ``export``) keeps of the files it
wrote there; only those are ever replaced."""


def read_manifest(folder: Path, command: str) -> set[str] | None:
    """The names the manifest in ``folder`` lists as ``command``'s, or ``None`` if it has
    none (a folder an older delineate wrote), one of another command's, or one that
    cannot be read as a list of names."""
    try:
        data = json.loads((folder / MANIFEST_NAME).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("written_by") != command:
        return None
    files = data.get("files")
    if not isinstance(files, list) or not all(isinstance(n, str) for n in files):
        return None
    return set(files)


def record_in_manifest(folder: Path, names: list[str], *, command: str) -> None:
    """Add ``names`` (files ``command`` writes into ``folder``) to its manifest."""
    listed = read_manifest(folder, command) or set()
    with write_atomically(folder / MANIFEST_NAME) as temporary:
        temporary.write_text(
            json.dumps({"written_by": command, "files": sorted(listed | set(names))}, indent=1)
        )


def strangers(
    path: Path,
    command: str,
    patterns: tuple[str, ...],
    scratch_prefix: str = "",
    folders: tuple[str, ...] = (),
) -> list[str]:
    """What in the folder ``path`` ``command`` did not write: entries its manifest does
    not list (in a folder without one of its own, an older delineate's: files matching
    none of its ``patterns`` and folders not named in ``folders``), other than (with
    ``scratch_prefix``) a scratch folder of its own; a folder's name ends in /. The
    manifest of another command makes everything not matching ``patterns`` foreign."""
    listed = read_manifest(path, command)

    def own(entry: Path) -> bool:
        if entry.name == MANIFEST_NAME:
            return listed is not None  # another command's, or unreadable: not ours
        if entry.name.startswith(".") and entry.name.endswith(".partial") and entry.is_file():
            return True  # a write_atomically of this command's, cut short
        if scratch_prefix and entry.is_dir() and entry.name.startswith(scratch_prefix):
            return True
        if listed is not None:
            return entry.name in listed
        if entry.is_dir():
            return entry.name in folders
        return entry.is_file() and any(entry.match(pattern) for pattern in patterns)

    return sorted(
        entry.name + ("/" if entry.is_dir() else "") for entry in path.iterdir() if not own(entry)
    )


def export_strangers(path: Path) -> list[str]:
    """What in the folder ``path`` ``export`` did not write."""
    return strangers(path, "export", EXPORT_PATTERNS, scratch_prefix=".export.")


def is_export_folder(path: Path) -> bool:
    """Whether ``path`` holds nothing but what ``export`` writes (a scratch folder of
    an export that was cut short included)."""
    return not export_strangers(path)


REPORT_PATTERNS = ("report.md", "metrics.json", "fig_*.png")
"""Every file ``report`` writes; a folder holding anything else is not its to replace."""


def report_strangers(path: Path) -> list[str]:
    """What in the folder ``path`` ``report`` did not write."""
    return strangers(path, "report", REPORT_PATTERNS)


def is_report_folder(path: Path) -> bool:
    """Whether ``path`` is a folder ``report`` wrote: its report.md and metrics.json, and
    nothing but the report's own files (``REPORT_PATTERNS``), so that ``--force``, which
    replaces the whole folder, never takes anything else with it."""
    return (
        (path / "report.md").is_file()
        and (path / "metrics.json").is_file()
        and not report_strangers(path)
    )


SWEEP_SPEC_COPY = "sweep.toml"
SWEEP_PATTERNS = (
    SWEEP_SPEC_COPY,
    "rows.parquet",
    "rows.parquet.old",
    "summary.json",
    "summary.txt",
)
"""Every file ``sweep`` writes at the top of its folder (and its ``plots/``)."""


def sweep_strangers(path: Path) -> list[str]:
    """What in the folder ``path`` ``sweep`` did not write."""
    return strangers(path, "sweep", SWEEP_PATTERNS, folders=("plots",))


def is_sweep_folder(path: Path) -> bool:
    """Whether ``path`` is a folder ``sweep`` wrote (the copy of its spec it keeps)."""
    return (path / SWEEP_SPEC_COPY).is_file()
