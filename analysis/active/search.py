"""The active search as a loop over its parts (see ``analysis.active`` for the method).

``ActiveSearch.steps`` is the plan's step protocol: it yields a target (x, y) mm in the
stage frame, records the result (``SearchState.record``), refits the surrogate
(``refit``) and asks the chooser for the next candidate: the initial design
(``analysis.active.design``), then the acquisition — lone-reading checks
(``analysis.active.lone_readings``), traces (``analysis.active.trace``), bracket
bisection or exploration, or straddle (``analysis.active.brackets``).
"""

from __future__ import annotations

from collections.abc import Generator
from typing import Protocol

import numpy as np
import numpy.typing as npt

from analysis.active.brackets import bisect_or_explore, straddle
from analysis.active.config import Config
from analysis.active.design import Candidates, initial_design
from analysis.active.lone_readings import LoneReadingChecks
from analysis.active.state import SearchState, refit
from analysis.active.surrogate import make_surrogate
from analysis.active.trace import TraceState, refine, trace, trace_start


class SearchablePlan(Protocol):
    """What a search needs of its plan (``ActivePlan`` has it)."""

    @property
    def config(self) -> Config:
        """The parsed parameters."""
        ...

    @property
    def grid(self) -> Candidates:
        """The candidate grid."""
        ...


class ActiveSearch:
    """The running state of one ``ActivePlan`` search (one per ``steps()`` call).

    Attributes after each probe: ``points_xy_mm`` (probed points, (n, 2) mm), ``values``
    (their P(class), ``None`` when unclassified), ``mean`` and ``std`` (the surrogate at
    every candidate, (M,)), ``uncertainty_mm`` (the stopping figure, mm) and
    ``stop_reason`` (``budget``, ``tolerance`` or ``exhausted`` once it has stopped).
    The parts' own records are ``state`` (``SearchState``), ``tracer`` (``TraceState``)
    and ``lone_readings`` (``LoneReadingChecks``).
    """

    def __init__(self, plan: SearchablePlan) -> None:
        self.plan = plan
        self.config = plan.config
        grid = plan.grid
        self.stop_reason: str | None = None
        self.surrogate = make_surrogate(self.config.surrogate, self.config.surrogate_params)
        rng = np.random.default_rng(self.config.seed)
        jitter = rng.uniform(0.0, 1e-9, grid.points.shape[0])  # a seeded tie-break
        self._design_rng = rng
        self.state = SearchState.start(self.config, grid, jitter)
        self.tracer = TraceState()
        self.lone_readings = LoneReadingChecks()

    # -- the loop ------------------------------------------------------------------------

    def steps(self) -> Generator[tuple[float, float], object, None]:
        """The step protocol: yields (x, y) mm, receives each probe's result."""
        config, state = self.config, self.state
        design = initial_design(
            state.grid, config.initial_probes, config.min_spacing_mm, self._design_rng
        )
        chooser = self._chooser(design)
        for k in range(config.budget):
            index = next(chooser)
            if index is None:
                self.stop_reason = "exhausted"
                return
            x, y = (float(v) for v in state.candidates[index])
            result = yield (x, y)
            state.record(index, result)
            if k + 1 >= len(design):
                refit(state, self.surrogate)
                if state.uncertainty_mm <= config.tolerance_mm and k + 1 < config.budget:
                    self.stop_reason = "tolerance"
                    return
        self.stop_reason = "budget"

    def _chooser(self, design: list[int]) -> Generator[int | None, None, None]:
        """Candidate indices, one per probe (``None``: nothing left to probe): the initial
        design, then the acquisition's choices. It is advanced once per probe, after the
        previous probe is recorded (and the surrogate refitted), so it reads the results
        from the search's state."""
        for index in design:
            yield index if self.state.available[index] else self._choose()
        if self.config.acquisition == "trace":
            yield from self._trace_moves()
        while True:
            yield from self.lone_readings.moves(self.state)
            yield self._choose()

    def _trace_moves(self) -> Generator[int | None, None, None]:
        """The ``trace`` acquisition after the initial design: find a bracket away from
        the boundary traced so far and narrow it, trace the boundary from it both ways,
        again for every other part found; when there is none, one refinement pass, then
        bisect or explore. Lone readings are checked between traces."""
        state, tracer = self.state, self.tracer
        refined = False
        while True:
            yield from self.lone_readings.moves(state)
            if not state.available.any():
                yield None
                return
            start = trace_start(state, tracer)
            if start is None and not refined:
                refined = True
                yield from refine(state, tracer)
                continue
            if start is None:
                yield self._bisect_or_explore()
            elif isinstance(start, int):
                yield start  # narrowing a bracket before tracing from it
            else:
                point, normal = start
                before = len(state.points)
                yield from trace(state, tracer, point, normal)
                if len(state.points) == before and not state.available.any():
                    yield None
                    return

    def _choose(self) -> int | None:
        """The next candidate: with ``bisect`` (and ``trace`` once traced), whichever is
        wider, the widest bracket (half its length) or the largest gap (distance to the
        nearest probe) among candidates where the surrogate finds the boundary plausible;
        with ``straddle``, the best straddle score. ``None`` if no candidate is free."""
        if not self.state.available.any():
            return None
        if self.config.acquisition in ("bisect", "trace"):
            return self._bisect_or_explore()
        return straddle(self.state)

    def _bisect_or_explore(self) -> int:
        return bisect_or_explore(self.state, self.tracer.crossings, self.tracer.spacing_mm)

    # -- the state, as attributes --------------------------------------------------------

    @property
    def candidates(self) -> npt.NDArray[np.float64]:
        """Every point the search may probe, (M, 2) mm."""
        return self.state.candidates

    @property
    def available(self) -> npt.NDArray[np.bool_]:
        """Candidates (M,) that may still be probed."""
        return self.state.available

    @property
    def points(self) -> list[tuple[float, float]]:
        """Probed points so far (where the stage really was), mm."""
        return self.state.points

    @property
    def points_xy_mm(self) -> npt.NDArray[np.float64]:
        """Probed points so far, (n, 2) mm."""
        return self.state.points_xy_mm

    @property
    def values(self) -> list[float | None]:
        """The probes' P(class of interest), ``None`` when unclassified."""
        return self.state.values

    @property
    def mean(self) -> npt.NDArray[np.float64]:
        """The surrogate's mean probability at every candidate, (M,)."""
        return self.state.mean

    @property
    def std(self) -> npt.NDArray[np.float64]:
        """The surrogate's SD of the probability at every candidate, (M,)."""
        return self.state.std

    @property
    def uncertainty_mm(self) -> float:
        """The stopping figure: expected displacement of the estimated boundary, mm."""
        return self.state.uncertainty_mm

    @property
    def level_length_mm(self) -> float:
        """Length of the surrogate's level line at the last fit, mm."""
        return self.state.level_length_mm

    @property
    def crossings(self) -> list[tuple[float, float]]:
        """Where the traced stations found the boundary (``trace``), mm, in the order found."""
        return self.tracer.crossings

    @property
    def station_probes(self) -> list[int]:
        """Probes each traced station spent (0 when it reused earlier probes only)."""
        return self.tracer.station_probes

    @property
    def _paths(self) -> list[tuple[list[int], bool]]:
        """Traces: their crossings (indices into ``crossings``) in order, closed?"""
        return self.tracer.paths

    @property
    def refined_from(self) -> int | None:
        """Probes made when the refinement pass began (``trace``; ``None``: not yet)."""
        return self.tracer.refined_from

    @property
    def confirmations(self) -> list[int]:
        """Probes (indices) made to check a lone reading beside it."""
        return self.lone_readings.confirmations

    def outvoted(self) -> list[int]:
        """Probes (indices) whose reading two re-probes beside them contradicted, as every
        neighbour did: left out as misreadings."""
        return self.state.outvoted()
