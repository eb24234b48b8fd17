"""A session's data as plain files: its features as Parquet or CSV, each probe's audio as
WAV, each camera keyframe as a coloured PLY point cloud in the stage frame (mm)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.recording.session import SessionError, SessionReader
from hardware.interfaces import RgbdFrame


def write_files(reader: SessionReader, fmt: str, out_dir: Path) -> list[Path]:
    """Write the session ``reader`` reads as ``fmt`` (csv, parquet, wav or ply) under
    ``out_dir``; returns the files written."""
    if fmt in ("csv", "parquet"):
        return [_features(reader, fmt, out_dir)]
    if fmt == "wav":
        return _audio(reader, out_dir)
    if fmt == "ply":
        return _clouds(reader, out_dir)
    raise ValueError(f"unknown export format {fmt!r}; use parquet, csv, wav, ply or mcap")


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
