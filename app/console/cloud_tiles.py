"""The live cloud cut into tiles that are sent again only when their content changes.

Every camera frame's cloud differs from the last by the sensor's noise (about 1 mm per
point at the bench's distance, spatially correlated, in 1 mm depth steps), although the
table and the samples have not moved. ``CloudTiles`` cuts the stage-frame cloud into
square XY tiles and keeps, per tile, the version it last *published*. A tile is
published again only when its content changed beyond the noise:

* Each tile is a grid of cells (``cell_voxels`` decimation voxels square). Per cell it
  follows the mean height and the point count, smoothed over frames (an exponential
  average, ``smoothing`` of the new frame), and the height's frame-to-frame variance.
* A cell differs from its published state when it became empty or occupied, or its
  smoothed height moved by more than ``tolerance_mm`` plus ``noise_sigmas`` of its own
  smoothed noise (cells on a sample's edge, where points flip between the top and the
  table, are noisier than cells on a flat top and get a wider margin).
* A tile is published again when at least ``min_changed_cells`` of its cells differ,
  or one cell's smoothed height jumped by more than ``step_mm`` (a stray point of the
  tool's carriage left behind, a dropped instrument).
  Its new content is the newest frame's points in it.

A moved sample republishes the tiles it left and the ones it reached; the tool's
moving shadow republishes the few tiles it passes; a still scene republishes nothing
(on the evidence-noise camera, about one tile a minute). The tiles are the stage
frame's, fixed from the first frame on, so a viewer's copy of each can be patched
independently.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt

from analysis.geometry import Cloud, voxel_decimate


@dataclass(frozen=True)
class TileContent:
    """One published tile: its points (N, 3) float32 in the stage frame, mm, their
    colours (N, 3) uint8 (or ``None``), and the version it was published as."""

    points_mm: npt.NDArray[np.float32]
    colors: npt.NDArray[np.uint8] | None
    version: int

    @cached_property
    def points_m_float16(self) -> npt.NDArray[np.float16]:
        """The points in metres as float16, as a browser is sent them (made once, shared
        by every browser's message)."""
        return (self.points_mm * np.float32(0.001)).astype(np.float16)

    @property
    def nbytes(self) -> int:
        """What the tile costs on the wire at float16 points and uint8 colours."""
        return len(self.points_mm) * (6 + (3 if self.colors is not None else 0))


class CloudTiles:
    """The published tiles of a live cloud (see the module docstring).

    ``origin_mm`` and ``size_mm``: the XY rectangle the tiles cover (stage frame, mm);
    points outside it go to the nearest border tile. ``voxel_mm``: the cloud's
    decimation voxel. A tile is ``tile_cells`` cells square, a cell ``cell_voxels``
    voxels square (defaults: 4.5 mm cells, 18 mm tiles).
    """

    def __init__(
        self,
        origin_mm: tuple[float, float],
        size_mm: tuple[float, float],
        *,
        voxel_mm: float = 1.5,
        cell_voxels: int = 3,
        tile_cells: int = 4,
        tolerance_mm: float = 1.0,
        noise_sigmas: float = 4.0,
        min_changed_cells: int = 3,
        step_mm: float = 5.0,
        smoothing: float = 0.3,
        light_voxel_mm: float = 3.0,
    ) -> None:
        if voxel_mm <= 0 or cell_voxels < 1 or tile_cells < 1:
            raise ValueError("voxel_mm must be > 0 and cell_voxels, tile_cells >= 1")
        if not 0.0 < smoothing <= 1.0:
            raise ValueError(f"smoothing must be in (0, 1], got {smoothing}")
        if size_mm[0] <= 0 or size_mm[1] <= 0:
            raise ValueError(f"the tiled area must have a positive size, got {size_mm} mm")
        self.origin_mm = np.asarray(origin_mm, dtype=np.float64)
        self.cell_mm = voxel_mm * cell_voxels
        self.tile_cells = tile_cells
        self.tile_mm = self.cell_mm * tile_cells
        self.tiles_xy = (
            max(1, int(np.ceil(size_mm[0] / self.tile_mm))),
            max(1, int(np.ceil(size_mm[1] / self.tile_mm))),
        )
        self.cells_xy = (self.tiles_xy[0] * tile_cells, self.tiles_xy[1] * tile_cells)
        self.tolerance_mm = tolerance_mm
        self.noise_sigmas = noise_sigmas
        self.min_changed_cells = min_changed_cells
        self.step_mm = step_mm
        self.smoothing = smoothing
        self.light_voxel_mm = light_voxel_mm
        n_cells = self.cells_xy[0] * self.cells_xy[1]
        self._mean = np.full(n_cells, np.nan)
        self._count = np.zeros(n_cells)
        self._variance = np.full(n_cells, 0.25)  # (0.5 mm)^2 until measured
        self._published_mean = np.full(n_cells, np.nan)
        self._published_count = np.zeros(n_cells)
        self._tiles: list[TileContent | None] = [None] * self.n_tiles
        self._versions = np.full(self.n_tiles, -1, dtype=np.int64)
        self._light: dict[int, TileContent] = {}
        self.frames = 0

    @property
    def n_tiles(self) -> int:
        return self.tiles_xy[0] * self.tiles_xy[1]

    def tile_rect_mm(self, tile: int) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of ``tile`` in the stage frame, mm."""
        tx, ty = divmod(tile, self.tiles_xy[1])
        x0 = float(self.origin_mm[0] + tx * self.tile_mm)
        y0 = float(self.origin_mm[1] + ty * self.tile_mm)
        return x0, y0, x0 + self.tile_mm, y0 + self.tile_mm

    def tile(self, tile: int) -> TileContent | None:
        """The published content of ``tile`` (``None``: never had points)."""
        return self._tiles[tile]

    def light(self, tile: int) -> TileContent | None:
        """``tile`` at the coarse ``light_voxel_mm`` decimation (same version)."""
        content = self._tiles[tile]
        if content is None:
            return None
        cached = self._light.get(tile)
        if cached is not None and cached.version == content.version:
            return cached
        if len(content.points_mm) == 0:
            coarse = content
        else:
            pixels = np.zeros(len(content.points_mm), dtype=np.int64)
            decimated = voxel_decimate(
                Cloud(content.points_mm, pixels, content.colors), self.light_voxel_mm
            )
            coarse = TileContent(
                np.ascontiguousarray(decimated.points_mm, dtype=np.float32),
                decimated.colors,
                content.version,
            )
        self._light[tile] = coarse
        return coarse

    def versions(self) -> npt.NDArray[np.int64]:
        """Each tile's published version (-1: never published), shape (n_tiles,); a
        copy."""
        return self._versions.copy()

    def update(self, points_mm: npt.ArrayLike, colors: npt.ArrayLike | None = None) -> list[int]:
        """Take a new frame's cloud ((N, 3) stage frame, mm; colours (N, 3) uint8) and
        return the tiles published again because of it (the first frame publishes every
        tile that has points)."""
        points = np.asarray(points_mm, dtype=np.float32).reshape(-1, 3)
        rgb = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        if rgb is not None and len(rgb) != len(points):
            raise ValueError(f"{len(points)} points but {len(rgb)} colours")
        cell, tile = self._cells_and_tiles(points)
        n_cells = len(self._mean)
        count = np.bincount(cell, minlength=n_cells).astype(np.float64)
        height_sum = np.bincount(cell, weights=points[:, 2], minlength=n_cells)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.where(count > 0, height_sum / count, np.nan)
        first = self.frames == 0
        self._smooth(mean, count)
        self.frames += 1
        if first:
            changed_tiles = np.flatnonzero(np.bincount(tile, minlength=self.n_tiles) > 0)
        else:
            changed_tiles = self._changed_tiles()
        if len(changed_tiles) == 0:
            return []
        order = np.argsort(tile, kind="stable")
        bounds = np.searchsorted(tile[order], np.arange(self.n_tiles + 1))
        cells_per_tile = self._tile_cell_index()
        for t in changed_tiles:
            rows = order[bounds[t] : bounds[t + 1]]
            previous = self._tiles[t]
            self._tiles[t] = TileContent(
                np.ascontiguousarray(points[rows]),
                None if rgb is None else np.ascontiguousarray(rgb[rows]),
                0 if previous is None else previous.version + 1,
            )
            self._versions[t] = self._tiles[t].version  # type: ignore[union-attr]
            members = cells_per_tile[t]
            self._published_mean[members] = self._mean[members]
            self._published_count[members] = self._count[members]
        return [int(t) for t in changed_tiles]

    # -- internals -----------------------------------------------------------------------

    def _cells_and_tiles(
        self, points: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        """Each point's cell and tile index."""
        xy = (points[:, :2].astype(np.float64) - self.origin_mm) / self.cell_mm
        cx = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, self.cells_xy[0] - 1)
        cy = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, self.cells_xy[1] - 1)
        cell = cx * self.cells_xy[1] + cy
        tile = (cx // self.tile_cells) * self.tiles_xy[1] + cy // self.tile_cells
        return cell, tile

    def _smooth(self, mean: npt.NDArray[np.float64], count: npt.NDArray[np.float64]) -> None:
        """Fold one frame's per-cell mean height and count into the smoothed state."""
        a = self.smoothing
        seen = ~np.isnan(mean)
        known = ~np.isnan(self._mean)
        both = seen & known
        deviation = np.where(both, mean - np.where(known, self._mean, 0.0), 0.0)
        # the noise estimate follows slowly and ignores jumps beyond 2 mm, so a real step
        # does not widen its own cell's margin before it is seen
        slow = a / 4.0
        clipped = np.minimum(deviation**2, 4.0)
        updated = (1 - slow) * self._variance + slow * clipped
        self._variance = np.where(both, updated, self._variance)
        self._mean = np.where(
            both, self._mean + a * deviation, np.where(seen & ~known, mean, self._mean)
        )
        self._count = (1 - a) * self._count + a * count
        # a cell empty long enough forgets its height
        self._mean[self._count < 0.05] = np.nan

    def _changed_tiles(self) -> npt.NDArray[np.int64]:
        occupied_now = self._count > 2.0 / 3.0
        occupied_then = self._published_count > 2.0 / 3.0
        margin = self.tolerance_mm + self.noise_sigmas * np.sqrt(
            self._variance * self.smoothing / (2.0 - self.smoothing)
        )
        with np.errstate(invalid="ignore"):
            moved = np.abs(self._mean - self._published_mean) > margin
            stepped = np.abs(self._mean - self._published_mean) > self.step_mm
        differs = (occupied_now != occupied_then) | (occupied_now & occupied_then & moved)
        k = self.tile_cells
        shape = (self.tiles_xy[0], k, self.tiles_xy[1], k)
        per_tile = differs.reshape(shape).sum(axis=(1, 3))
        steps = (occupied_now & occupied_then & stepped).reshape(shape).any(axis=(1, 3))
        return np.flatnonzero((per_tile.ravel() >= self.min_changed_cells) | steps.ravel())

    def _tile_cell_index(self) -> list[npt.NDArray[np.int64]]:
        cached = getattr(self, "_cell_index_cache", None)
        if cached is not None:
            return cached
        k = self.tile_cells
        index = np.arange(self.cells_xy[0] * self.cells_xy[1]).reshape(self.cells_xy)
        tiles = [
            index[tx * k : (tx + 1) * k, ty * k : (ty + 1) * k].ravel()
            for tx in range(self.tiles_xy[0])
            for ty in range(self.tiles_xy[1])
        ]
        self._cell_index_cache = tiles
        return tiles
