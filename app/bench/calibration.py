"""Hand-eye calibration camera -> stage with the tool's laser spot, and its file.

The procedure (the paper's, made automatic): for every stage point of a grid over the
calibration target, the tool touches off the surface below it (a gentle guarded probe:
the contact height is the spot's stage z; the laser is concentric with the shaft, so the
spot's stage x, y are the tool's), lifts to ``capture_height_mm`` above it, and takes
``frames_per_point`` frames ``frame_spacing_s`` apart (so that they meet several of the
depth image's modes). In each frame the spot is found, its depth read and deprojected;
the median over the frames is the camera point. The similarity transform stage <- camera
is fitted by SVD (Umeyama) with outlier rejection, and reported with its residuals and a
leave-one-out error. Where a click on the cloud then sends the tip is
``app.bench.targeting``'s.

The calibration file is versioned JSON: the 4x4 ``stage_from_camera`` (mm), the
intrinsics and serial of the camera it was made with, the date and the statistics.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from analysis.geometry import deproject_pixel
from analysis.registration import (
    FitReport,
    RegistrationError,
    depth_at,
    find_laser_spot,
    fit_similarity,
)
from hardware.interfaces import CameraIntrinsics, Motion, ProbeSettings, RgbdFrame

log = logging.getLogger(__name__)

FORMAT = "delineate-calibration"
VERSION = 1


class CalibrationError(ValueError):
    """A calibration could not be made, loaded or used (the message says why)."""


@dataclass(frozen=True)
class CalibrationPlan:
    """Where the calibration touches and looks.

    ``points_xy_mm`` are the stage (x, y) of the grid, mm. The defaults are the paper's
    three Z levels on the bundled ``calibration`` target: 3 x 3 points on each of the
    three steps of the block (tops at 5, 20 and 35 mm).
    """

    points_xy_mm: tuple[tuple[float, float], ...] = tuple(
        (x, y) for cx in (45.0, 90.0, 140.0) for x in (cx - 8, cx, cx + 8) for y in (95, 110, 125)
    )
    capture_height_mm: float = 45.0
    """Tool height above the touched surface while the frames are taken, mm."""
    frames_per_point: int = 10
    frame_spacing_s: float = 1.0
    """Time between the frames of one point, s (0: consecutive frames). A D435's whole
    depth image steps between modes that each hold for seconds (docs/SIMULATION.md):
    frames spread over several holds average them instead of all sharing one."""
    touch: ProbeSettings = field(
        default_factory=lambda: ProbeSettings(
            force_threshold_n=0.3, contact_threshold_n=0.05, depth_limit_mm=2.0, dwell_s=0.0
        )
    )

    @classmethod
    def grid(
        cls, center_xy_mm: tuple[float, float], n: int, spacing_mm: float, **kw: Any
    ) -> CalibrationPlan:
        """An n x n grid of ``spacing_mm`` around ``center_xy_mm``."""
        if n < 2 or spacing_mm <= 0:
            raise CalibrationError(f"a grid needs n >= 2 and spacing > 0 (got {n}, {spacing_mm})")
        offsets = (np.arange(n) - (n - 1) / 2) * spacing_mm
        points = tuple(
            (center_xy_mm[0] + float(dx), center_xy_mm[1] + float(dy))
            for dx in offsets
            for dy in offsets
        )
        return cls(points_xy_mm=points, **kw)


@dataclass(frozen=True)
class Correspondence:
    """One calibration point: stage (x, y, z) and where the camera saw the spot (mm)."""

    stage_mm: tuple[float, float, float]
    camera_mm: tuple[float, float, float]
    spot_px: tuple[float, float]
    frames_used: int
    spread_mm: float
    """Spread (max distance from the median) of the camera point over its frames."""


@dataclass
class Calibration:
    """A camera -> stage calibration, as saved in the calibration file."""

    stage_from_camera: npt.NDArray[np.float64]
    """4x4 similarity transform, mm."""
    camera_serial: str
    intrinsics: CameraIntrinsics
    created: str
    statistics: dict[str, float]
    correspondences: list[Correspondence] = field(default_factory=list)
    source: Path | None = None

    def to_json(self) -> dict[str, Any]:
        """The file's JSON document."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "created": self.created,
            "camera_serial": self.camera_serial,
            "intrinsics": asdict(self.intrinsics),
            "stage_from_camera": self.stage_from_camera.tolist(),
            "statistics": self.statistics,
            "correspondences": [asdict(c) for c in self.correspondences],
        }

    def save(self, path: Path) -> Path:
        """Write the file atomically (a crash leaves the old file or the new one)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(path.suffix + ".tmp")
        temporary.write_text(json.dumps(self.to_json(), indent=2) + "\n")
        temporary.replace(path)
        return path

    def check_camera(self, serial: str) -> None:
        """Refuse a calibration made for another camera."""
        if serial != self.camera_serial:
            where = f" ({self.source})" if self.source else ""
            raise CalibrationError(
                f"the calibration{where} was made for camera {self.camera_serial}, but the "
                f"camera attached is {serial}: run `delineate calibrate` for this camera"
            )


MAX_IMAGE_SIDE = 1920
"""The widest or tallest image a calibration may describe, pixels (the D435i's largest)."""


def _intrinsics(path: Path, table: Any) -> CameraIntrinsics:
    """The camera intrinsics of a calibration file, each field's type and range checked."""
    if not isinstance(table, dict):
        raise CalibrationError(f"{path}: intrinsics must be an object")
    known = {"width", "height", "fx", "fy", "ppx", "ppy", "model", "coeffs"}
    unknown = sorted(set(table) - known)
    if unknown:
        raise CalibrationError(f"{path}: intrinsics.{unknown[0]}: unknown field")
    values: dict[str, Any] = {}
    for name in ("width", "height"):
        value = table.get(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise CalibrationError(f"{path}: intrinsics.{name} must be a whole number of pixels")
        if not 16 <= value <= MAX_IMAGE_SIDE:
            raise CalibrationError(
                f"{path}: intrinsics.{name} must be 16-{MAX_IMAGE_SIDE} pixels (got {value})"
            )
        values[name] = value
    for name in ("fx", "fy", "ppx", "ppy"):
        value = table.get(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CalibrationError(f"{path}: intrinsics.{name} must be a number (pixels)")
        if not math.isfinite(value) or not (value > 0 if name in ("fx", "fy") else value >= 0):
            raise CalibrationError(f"{path}: intrinsics.{name} is out of range (got {value})")
        values[name] = float(value)
    model = table.get("model", "inverse_brown_conrady")
    if not isinstance(model, str):
        raise CalibrationError(f"{path}: intrinsics.model must be a string")
    coeffs = table.get("coeffs", [0.0] * 5)
    if (
        not isinstance(coeffs, list)
        or len(coeffs) != 5
        or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in coeffs)
        or not all(math.isfinite(c) for c in coeffs)
    ):
        raise CalibrationError(f"{path}: intrinsics.coeffs must be 5 finite numbers")
    return CameraIntrinsics(
        width=values["width"],
        height=values["height"],
        fx=values["fx"],
        fy=values["fy"],
        ppx=values["ppx"],
        ppy=values["ppy"],
        model=model,
        coeffs=(coeffs[0], coeffs[1], coeffs[2], coeffs[3], coeffs[4]),
    )


MAX_CAMERA_DISTANCE_MM = 3000.0
"""The farthest a calibrated camera may sit from the stage's origin, mm: the D435i's
depth is specified to 3 m, and the bench's camera looks from about 350 mm."""
SCALE_RANGE = (0.95, 1.05)
"""The similarity's scale a calibration file may hold. Both frames are in millimetres, so
a fit gives 1 up to the camera's depth-scale error: Intel specifies the D435i's absolute
depth error as under 2 % at 2 m (an out-of-box D435 read 980.7 mm for 1,000 mm), and the
fit over the spot's 27 points averages its noise; 5 % off means a unit slip or a broken
fit, not a camera."""


def load_calibration(path: Path) -> Calibration:
    """Read and validate a calibration file; every defect gets a specific message."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such calibration file") from None
    except OSError as error:
        raise CalibrationError(f"{path}: cannot read it ({error.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CalibrationError(f"{path}: not a calibration file (invalid JSON: {error})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CalibrationError(f"{path}: not a delineate calibration file (no format {FORMAT!r})")
    if data.get("version") != VERSION:
        raise CalibrationError(
            f"{path}: calibration file version {data.get('version')!r}; this delineate reads "
            f"version {VERSION}"
        )
    try:
        matrix = np.asarray(data["stage_from_camera"], dtype=np.float64)
        intrinsics = _intrinsics(path, data["intrinsics"])
        serial = str(data["camera_serial"])
        statistics = {str(k): float(v) for k, v in data.get("statistics", {}).items()}
        correspondences = [
            Correspondence(
                stage_mm=tuple(c["stage_mm"]),
                camera_mm=tuple(c["camera_mm"]),
                spot_px=tuple(c["spot_px"]),
                frames_used=int(c["frames_used"]),
                spread_mm=float(c["spread_mm"]),
            )
            for c in data.get("correspondences", [])
        ]
    except (KeyError, TypeError, ValueError) as error:
        raise CalibrationError(f"{path}: a field is missing or malformed ({error!r})") from None
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise CalibrationError(f"{path}: stage_from_camera must be a finite 4x4 matrix")
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0]):
        raise CalibrationError(f"{path}: stage_from_camera's last row must be [0, 0, 0, 1]")
    linear = matrix[:3, :3]
    scale = float(np.cbrt(np.linalg.det(linear)))
    if not scale > 0 or not np.allclose(linear.T @ linear, scale**2 * np.eye(3), atol=1e-6):
        raise CalibrationError(
            f"{path}: stage_from_camera is not a similarity transform (rotation and scale)"
        )
    distance = math.hypot(*(float(v) for v in matrix[:3, 3]))  # no overflow at 1e300
    if distance > MAX_CAMERA_DISTANCE_MM:
        raise CalibrationError(
            f"{path}: stage_from_camera puts the camera {distance:.4g} mm from the stage's "
            f"origin; a D435i that sees the laser spot is within {MAX_CAMERA_DISTANCE_MM:g} mm"
        )
    if not SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]:
        raise CalibrationError(
            f"{path}: stage_from_camera scales camera millimetres by {scale:.4g}; a fit "
            f"is within {SCALE_RANGE[0]:g}-{SCALE_RANGE[1]:g} (metres for millimetres "
            "gives 1000); calibrate again"
        )
    return Calibration(
        stage_from_camera=matrix,
        camera_serial=serial,
        intrinsics=intrinsics,
        created=str(data.get("created", "")),
        statistics=statistics,
        correspondences=correspondences,
        source=path,
    )


# -- the procedure ----------------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationProgress:
    """Reported after every point: ``done`` of ``total``, with a message."""

    done: int
    total: int
    message: str


class _FrameSource:
    """What the procedure needs from a camera."""

    def __init__(self, camera: Any) -> None:
        self.camera = camera

    def next_frame(self) -> RgbdFrame:
        read_next = getattr(self.camera, "read_next", None)
        if read_next is not None:
            return read_next(timeout_s=2.0)
        return self.camera.read_latest(max_age_s=1.0)

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` pass before the next frame: on the simulated camera's clock
        (which sleeps only in real time), else on the wall clock."""
        if seconds <= 0:
            return
        clock = getattr(self.camera, "clock", None)
        if clock is not None and hasattr(clock, "advance"):
            clock.advance(seconds)
        else:
            time.sleep(seconds)

    def frames(self, count: int, spacing_s: float) -> list[RgbdFrame]:
        """``count`` frames, ``spacing_s`` apart (the first at once)."""
        taken = []
        for index in range(count):
            if index:
                self.wait(spacing_s)
            taken.append(self.next_frame())
        return taken


def observe_spot(frames: Sequence[RgbdFrame]) -> tuple[np.ndarray, tuple[float, float], float]:
    """Median camera-frame spot position (mm) over the frames where it was found, its
    pixel, and the spread; ``RegistrationError`` with the reasons when it never was."""
    points, pixels, reasons = [], [], []
    for frame in frames:
        try:
            spot = find_laser_spot(frame.color)
            z = depth_at(frame.depth_mm, spot.u, spot.v)
        except RegistrationError as error:
            reasons.append(str(error))
            continue
        points.append(deproject_pixel(frame.intrinsics, spot.u, spot.v, z))
        pixels.append((spot.u, spot.v))
    if not points:
        distinct = "; ".join(sorted(set(reasons)))
        raise RegistrationError(f"spot not found in any of {len(frames)} frames: {distinct}")
    stacked = np.asarray(points)
    median = np.median(stacked, axis=0)
    spread = float(np.linalg.norm(stacked - median, axis=1).max())
    pixel = tuple(np.median(np.asarray(pixels), axis=0).tolist())
    return median, (float(pixel[0]), float(pixel[1])), spread


def run_calibration(
    motion: Motion,
    camera: Any,
    plan: CalibrationPlan | None = None,
    *,
    progress: Callable[[CalibrationProgress], None] | None = None,
    cancel: threading.Event | None = None,
    max_failed_share: float = 0.3,
) -> tuple[Calibration, FitReport]:
    """Run the procedure on a homed bench with its camera; the tool ends at the safe height.

    Points whose spot is never found (hidden under the tool, a depth hole) are skipped
    and reported; more than ``max_failed_share`` of them failing is an error.
    """
    plan = plan or CalibrationPlan()
    source = _FrameSource(camera)
    intrinsics: CameraIntrinsics = camera.intrinsics
    correspondences: list[Correspondence] = []
    failures: list[str] = []
    total = len(plan.points_xy_mm)
    if total < 4:
        raise CalibrationError(f"{total} calibration points are too few (at least 4)")
    if not motion.homed:
        raise CalibrationError("home the bench before calibrating (`delineate probe` homes it)")
    serial = ""
    try:
        for index, (x, y) in enumerate(plan.points_xy_mm):
            if cancel is not None and cancel.is_set():
                raise CalibrationError(f"calibration cancelled after {index} of {total} points")
            motion.move_to(x, y, motion.safe_z_mm)
            trace = motion.probe(plan.touch)
            motion.retract()
            status = f"point {index + 1} at ({x:g}, {y:g}) mm"
            if trace.contact_index is None:
                failures.append(f"({x:g}, {y:g}): no surface found below the tool")
                status = failures[-1]
            else:
                z_surface = float(trace.tool_z_mm[trace.contact_index])
                height = min(z_surface + plan.capture_height_mm, motion.safe_z_mm)
                motion.move_to(x, y, height)
                frames = source.frames(plan.frames_per_point, plan.frame_spacing_s)
                serial = frames[-1].serial
                try:
                    point, pixel, spread = observe_spot(frames)
                except RegistrationError as error:
                    failures.append(f"({x:g}, {y:g}): {error}")
                    status = failures[-1]
                else:
                    correspondences.append(
                        Correspondence(
                            stage_mm=(x, y, z_surface),
                            camera_mm=(float(point[0]), float(point[1]), float(point[2])),
                            spot_px=pixel,
                            frames_used=len(frames),
                            spread_mm=spread,
                        )
                    )
            if progress is not None:
                progress(CalibrationProgress(index + 1, total, status))
    finally:
        try:
            motion.retract()
        except Exception as error:  # the original error matters more
            log.warning("could not retract after calibration: %s", error)
    if len(failures) > max_failed_share * total:
        raise CalibrationError(
            f"{len(failures)} of {total} calibration points failed:\n  " + "\n  ".join(failures)
        )
    for failure in failures:
        log.warning("calibration point skipped: %s", failure)
    camera_points = np.array([c.camera_mm for c in correspondences])
    stage_points = np.array([c.stage_mm for c in correspondences])
    try:
        report = fit_similarity(camera_points, stage_points)
    except RegistrationError as error:
        raise CalibrationError(f"the calibration fit failed: {error}") from None
    statistics = {
        "mean_error_mm": report.mean_error_mm,
        "std_error_mm": report.std_error_mm,
        "loo_error_mm": report.loo_error_mm,
        "max_error_mm": float(report.residuals_mm[report.inliers].max()),
        "n_points": float(report.n_points),
        "n_outliers": float(report.n_outliers),
        "n_failed": float(len(failures)),
        "scale": report.transform.scale,
    }
    calibration = Calibration(
        stage_from_camera=report.transform.matrix,
        camera_serial=serial,
        intrinsics=intrinsics,
        created=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        statistics=statistics,
        correspondences=correspondences,
    )
    return calibration, report


def pose_errors(
    estimated: npt.NDArray[np.floating],
    truth: npt.NDArray[np.floating],
    workspace_points_mm: npt.NDArray[np.floating] | None = None,
) -> dict[str, float]:
    """Errors of a 4x4 ``stage_from_camera`` estimate against the truth: rotation (deg),
    translation of the camera origin (mm), scale, and with ``workspace_points_mm``
    (N, 3) stage points the largest error of mapping them through the estimate (mm)."""
    from analysis.registration import rotation_angle_deg

    est = np.asarray(estimated, dtype=np.float64)
    true = np.asarray(truth, dtype=np.float64)
    scale = float(np.cbrt(np.linalg.det(est[:3, :3])))
    true_scale = float(np.cbrt(np.linalg.det(true[:3, :3])))
    out = {
        "rotation_error_deg": rotation_angle_deg(true[:3, :3] / true_scale, est[:3, :3] / scale),
        "translation_error_mm": float(np.linalg.norm(est[:3, 3] - true[:3, 3])),
        "scale_error": scale / true_scale - 1.0,
    }
    if workspace_points_mm is not None:
        stage = np.asarray(workspace_points_mm, dtype=np.float64)
        camera = (stage - true[:3, 3]) @ np.linalg.inv(true[:3, :3]).T
        mapped = camera @ est[:3, :3].T + est[:3, 3]
        out["workspace_error_mm"] = float(np.linalg.norm(mapped - stage, axis=1).max())
    return out


def resolve_pose(
    calibration_path: Path | None,
    *,
    camera_serial: str | None,
    nominal: npt.NDArray[np.floating] | None,
    simulated: bool,
) -> tuple[npt.NDArray[np.float64] | None, str]:
    """The ``stage_from_camera`` to use and a sentence saying where it came from.

    A calibration file is loaded and checked against the camera's serial; without one,
    the simulator falls back to the scene's nominal camera pose, and a real bench gets
    an explicit warning (the cloud and the clicks will not line up with the stage).
    """
    if calibration_path is not None:
        calibration = load_calibration(calibration_path)
        if camera_serial is not None:
            calibration.check_camera(camera_serial)
        mean = calibration.statistics.get("mean_error_mm", math.nan)
        return calibration.stage_from_camera, (
            f"calibration {calibration_path} ({calibration.created}, mean error {mean:.2f} mm)"
        )
    if simulated and nominal is not None:
        return np.asarray(nominal, dtype=np.float64), "the scene's nominal camera pose (simulator)"
    log.warning(
        "no calibration file: the camera is not registered to the stage, so the point "
        "cloud and clicked targets will not line up with the probe; run `delineate "
        "calibrate --out calibration.json` and pass --calibration calibration.json"
    )
    return None, "no calibration (uncalibrated camera)"
