"""The state of one active search: what was probed, what it read, what the map says.

``SearchState`` holds the candidates still free, the probed points (stage frame, mm)
and their P(class of interest), and the surrogate's mean and SD at every candidate.
``record`` adds a probe's result, ``refit`` refits the surrogate and the stopping
figure (``boundary_uncertainty_mm``). The other parts read this state and the search
loop (``analysis.active.search``) is the only one that changes it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from analysis.active.config import KIND, Config
from analysis.active.design import Candidates
from analysis.active.numerics import normal_cdf
from analysis.active.surrogate import Surrogate
from analysis.maps import outvoted_probes
from analysis.planning import PlanError


@dataclass(eq=False)
class SearchState:
    """Probes and map of a running search.

    ``available`` (M,) marks the candidates (``grid.points``, (M, 2) mm) that may still
    be probed; ``points`` are the probes' real positions (mm, stage frame) and
    ``values`` their P(class) (``None``: unclassified); ``mean`` and ``std`` (M,) are the
    surrogate at every candidate; ``jitter`` (M,) is a seeded tie-break far below any
    score. ``uncertainty_mm`` is the stopping figure and ``level_length_mm`` the length
    of the surrogate's level line (mm), both from the last ``refit``.
    """

    config: Config
    grid: Candidates
    jitter: np.ndarray
    available: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    points: list[tuple[float, float]] = field(default_factory=list)
    values: list[float | None] = field(default_factory=list)
    uncertainty_mm: float = math.inf
    level_length_mm: float = 0.0
    _sorted: tuple[int, list[int], list[int]] = field(
        default=(-1, [], []), init=False, repr=False
    )  # (probes seen, usable, outvoted), recomputed when a probe is added

    @classmethod
    def start(cls, config: Config, grid: Candidates, jitter: np.ndarray) -> SearchState:
        """A search with nothing probed yet: every candidate free, the map at the level
        with SD 1; ``jitter`` (M,) the tie-break."""
        count = grid.points.shape[0]
        return cls(
            config=config,
            grid=grid,
            jitter=jitter,
            available=np.ones(count, dtype=bool),
            mean=np.full(count, config.level),
            std=np.full(count, 1.0),
        )

    @property
    def candidates(self) -> npt.NDArray[np.float64]:
        """Every point the search may probe, (M, 2) mm."""
        return self.grid.points

    @property
    def points_xy_mm(self) -> npt.NDArray[np.float64]:
        """Probed points so far, (n, 2) mm."""
        return np.array(self.points, dtype=np.float64).reshape(-1, 2)

    def unclassified_xy_mm(self) -> npt.NDArray[np.float64]:
        """The probes that were not classified (they told nothing), (u, 2) mm."""
        return self.points_xy_mm[[v is None for v in self.values]]

    def usable(self) -> list[int]:
        """Probes (indices) that enter the surrogate and the brackets: the classified ones
        less the outvoted (``analysis.maps.outvoted_probes``, as the boundary estimate
        leaves them out)."""
        return self._sorted_probes()[0]

    def outvoted(self) -> list[int]:
        """Probes (indices) whose reading two re-probes beside them contradicted, as every
        neighbour did: left out as misreadings."""
        return self._sorted_probes()[1]

    def _sorted_probes(self) -> tuple[list[int], list[int]]:
        count, usable, outvoted = self._sorted
        if count != len(self.values):
            known = [i for i, v in enumerate(self.values) if v is not None]
            sides = [self.values[i] >= self.config.level for i in known]  # type: ignore[operator]
            dropped = {known[k] for k in outvoted_probes(self.points_xy_mm[known], sides)}
            usable = [i for i in known if i not in dropped]
            outvoted = sorted(dropped)
            self._sorted = (len(self.values), usable, outvoted)
        return usable, outvoted

    def record(self, index: int, result: object) -> None:
        """Keep the probe of candidate ``index`` (where it really was, and its P(class)
        from ``result["probabilities"]``); retire the candidates within
        ``min_spacing_mm`` of it. ``PlanError`` if the model lacks the class."""
        point = self.candidates[index]
        value: float | None = None
        if isinstance(result, Mapping):
            x, y = result.get("x_mm"), result.get("y_mm")
            if isinstance(x, (int, float)) and isinstance(y, (int, float)):
                recorded = np.array([float(x), float(y)])
                # where the stage really was: the candidate itself unless it is off by
                # more than a stage step (then the recorded point is what was probed)
                if float(np.hypot(*(recorded - point))) > self.config.workspace.resolution_mm:
                    point = recorded
            probabilities = result.get("probabilities")
            if isinstance(probabilities, Mapping) and probabilities:
                if self.config.class_name not in probabilities:
                    raise PlanError(
                        f"{KIND}: the model has no class {self.config.class_name!r} "
                        f"(its classes: {', '.join(sorted(map(str, probabilities)))})"
                    )
                value = float(probabilities[self.config.class_name])
        self.points.append((float(point[0]), float(point[1])))
        self.values.append(value)
        self.available[index] = False
        near = np.hypot(*(self.candidates - point).T) < self.config.min_spacing_mm - 1e-9
        self.available &= ~near


def refit(state: SearchState, surrogate: Surrogate) -> None:
    """Refit ``surrogate`` to the usable probes and update the state's map (``mean``,
    ``std``), ``uncertainty_mm`` and ``level_length_mm``. ``PlanError`` once the initial
    design is done with no probe classified."""
    config = state.config
    known = state.usable()
    if not known and len(state.values) >= config.initial_probes:
        raise PlanError(
            f"{KIND}: none of the first {len(state.values)} probes was classified; an "
            "active search needs a model (give the scan one)"
        )
    x = state.points_xy_mm[known]
    y = np.array([state.values[i] for i in known], dtype=np.float64)
    surrogate.fit(x, y)
    state.mean, state.std = surrogate.predict(state.candidates)
    state.uncertainty_mm, state.level_length_mm = boundary_uncertainty_mm(
        state.grid, state.mean, state.std, config.level, config.grid_mm
    )


def boundary_uncertainty_mm(
    grid: Candidates, mean: np.ndarray, std: np.ndarray, level: float, cell_mm: float
) -> tuple[float, float]:
    """The stopping figure and the level line's length, both mm.

    The expected area on the wrong side of the estimated boundary (mm²: the sum over
    candidates of ``Phi(-|mean - level| / std)`` times ``cell_mm``², the grid cell)
    divided by the length of the ``level`` line of ``mean`` (mm, at least ``cell_mm``):
    a mean displacement of the boundary. ``mean`` and ``std`` are (M,), one per
    candidate of ``grid``.
    """
    import contourpy

    gap = np.abs(mean - level)
    wrong = normal_cdf(-gap / np.maximum(std, 1e-12))
    area = float(wrong.sum()) * cell_mm**2
    surface = np.full((grid.y_mm.size, grid.x_mm.size), np.nan)
    surface[grid.rows, grid.columns] = mean
    length = 0.0
    if grid.x_mm.size >= 2 and grid.y_mm.size >= 2:
        generator = contourpy.contour_generator(grid.x_mm, grid.y_mm, np.ma.masked_invalid(surface))
        for line in generator.lines(level):
            line = np.asarray(line)
            if line.shape[0] >= 2:
                length += float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
    return area / max(length, cell_mm), length
