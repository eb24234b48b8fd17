"""Export a session: features as Parquet or CSV, audio as WAV, keyframe clouds as PLY, the
whole session as one MCAP recording (``app.export_mcap``)."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.session import SessionError, SessionReader
from hardware.interfaces import RgbdFrame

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
        from app.export_mcap import export_mcap

        out_dir.mkdir(parents=True, exist_ok=True)
        result = export_mcap(
            session_dir, out_dir / f"{session_dir.resolve().name}.mcap", progress=progress
        )
        if left_out is not None:
            left_out.extend(result.left_out)
        return [result.path]
    reader = SessionReader(session_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        if fmt in ("csv", "parquet"):
            return [_features(reader, fmt, out_dir)]
        if fmt == "wav":
            return _audio(reader, out_dir)
        if fmt == "ply":
            return _clouds(reader, out_dir)
        raise ValueError(f"unknown export format {fmt!r}; use parquet, csv, wav, ply or mcap")
    finally:
        reader.close()


def _features(reader: SessionReader, fmt: str, out_dir: Path) -> Path:
    names, rows = reader.feature_table()
    if not rows:
        raise SessionError(f"{reader.directory} has no probes to export")
    path = out_dir / f"features.{fmt}"
    if fmt == "csv":
        with path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=names)
            writer.writeheader()
            writer.writerows(rows)
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq

        columns = {name: [row.get(name) for row in rows] for name in names}
        pq.write_table(pa.table(columns), path)
    return path


def _audio(reader: SessionReader, out_dir: Path) -> list[Path]:
    from scipy.io import wavfile

    written = []
    for probe in reader.probes():
        clip = reader.clip(probe["id"])
        if clip is None:
            continue
        path = out_dir / f"probe_{probe['id']:05d}_job{probe['job_id']}_{probe['index']:04d}.wav"
        wavfile.write(path, int(clip.rate_hz), clip.samples.astype(np.float32))
        written.append(path)
    if not written:
        raise SessionError(f"{reader.directory} has no audio (was the bench without microphones?)")
    return written


def keyframe_points_mm(
    frame: RgbdFrame, stage_from_camera: npt.ArrayLike
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint8]]:
    """Every pixel of a stored keyframe with depth, deprojected into the stage frame:
    points (N, 3) mm and their colours (N, 3) uint8 (no crop, no decimation)."""
    from analysis.geometry import deproject, transform_points

    k = frame.intrinsics
    points, pixels = deproject(frame.depth_mm, k.fx, k.fy, k.ppx, k.ppy)
    colours = np.asarray(frame.color).reshape(-1, 3)[pixels].astype(np.uint8)
    stage = transform_points(np.asarray(stage_from_camera, dtype=np.float64), points)
    return np.asarray(stage, dtype=np.float64), colours


def _clouds(reader: SessionReader, out_dir: Path) -> list[Path]:
    """One coloured point cloud per keyframe, in the stage frame (mm), as PLY."""
    import trimesh

    written = []
    for keyframe_id, frame, transform in reader.keyframes():
        points, colours = keyframe_points_mm(frame, transform)
        path = out_dir / f"keyframe_{keyframe_id:04d}.ply"
        trimesh.PointCloud(points, colors=colours).export(path)
        written.append(path)
    if not written:
        raise SessionError(
            f"{reader.directory} has no camera keyframes to export as PLY (this session was "
            "recorded without a camera)"
        )
    return written
