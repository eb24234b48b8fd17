"""Active boundary search: an adaptive plan that probes where the boundary is least certain.

Frame and units: the stage frame, millimetres, seconds. The plan works inside a region of
interest (ROI) polygon, like the spokes plan, and looks for the border of one class (the
*class of interest*, e.g. ``tpu`` or ``porcine``) against everything else.

How it chooses (after Garg et al., CASE 2016, GP adaptive sampling, and the straddle /
level-set heuristics of Bryan et al., NeurIPS 2005):

1. Candidates: a square grid of ``grid_mm`` over the ROI clipped to the workspace, every
   point snapped to the stage resolution. Targets are only ever candidates, so the plan
   never leaves the ROI or the workspace, and a probed candidate (and every candidate
   closer than ``min_spacing_mm`` to a probed point) is never offered again.
2. Initial design: ``initial_probes`` points, a third along the ROI's edge (so the
   probes' hull covers the ROI) and the rest space-filling (a Halton sequence with a
   seeded shift), snapped to candidates and visited in nearest-neighbour order.
3. After every probe a *surrogate* (by default a Gaussian process, Matérn 5/2, on the
   probe's P(class of interest)) is refitted; it gives a mean ``mu`` and a standard
   deviation ``sigma`` of the probability at every candidate.
4. The next target. With acquisition ``trace`` (the default) the plan follows the
   boundary once it has found it (stations of a boundary tracer, below); with
   ``bisect`` it always takes whichever of two moves promises more, both measured in
   mm of possible boundary error, less ``travel_weight_per_s`` times the stage's move
   time (``MotionModel``) from the last probe:

   * *bisect a bracket*: a bracket is an edge of the classified probes' Delaunay
     triangulation whose ends lie on either side of the 0.5 level (where the boundary
     estimate of ``analysis.maps.estimate_boundary`` crosses it). The widest bracket
     longer than ``bracket_mm`` scores half its length, and is split at the free
     candidate nearest its 0.5 crossing;
   * *explore*: a candidate where the surrogate finds the boundary plausible
     (``|mu - level| <= kappa*sigma``) scores its distance to the nearest probe times
     ``2*Phi(-|mu - level| / sigma)`` (1 on the surrogate's level line, towards 0 where
     it is sure). This follows the boundary into unprobed stretches and finds parts
     that no bracket spans yet.

   ``trace``: the shortest bracket (after the initial design) is bisected down to
   ``TRACE_START_WIDTHS`` trace widths w (``trace_width_mm``); from its crossing the
   plan walks along the boundary in *stations* every s mm (``trace_step_mm``; coarser
   when the budget left could not go all the way round at that spacing, judged from the
   length of the surrogate's level line). Each station predicts the next crossing from
   the last few (a curve fitted through them, its curvature shrunk towards a straight
   line; at the start the normal is down the surrogate's slope), probes there, then w
   further out if that probe was inside or w further in if it was outside, and keeps
   stepping (then bisecting) until the class flips: the crossing is where P crosses the
   level linearly between the last two probes either side. The walk goes both ways from
   the first crossing and ends where it comes back within s/2 of a crossing found
   before (the boundary closed), at the region's edge (with a last station along the
   edge itself, so that the estimate is pinned where the boundary leaves the region),
   or after two stations in a row found no flip (a misclassified or unclassified
   probe, or a wrong turn). Then the next bracket farther than s from every crossing
   starts another trace (another part of the boundary). When there is none, a
   *refinement pass* puts a station halfway between each two neighbouring crossings of
   every trace (on the chord's midpoint, across the chord), so that the boundary
   estimate between stations is measured, not bridged by a chord that cuts a curved
   boundary short. After that the plan bisects and explores as ``bisect`` does,
   exploring only farther than s from the traced crossings. So most probes lie within
   w of the boundary, about two per station, and a closed boundary of length L costs
   about 2.4 L / s probes to trace and as many again to refine.

   With acquisition ``straddle`` the target maximises the straddle score
   ``kappa*sigma - |mu - level|`` less the travel cost (probability units).
   Whatever the acquisition, once the initial design is done and between traces, a
   *lone reading* (a classified probe whose every Delaunay neighbour reads the other
   side of the level) is probed again beside it (within
   ``analysis.maps.OUTVOTE_RADIUS_MM``), and if that probe sides with the neighbours,
   once more on its other side. Two such re-probes outvote it: it is left out of the
   surrogate and the brackets, as ``analysis.maps.estimate_boundary`` leaves it out of
   the boundary; a re-probe that sides with it confirms it (a small feature). A
   misreading far from the boundary costs two probes instead of a traced island.
5. Stopping: the budget, or the boundary uncertainty falling to ``tolerance_mm``. That
   uncertainty is the expected area on the wrong side of the estimated boundary,
   ``sum over candidates of Phi(-|mu - level| / sigma) * grid_mm²``, divided by the
   length of the estimated boundary (the ``level`` line of ``mu``): a mean displacement
   of the boundary in mm. Also when no candidate is left.

The plan receives each probe's result through the step protocol of
``analysis.planning`` (``next`` then ``send`` per probe). It reads ``result
["probabilities"]`` (``{class: p}``, ``None`` when the probe was not classified) and,
when present, ``result["x_mm"]``/``["y_mm"]`` (where the probe really was; on a resume
these come from the session). Unclassified probes still count towards the budget and are
never repeated, but do not enter the surrogate. Everything is deterministic for a seed:
the same results give the same targets, so a saved plan (``to_dict``/``Plan.from_dict``)
replayed with the recorded results continues exactly where it stopped.

Surrogates are pluggable: register a class with ``@register_surrogate("name")`` that has
``fit(points_xy_mm (N, 2), values (N,))`` and ``predict(points_xy_mm (M, 2)) -> (mean (M,),
std (M,))``, then build the plan with ``surrogate="name"`` (see docs/EXTENDING.md).

The parts (each usable and testable alone; ``search`` is the loop over them):

* ``analysis.active.config``: the constants, ``Config`` and ``parse_config``.
* ``analysis.active.numerics``: distances, the normal CDF, stage move times, Halton.
* ``analysis.active.surrogate``: the ``Surrogate`` protocol, its registry, the GP.
* ``analysis.active.design``: the candidate grid and the initial design.
* ``analysis.active.state``: ``SearchState`` (probes, map), ``record``, ``refit``.
* ``analysis.active.lone_readings``: re-probes beside lone readings (outvoting).
* ``analysis.active.brackets``: Delaunay brackets, bisect/explore and straddle.
* ``analysis.active.station``: one tracer station, its next-crossing prediction.
* ``analysis.active.trace``: the tracer (start, follow, edge, joins, refinement).
* ``analysis.active.search``: ``ActiveSearch``, the step loop choosing among them.
* ``analysis.active.plan``: ``ActivePlan`` and the builder ``active`` (registered on
  import of this package).
"""

from analysis.active.config import (
    ACQUISITIONS,
    DEFAULT_KAPPA,
    DEFAULT_LEVEL,
    DEFAULT_TRACE_STEP_MM,
    DEFAULT_TRACE_WIDTH_MM,
    KIND,
    MAX_CANDIDATES,
    TRACE_EDGE_MARGIN_MM,
    TRACE_EDGE_MIN_COS,
    TRACE_FIRST_STEP_MM,
    TRACE_FIT_POINTS,
    TRACE_LENGTH_MARGIN,
    TRACE_MAX_COARSENING,
    TRACE_MAX_STEPS,
    TRACE_PLAIN_STEPS,
    TRACE_PRIOR_RADIUS_MM,
    TRACE_PROBES_PER_STATION,
    TRACE_REACH_MM,
    TRACE_SNAP,
    TRACE_START_PROBES,
    TRACE_START_WIDTHS,
)
from analysis.active.plan import ActivePlan, active
from analysis.active.search import ActiveSearch
from analysis.active.surrogate import (
    SURROGATES,
    GaussianProcessSurrogate,
    Surrogate,
    SurrogateFactory,
    make_surrogate,
    register_surrogate,
)

__all__ = [
    "ACQUISITIONS",
    "DEFAULT_KAPPA",
    "DEFAULT_LEVEL",
    "DEFAULT_TRACE_STEP_MM",
    "DEFAULT_TRACE_WIDTH_MM",
    "KIND",
    "MAX_CANDIDATES",
    "SURROGATES",
    "TRACE_EDGE_MARGIN_MM",
    "TRACE_EDGE_MIN_COS",
    "TRACE_FIRST_STEP_MM",
    "TRACE_FIT_POINTS",
    "TRACE_LENGTH_MARGIN",
    "TRACE_MAX_COARSENING",
    "TRACE_MAX_STEPS",
    "TRACE_PLAIN_STEPS",
    "TRACE_PRIOR_RADIUS_MM",
    "TRACE_PROBES_PER_STATION",
    "TRACE_REACH_MM",
    "TRACE_SNAP",
    "TRACE_START_PROBES",
    "TRACE_START_WIDTHS",
    "ActivePlan",
    "ActiveSearch",
    "GaussianProcessSurrogate",
    "Surrogate",
    "SurrogateFactory",
    "active",
    "make_surrogate",
    "register_surrogate",
]
