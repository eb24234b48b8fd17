"""Lone readings: a probe that every neighbour contradicts is probed again beside it.

A *lone reading* is a classified probe whose side of the level every Delaunay neighbour
contradicts (``analysis.maps.lone_probes``). ``LoneReadingChecks.moves`` probes the free
candidate nearest it within ``analysis.maps.OUTVOTE_RADIUS_MM`` (mm, stage frame) and,
if that one contradicts it too, the free candidate within the radius on its other side.
Two contradicting re-probes outvote it (``analysis.maps.outvoted_probes``; then
``SearchState.usable`` leaves it out of the surrogate and the brackets); a re-probe that
agrees ends the check and the reading stands (a small feature, now confirmed).
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field

import numpy as np

from analysis.active.state import SearchState
from analysis.maps import OUTVOTE_RADIUS_MM, lone_probes


def beside(state: SearchState, point: np.ndarray, away: np.ndarray | None) -> int | None:
    """The free candidate within ``OUTVOTE_RADIUS_MM`` of ``point`` (2,) mm: the nearest,
    or with ``away`` (a direction (2,), mm) the one farthest along its opposite; ``None``
    if none is free there."""
    free = np.flatnonzero(state.available)
    offsets = state.candidates[free] - point
    gaps = np.hypot(*offsets.T)
    near = gaps <= OUTVOTE_RADIUS_MM
    if not near.any():
        return None
    free, offsets, gaps = free[near], offsets[near], gaps[near]
    score = gaps if away is None else offsets @ away  # most negative: the other side
    return int(free[int(np.argmin(score + state.jitter[free]))])


@dataclass
class LoneReadingChecks:
    """The lone readings checked so far and the probes spent on them.

    ``checked``: lone readings (probe indices) checked, or that could not be (nowhere
    free beside them); ``confirmations``: the indices of the probes made beside them.
    """

    checked: set[int] = field(default_factory=set)
    confirmations: list[int] = field(default_factory=list)

    def moves(self, state: SearchState) -> Generator[int, None, None]:
        """Candidate indices to probe beside each lone reading not checked yet, one or
        two per reading (see the module docstring); ends when none is left unchecked or
        no candidate is free. The caller records each probe in ``state`` before
        advancing the generator: the second re-probe depends on the first's reading.

        Two probes on either side keep a true reading close to a boundary (one of them
        falls on its side); a misreading far from the boundary costs two probes instead
        of a traced island.
        """
        level = state.config.level
        while state.available.any():
            usable = state.usable()
            sides = [state.values[i] >= level for i in usable]  # type: ignore[operator]
            lone = [usable[k] for k in lone_probes(state.points_xy_mm[usable], sides)]
            lone = [i for i in lone if i not in self.checked]
            if not lone:
                return
            probe = lone[0]
            self.checked.add(probe)
            here = state.points_xy_mm[probe]
            first = beside(state, here, None)
            if first is None:
                continue  # nowhere free beside it: the reading stands
            self.confirmations.append(len(state.points))
            yield first
            again = state.values[-1]
            inside = state.values[probe] >= level  # type: ignore[operator]
            if again is None or (again >= level) == inside:
                continue  # unclassified, or it agrees: the reading stands
            second = beside(state, here, state.points_xy_mm[-1] - here)
            if second is None or not state.available.any():
                continue
            self.confirmations.append(len(state.points))
            yield second
