"""Export a session: features as Parquet or CSV, audio as WAV, keyframe clouds as PLY
(``files``), or the whole session as one MCAP recording for Foxglove and rerun (``mcap``,
with its Foxglove layout in ``foxglove_layout``).

May import ``app.bench`` and the rest of ``app.recording``; this ``__init__`` imports its
writers only when one is asked for."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Literal

from app.recording.session import SessionError, SessionReader

ExportFormat = Literal["parquet", "csv", "wav", "ply", "mcap"]


def export_session(
    session_dir: Path,
    fmt: ExportFormat,
    out_dir: Path,
    *,
    left_out: list[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[Path]:
    """Write the session's data in ``fmt`` under ``out_dir``; returns the files written.

    ``mcap`` writes ``<session name>.mcap``; what it could not read is appended to
    ``left_out``, and ``progress(done, total)`` follows its events."""
    if fmt == "mcap":
        from app.recording.export.mcap import export_mcap

        out_dir.mkdir(parents=True, exist_ok=True)
        result = export_mcap(
            session_dir, out_dir / f"{session_dir.resolve().name}.mcap", progress=progress
        )
        if not sum(result.messages.values()):
            result.path.unlink(missing_ok=True)
            raise SessionError(
                f"{session_dir} has nothing to export: no probe, camera frame, plan or log "
                "line was recorded in it (no file written)"
            )
        if left_out is not None:
            left_out.extend(result.left_out)
        return [result.path]
    from app.recording.export.files import write_files

    reader = SessionReader(session_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        return write_files(reader, fmt, out_dir)
    finally:
        reader.close()
