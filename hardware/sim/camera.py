"""The simulated RealSense D435i: the scene rendered from its camera pose by raycasting.

Color (RGB8) and depth (z16, millimetres along the camera's z axis) at the color
stream's intrinsics, depth aligned to color as the real driver delivers it. What is in
the picture: the table, the samples in their materials' colors with Lambert shading, the
end effector at the tool's live position, and the green laser spot that the tool's
laser (concentric with the shaft) throws on whatever surface is below it.

Noise follows the D435i and the bench's noise profile (``hardware.sim.noise``): depth
noise grows with z² (``depth_noise_mm`` is its RMS at 400 mm), the whole depth image
wobbles slowly (a scale error, the paper's "± 1 mm over time"), depth is quantised to the
z16 unit, pixels drop out at random, along depth discontinuities (the stereo shadow) and
outside the depth range. The laser spot's centroid sits where the surface puts it, and
the intrinsics the camera reports are its factory calibration's, off from the true ones
the images are rendered with.

Everything that cannot change between frames (the table and the samples, seen from a
fixed camera) is raycast once; a frame re-casts only the pixels the tool can cover and
adds the spot and the noise, so rendering runs far above the camera's 15 fps. A frame is
a pure function of (seed, frame number, tool position): the same inputs give the same
pixels.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import open3d as o3d
import trimesh
import trimesh.creation

from hardware.interfaces import CameraIntrinsics, RgbdFrame, StagePosition
from hardware.sim.clock import SimClock
from hardware.sim.meshes import sample_meshes
from hardware.sim.noise import BASELINE_MM, DEPTH_FOCAL_PX, CameraNoise, noise_profile
from hardware.sim.scene import Scene

TABLE_RGB = (62, 66, 74)
"""The anodised aluminium breadboard under the samples."""
TOOL_RGB = (176, 178, 184)
LASER_RGB = np.array([40.0, 255.0, 70.0], dtype=np.float32)
LIGHT_DIRECTION = np.array([0.25, -0.35, 1.0]) / np.linalg.norm([0.25, -0.35, 1.0])


@dataclass(frozen=True)
class SimCameraParams:
    """How the simulated camera images (defaults: a D435i at 640x480)."""

    depth_unit_mm: float = 1.0
    """z16 depth unit (the D435i default: 1 mm)."""
    dropout: float = 0.005
    """Fraction of pixels that lose their depth at random in every frame."""
    shadow_px: int = 2
    """Width of the hole band along depth discontinuities, pixels."""
    shadow_step_mm: float = 6.0
    """A jump in depth between neighbouring pixels above this makes a discontinuity, mm."""
    min_depth_mm: float = 170.0
    max_depth_mm: float = 3000.0
    correlated_share: float = 0.8
    """Share of the depth noise variance that is spatially correlated (the stereo
    matcher's window couples neighbouring pixels), the rest independent per pixel."""
    correlation_px: int = 8
    """Size of the correlated noise's cells, pixels."""
    color_noise: float = 1.5
    """Sensor noise on each color channel, counts (SD)."""
    ambient: float = 0.35
    """Share of the light that is ambient (the rest is Lambertian from above)."""
    laser: bool = True
    laser_spot_mm: float = 2.5
    """Radius of the laser spot on the surface (1/e² of its Gaussian), mm."""
    laser_peak: float = 0.9
    """Peak blend of the spot over the surface color (1.0 saturates its centre)."""


@dataclass(frozen=True)
class ToolShape:
    """The end effector in its own frame (tip at the origin, +z up), mm."""

    shaft_radius_mm: float = 2.5
    shaft_length_mm: float = 30.0
    body_size_mm: tuple[float, float, float] = (22.0, 22.0, 28.0)
    """The load cell housing above the shaft (x, y, z)."""
    arm_size_mm: tuple[float, float, float] = (14.0, 60.0, 12.0)
    """The bracket to the Z carriage (it runs toward +y)."""

    def mesh(self) -> trimesh.Trimesh:
        """The tool mesh, its own frame, mm."""
        shaft = trimesh.creation.cylinder(
            radius=self.shaft_radius_mm, height=self.shaft_length_mm, sections=24
        )
        shaft.apply_translation([0.0, 0.0, self.shaft_length_mm / 2])
        bx, by, bz = self.body_size_mm
        body = trimesh.creation.box(extents=(bx, by, bz))
        body.apply_translation([0.0, 0.0, self.shaft_length_mm + bz / 2])
        ax, ay, az = self.arm_size_mm
        arm = trimesh.creation.box(extents=(ax, ay, az))
        arm.apply_translation([0.0, ay / 2, self.shaft_length_mm + bz - az / 2])
        mesh = trimesh.util.concatenate([shaft, body, arm])
        assert isinstance(mesh, trimesh.Trimesh)
        return mesh


def _tensor(array: npt.NDArray) -> o3d.core.Tensor:
    return o3d.core.Tensor.from_numpy(np.ascontiguousarray(array))


def _raycasting_scene(meshes: list[trimesh.Trimesh]) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(
            _tensor(np.asarray(mesh.vertices, dtype=np.float32)),
            _tensor(np.asarray(mesh.faces, dtype=np.uint32)),
        )
    return scene


def _table_mesh(extent_mm: float = 2000.0) -> trimesh.Trimesh:
    e = extent_mm
    vertices = np.array([[-e, -e, 0.0], [e, -e, 0.0], [e, e, 0.0], [-e, e, 0.0]])
    return trimesh.Trimesh(vertices=vertices, faces=np.array([[0, 1, 2], [0, 2, 3]]))


@dataclass
class _Static:
    """The frame-independent render: per pixel, (H*W,) arrays."""

    t_hit: npt.NDArray[np.float32]
    """Distance along the unit ray to the first static surface, mm (inf: none)."""
    color: npt.NDArray[np.float32]
    """(H*W, 3) shaded RGB."""
    shadow: npt.NDArray[np.bool_]
    """Pixels in the stereo shadow of a depth discontinuity."""


class SimCamera:
    """A D435i-like RGB-D camera looking at a simulated scene (implements ``Camera``).

    ``tool`` gives the tool tip's live position (stage frame, mm) or ``None`` when the
    end effector is out of the picture; ``clock`` paces the frames at ``fps``.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        tool: Callable[[], StagePosition | None] | None = None,
        clock: SimClock | None = None,
        seed: int = 0,
        params: SimCameraParams | None = None,
        tool_shape: ToolShape | None = None,
        noise: CameraNoise | None = None,
    ) -> None:
        self.scene = scene
        self.params = params or SimCameraParams()
        self.noise = noise or noise_profile().camera
        """Depth noise, laser-spot and factory-calibration errors (``hardware.sim.noise``)."""
        self.tool_shape = tool_shape or ToolShape()
        self.clock = clock or SimClock()
        self.seed = seed
        self.serial = scene.camera.serial
        self.fps = scene.camera.fps
        self._tool = tool
        camera = scene.camera
        self._intrinsics = CameraIntrinsics(
            width=camera.width,
            height=camera.height,
            fx=camera.fx,
            fy=camera.fy,
            ppx=camera.ppx,
            ppy=camera.ppy,
        )
        """The true intrinsics, which the images are rendered with."""
        self._reported = _factory_intrinsics(self._intrinsics, self.noise, seed)
        self._depth_noise_mm = (
            camera.depth_noise_mm
            if camera.depth_noise_mm is not None
            else self.noise.depth_noise_mm
        )
        self._wobble = _Wobble(self.noise, seed)
        self._jumps = _DisparityJumps(self.noise, seed)
        unit = np.random.default_rng([seed, 1 << 45])
        self._disparity_mm = float(
            unit.normal(0.0, self.noise.disparity_offset_px) / (DEPTH_FOCAL_PX * BASELINE_MM)
        )
        """The unit's static disparity error as depth error per depth², 1/mm."""
        self._flatness = _flatness_field(self._intrinsics, self.noise, seed)
        """The unit's static depth error per pixel (H*W,) as depth error per depth², 1/mm."""
        self.stage_from_camera = camera.camera_to_stage()
        """The true 4x4 pose (what calibration should recover), mm."""
        self._camera_from_stage = np.linalg.inv(self.stage_from_camera)
        self._lock = threading.Lock()
        self._static: _Static | None = None
        self._last: tuple[tuple[int, tuple[float, float, float] | None], RgbdFrame] | None = None
        self.frames_rendered = 0

    # -- Camera protocol -----------------------------------------------------------------

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the color stream (the depth is aligned to it), as the camera's
        factory calibration reports them: off from the true ones by
        ``noise.focal_error`` and ``noise.principal_point_error_px``."""
        return self._reported

    def read_latest(self, max_age_s: float = 0.5) -> RgbdFrame:
        """The frame of the current clock time with the tool where it is now."""
        frame_number = int(math.floor(self.clock.now() * self.fps + 1e-9))
        return self._frame(frame_number)

    def read_next(self, timeout_s: float = 1.0) -> RgbdFrame:
        """The next frame after now (lets the clock run to its exposure time)."""
        now = self.clock.now()
        frame_number = int(math.floor(now * self.fps + 1e-9)) + 1
        wait = frame_number / self.fps - now
        if wait > timeout_s:
            raise TimeoutError(f"no frame within {timeout_s} s at {self.fps} fps")
        self.clock.advance(max(0.0, wait))
        return self._frame(frame_number)

    def close(self) -> None:
        """Nothing to release (for symmetry with the real driver)."""

    def true_stage_points(self) -> npt.NDArray[np.float64]:
        """What each pixel really sees, without the tool: (H*W, 3) stage-frame points, mm,
        row-major like a frame's pixels; NaN where the pixel sees nothing. The truth a
        calibration is judged against (rendered with the true pose and intrinsics)."""
        static = self._static_render()
        points = self._eye[None, :] + static.t_hit[:, None].astype(np.float64) * self._directions
        points[~np.isfinite(static.t_hit)] = np.nan
        return points

    # -- rendering ---------------------------------------------------------------------------

    def _frame(self, frame_number: int) -> RgbdFrame:
        tool = self._tool() if self._tool is not None else None
        tip = None if tool is None else (tool.x_mm, tool.y_mm, tool.z_mm)
        with self._lock:
            if self._last is not None and self._last[0] == (frame_number, tip):
                return self._last[1]
        frame = self.render(frame_number, tip)
        with self._lock:
            self._last = ((frame_number, tip), frame)
        return frame

    def render(
        self, frame_number: int, tool_tip_mm: tuple[float, float, float] | None
    ) -> RgbdFrame:
        """Render frame ``frame_number`` with the tool tip at ``tool_tip_mm`` (stage, mm)."""
        static = self._static_render()
        p = self.params
        h, w = self._intrinsics.height, self._intrinsics.width
        t_hit = static.t_hit.copy()
        color = static.color.copy()
        if tool_tip_mm is not None:
            self._draw_tool(np.asarray(tool_tip_mm, dtype=np.float64), t_hit, color)
        depth = t_hit * self._z_per_t
        if tool_tip_mm is not None and p.laser:
            self._draw_laser(np.asarray(tool_tip_mm, dtype=np.float64), depth, color)
        rng = np.random.default_rng((self.seed, frame_number))
        sigma = np.float32(self._depth_noise_mm / 400.0**2) * depth * depth
        scale = 1.0 + self._wobble.at(frame_number / self.fps)
        jump = self._jumps.at(frame_number / self.fps)
        per_depth = np.float32(self._disparity_mm + jump) + self._flatness
        biased = depth * (np.float32(scale) + per_depth * depth)
        noisy = biased + sigma * self._unit_noise(rng, h, w)
        noisy = np.round(noisy / p.depth_unit_mm) * np.float32(p.depth_unit_mm)
        holes = static.shadow | (rng.random(depth.shape[0], dtype=np.float32) < p.dropout)
        holes |= ~np.isfinite(depth) | (depth < p.min_depth_mm) | (depth > p.max_depth_mm)
        noisy[holes] = 0.0
        if p.color_noise > 0:  # luminance noise, uniform with the configured SD (cheap)
            spread = np.float32(p.color_noise * math.sqrt(12.0))
            grain = (rng.random(depth.shape[0], dtype=np.float32) - np.float32(0.5)) * spread
            color += grain[:, None]
        rgb = np.clip(color, 0, 255).astype(np.uint8).reshape(h, w, 3)
        self.frames_rendered += 1
        return RgbdFrame(
            color=rgb,
            depth_mm=noisy.astype(np.float32).reshape(h, w),
            intrinsics=self._reported,
            time_s=frame_number / self.fps,
            frame_number=frame_number,
            serial=self.serial,
        )

    def _unit_noise(self, rng: np.random.Generator, h: int, w: int) -> npt.NDArray[np.float32]:
        """Unit-variance depth noise (H*W,): correlated cells (bilinear between cell
        centres) plus independent pixels, in the configured shares."""
        share = self.params.correlated_share
        independent = rng.standard_normal(h * w, dtype=np.float32)
        if share <= 0:
            return independent
        smooth = _smooth_unit_field(rng, h, w, self.params.correlation_px).ravel()
        return (
            np.float32(math.sqrt(share)) * smooth + np.float32(math.sqrt(1 - share)) * independent
        ).astype(np.float32)

    def _static_render(self) -> _Static:
        with self._lock:
            if self._static is not None:
                return self._static
        k = self._intrinsics
        pose = self.stage_from_camera
        v, u = np.mgrid[0 : k.height, 0 : k.width]
        cam = np.stack(
            [(u.ravel() - k.ppx) / k.fx, (v.ravel() - k.ppy) / k.fy, np.ones(u.size)], axis=1
        )
        norms = np.linalg.norm(cam, axis=1)
        self._z_per_t = (1.0 / norms).astype(np.float32)
        directions = (cam / norms[:, None]) @ pose[:3, :3].T
        self._directions = directions.astype(np.float32)
        self._eye = pose[:3, 3].copy()
        meshes = sample_meshes(self.scene)
        scene = _raycasting_scene([_table_mesh()] + [m.mesh for m in meshes])
        self._surfaces = scene
        rays = np.concatenate(
            [np.broadcast_to(self._eye, directions.shape), directions], axis=1
        ).astype(np.float32)
        hit = scene.cast_rays(_tensor(rays))
        t_hit = hit["t_hit"].numpy().astype(np.float32)
        geometry = hit["geometry_ids"].numpy().astype(np.int64)
        normals = hit["primitive_normals"].numpy().astype(np.float32)
        palette = np.array([TABLE_RGB] + [m.color_rgb for m in meshes], dtype=np.float32)
        found = np.isfinite(t_hit)
        base = np.zeros((t_hit.size, 3), dtype=np.float32)
        base[found] = palette[geometry[found]]
        color = base * self._shade(normals)[:, None]
        z = (t_hit * self._z_per_t).reshape(k.height, k.width)
        shadow = self._discontinuities(z)
        static = _Static(t_hit=t_hit, color=color, shadow=shadow.ravel())
        with self._lock:
            self._static = static
        return static

    def _shade(self, normals: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        a = self.params.ambient
        lambert = np.abs(normals @ LIGHT_DIRECTION.astype(np.float32))
        return (a + (1 - a) * lambert).astype(np.float32)

    def _discontinuities(self, z: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
        step = self.params.shadow_step_mm
        with np.errstate(invalid="ignore"):
            jump_u = np.abs(np.diff(z, axis=1)) > step
            jump_v = np.abs(np.diff(z, axis=0)) > step
        edge = np.zeros(z.shape, dtype=bool)
        edge[:, 1:] |= jump_u
        edge[1:, :] |= jump_v
        grown = edge.copy()
        for shift in range(1, self.params.shadow_px):
            grown[:, :-shift] |= edge[:, shift:]  # the shadow falls on the far side
        return grown

    def _tool_scene(self) -> tuple[o3d.t.geometry.RaycastingScene, npt.NDArray[np.float64]]:
        cached = getattr(self, "_tool_cache", None)
        if cached is None:
            mesh = self.tool_shape.mesh()
            cached = (_raycasting_scene([mesh]), np.asarray(mesh.bounds, dtype=np.float64))
            self._tool_cache = cached
        return cached

    def _pixel_box(self, corners_stage: npt.NDArray[np.float64]) -> tuple[int, int, int, int]:
        """Pixel rectangle (u0, u1, v0, v1) covering stage-frame points; empty if behind."""
        k = self._intrinsics
        inverse = self._camera_from_stage
        cam = corners_stage @ inverse[:3, :3].T + inverse[:3, 3]
        if np.any(cam[:, 2] <= 1.0):
            return 0, k.width, 0, k.height  # straddles the camera plane: cast everything
        u = cam[:, 0] / cam[:, 2] * k.fx + k.ppx
        v = cam[:, 1] / cam[:, 2] * k.fy + k.ppy
        u0, u1 = max(0, int(np.floor(u.min())) - 1), min(k.width, int(np.ceil(u.max())) + 2)
        v0, v1 = max(0, int(np.floor(v.min())) - 1), min(k.height, int(np.ceil(v.max())) + 2)
        return u0, max(u0, u1), v0, max(v0, v1)

    def _draw_tool(
        self,
        tip: npt.NDArray[np.float64],
        t_hit: npt.NDArray[np.float32],
        color: npt.NDArray[np.float32],
    ) -> None:
        scene, bounds = self._tool_scene()
        corners = np.array(
            [
                [bounds[i][0], bounds[j][1], bounds[m][2]]
                for i in (0, 1)
                for j in (0, 1)
                for m in (0, 1)
            ]
        )
        u0, u1, v0, v1 = self._pixel_box(corners + tip)
        if u0 >= u1 or v0 >= v1:
            return
        w = self._intrinsics.width
        rows = np.arange(v0, v1)[:, None] * w + np.arange(u0, u1)[None, :]
        index = rows.ravel()
        directions = self._directions[index]
        origin = (self._eye - tip).astype(np.float32)
        rays = np.concatenate([np.broadcast_to(origin, directions.shape), directions], axis=1)
        hit = scene.cast_rays(_tensor(rays))
        t_tool = hit["t_hit"].numpy()
        nearer = t_tool < t_hit[index]
        if not nearer.any():
            return
        chosen = index[nearer]
        t_hit[chosen] = t_tool[nearer]
        shade = self._shade(hit["primitive_normals"].numpy()[nearer].astype(np.float32))
        color[chosen] = np.asarray(TOOL_RGB, dtype=np.float32) * shade[:, None]

    def laser_spot_stage(
        self, tip_mm: tuple[float, float, float]
    ) -> npt.NDArray[np.float64] | None:
        """Where the tool's laser lands (stage frame, mm): straight down from the tip onto
        the first surface; ``None`` if nothing is below."""
        self._static_render()
        ray = np.array([[tip_mm[0], tip_mm[1], tip_mm[2] - 1e-3, 0.0, 0.0, -1.0]], np.float32)
        t = float(self._surfaces.cast_rays(_tensor(ray))["t_hit"].numpy()[0])
        if not math.isfinite(t):
            return None
        return np.array([tip_mm[0], tip_mm[1], tip_mm[2] - 1e-3 - t])

    def _spot_offset(self, spot: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Where the surface puts the spot's centroid, relative to where the laser
        points (stage frame, mm): speckle and scattering, the same for every frame of a
        spot on the same 0.5 mm patch of surface."""
        if self.noise.spot_centroid_mm <= 0:
            return np.zeros(3)
        cell = np.floor(spot[:2] / 0.5).astype(np.int64)
        rng = np.random.default_rng(
            [self.seed, 1 << 42, int(cell[0]) & 0xFFFFFFFF, int(cell[1]) & 0xFFFFFFFF]
        )
        offset = rng.normal(0.0, self.noise.spot_centroid_mm / math.sqrt(2), 2)
        return np.array([offset[0], offset[1], 0.0])

    def _draw_laser(
        self,
        tip: npt.NDArray[np.float64],
        depth: npt.NDArray[np.float32],
        color: npt.NDArray[np.float32],
    ) -> None:
        spot = self.laser_spot_stage((float(tip[0]), float(tip[1]), float(tip[2])))
        if spot is None:
            return
        spot = spot + self._spot_offset(spot)
        k = self._intrinsics
        inverse = self._camera_from_stage
        cam = inverse[:3, :3] @ spot + inverse[:3, 3]
        if cam[2] <= 0:
            return
        u = cam[0] / cam[2] * k.fx + k.ppx
        v = cam[1] / cam[2] * k.fy + k.ppy
        sigma_px = self.params.laser_spot_mm / 2 * k.fx / cam[2]
        half = int(math.ceil(4 * sigma_px)) + 1
        u0, u1 = max(0, int(u) - half), min(k.width, int(u) + half + 1)
        v0, v1 = max(0, int(v) - half), min(k.height, int(v) + half + 1)
        if u0 >= u1 or v0 >= v1:
            return
        uu, vv = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
        index = (vv * k.width + uu).ravel()
        # the spot lights only what lies at its depth: hidden under the tool, it is not seen
        visible = np.abs(depth[index] - cam[2]) < 3.0
        weight = np.exp(-((uu.ravel() - u) ** 2 + (vv.ravel() - v) ** 2) / (2 * sigma_px**2))
        alpha = (self.params.laser_peak * weight * visible).astype(np.float32)[:, None]
        color[index] = color[index] * (1 - alpha) + LASER_RGB * alpha


def _smooth_unit_field(
    rng: np.random.Generator, h: int, w: int, cell: int
) -> npt.NDArray[np.float32]:
    """Unit-variance noise (H, W) correlated over ``cell`` px: independent values at cell
    centres, bilinear between them."""
    coarse = rng.standard_normal((h // cell + 2, w // cell + 2), dtype=np.float32)
    ys = (np.arange(h, dtype=np.float32) + 0.5) / cell
    xs = (np.arange(w, dtype=np.float32) + 0.5) / cell
    y0, x0 = ys.astype(np.int64), xs.astype(np.int64)
    fy, fx = (ys - y0)[:, None], (xs - x0)[None, :]
    smooth = (
        coarse[y0][:, x0] * (1 - fy) * (1 - fx)
        + coarse[y0 + 1][:, x0] * fy * (1 - fx)
        + coarse[y0][:, x0 + 1] * (1 - fy) * fx
        + coarse[y0 + 1][:, x0 + 1] * fy * fx
    )
    # bilinear blending lowers the variance; restore it to 1 on average
    blend_variance = float(np.mean(((1 - fy) ** 2 + fy**2) * ((1 - fx) ** 2 + fx**2)))
    return (smooth / np.float32(math.sqrt(blend_variance))).astype(np.float32)


def _flatness_field(
    intrinsics: CameraIntrinsics, noise: CameraNoise, seed: int
) -> npt.NDArray[np.float32]:
    """A unit's static depth error (H*W,), as depth error per depth² (1/mm): a bowl or a
    dome, ``depth_bowl_mm`` at the corners at 400 mm, and a fine pattern of
    ``depth_pattern_mm`` RMS at 400 mm, correlated over ``depth_pattern_px``."""
    h, w = intrinsics.height, intrinsics.width
    rng = np.random.default_rng([seed, 1 << 46])
    sign = 1.0 if rng.random() < 0.5 else -1.0
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    r2 = ((u - intrinsics.ppx) / (w / 2)) ** 2 + ((v - intrinsics.ppy) / (h / 2)) ** 2
    field = sign * noise.depth_bowl_mm * r2 / 2.0
    if noise.depth_pattern_mm > 0:
        fine = _smooth_unit_field(rng, h, w, noise.depth_pattern_px)
        field = field + noise.depth_pattern_mm * fine
    return (field.ravel() / 400.0**2).astype(np.float32)


def _factory_intrinsics(true: CameraIntrinsics, noise: CameraNoise, seed: int) -> CameraIntrinsics:
    """The intrinsics a camera's factory calibration reports: the true ones with a
    focal error (common to fx and fy, plus a tenth of it apart) and a principal-point
    error, fixed for the camera (its seed)."""
    rng = np.random.default_rng([seed, 1 << 43])
    focal, aspect = rng.normal(0.0, noise.focal_error), rng.normal(0.0, noise.focal_error / 10)
    dx, dy = rng.normal(0.0, noise.principal_point_error_px, 2)
    return dataclasses.replace(
        true,
        fx=true.fx * (1 + focal + aspect),
        fy=true.fy * (1 + focal - aspect),
        ppx=true.ppx + float(dx),
        ppy=true.ppy + float(dy),
    )


class _DisparityJumps:
    """The whole image's disparity stepping between three modes (``noise.toml`` [JUMP]):
    time is cut into holds of ``disparity_jump_hold_s`` (from a seeded phase), and in
    each the disparity is ``+jump`` or ``-jump`` with probability ``share / 2`` each,
    else on its centre mode. Returns depth error per depth² (1/mm), like the static
    disparity offset. A pure function of (seed, time)."""

    def __init__(self, noise: CameraNoise, seed: int) -> None:
        self.step = noise.disparity_jump_px / (DEPTH_FOCAL_PX * BASELINE_MM)
        self.share = noise.disparity_jump_share
        self.hold_s = noise.disparity_jump_hold_s
        self.seed = seed
        self.phase_s = float(np.random.default_rng([seed, 1 << 46]).uniform(0.0, self.hold_s))

    def at(self, t_s: float) -> float:
        """The disparity step's depth error per depth² at time ``t_s`` (s), 1/mm."""
        if self.step <= 0 or self.share <= 0:
            return 0.0
        hold = max(0, math.floor((t_s + self.phase_s) / self.hold_s))
        u = float(np.random.default_rng([self.seed, 1 << 47, hold]).random())
        if u < self.share / 2:
            return -self.step
        return self.step if u < self.share else 0.0


class _Wobble:
    """The slow common fluctuation of a camera's depth, a fraction of the depth, as a
    function of time: unit-variance noise with the correlation ``exp(-|dt| / tau)``
    (random-phase cosines with Cauchy-distributed frequencies), times its RMS at 400 mm
    over 400 mm. A pure function of (seed, time)."""

    COMPONENTS = 24

    def __init__(self, noise: CameraNoise, seed: int) -> None:
        rng = np.random.default_rng([seed, 1 << 44])
        self.scale = noise.depth_wobble_mm / 400.0
        u = rng.uniform(0.0, 1.0, self.COMPONENTS)
        self.omega = np.tan(np.pi * (u - 0.5)) / noise.depth_wobble_time_s
        self.phase = rng.uniform(0.0, 2 * np.pi, self.COMPONENTS)

    def at(self, t_s: float) -> float:
        """The fractional depth error at time ``t_s`` (s)."""
        if self.scale <= 0:
            return 0.0
        terms = np.cos(self.omega * t_s + self.phase)
        return float(self.scale * math.sqrt(2.0 / self.COMPONENTS) * terms.sum())
