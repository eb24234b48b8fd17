"""Surrogates of the class probability: the protocol, their registry and the GP.

A surrogate is fitted to the probes' P(class of interest) at their stage-frame points
(mm) after every probe and predicts a mean and an SD of that probability anywhere.
Register another with ``@register_surrogate("name")`` (see docs/EXTENDING.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt

from analysis.active.config import KIND
from analysis.active.numerics import distances
from analysis.planning import PlanError


@runtime_checkable
class Surrogate(Protocol):
    """A model of the class probability over the plane, refitted after every probe."""

    def fit(self, points_xy_mm: npt.NDArray[np.float64], values: npt.NDArray[np.float64]) -> None:
        """Fit to probabilities ``values`` (N,) at ``points_xy_mm`` (N, 2), mm (N may be 0)."""
        ...

    def predict(
        self, points_xy_mm: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Mean and standard deviation (both (M,)) of the probability at (M, 2) points."""
        ...


SurrogateFactory = TypeVar("SurrogateFactory", bound=Callable[..., Surrogate])

SURROGATES: dict[str, Callable[..., Surrogate]] = {}
"""Surrogate models by name; add to it with ``register_surrogate``."""


def register_surrogate(name: str) -> Callable[[SurrogateFactory], SurrogateFactory]:
    """Decorator registering a surrogate class (or factory) under ``name``.

    It is called with the plan's ``surrogate_params`` as keyword arguments and must
    return an object with ``fit`` and ``predict`` (see ``Surrogate``). Refuses a name
    already taken.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a surrogate needs a non-empty string name, got {name!r}")

    def decorate(factory: SurrogateFactory) -> SurrogateFactory:
        if name in SURROGATES:
            raise ValueError(f"surrogate {name!r} is already registered")
        SURROGATES[name] = factory
        return factory

    return decorate


def make_surrogate(name: str, params: Mapping[str, Any] | None = None) -> Surrogate:
    """A new surrogate of a registered ``name`` built with ``params``; ``PlanError`` if
    the name is unknown or the parameters do not fit."""
    factory = SURROGATES.get(name)
    if factory is None:
        known = ", ".join(sorted(SURROGATES)) or "none"
        raise PlanError(f"{KIND}: unknown surrogate {name!r}; known: {known}")
    try:
        model = factory(**dict(params or {}))
    except (TypeError, ValueError) as error:
        raise PlanError(f"{KIND}: surrogate {name!r}: {error}") from None
    if not isinstance(model, Surrogate):
        raise PlanError(f"{KIND}: surrogate {name!r} has no fit/predict methods")
    return model


def matern52(distance_mm: np.ndarray, length_mm: float) -> np.ndarray:
    """The Matérn 5/2 correlation (unit amplitude) at distances ``distance_mm`` (any
    shape, mm) for length scale ``length_mm``: 1 at 0, falling smoothly towards 0."""
    scaled = math.sqrt(5.0) * distance_mm / length_mm
    return (1.0 + scaled + scaled * scaled / 3.0) * np.exp(-scaled)


@register_surrogate("gp")
class GaussianProcessSurrogate:
    """Gaussian-process regression of the class probability (Matérn 5/2 kernel).

    Prior: mean ``prior_mean`` (0.5: unknown ground is on the boundary level), amplitude
    ``amplitude`` (SD of the probability, 0.5), observation noise ``noise`` (SD of a
    classifier's probability at one point, 0.05). The length scale (mm) is the one of
    ``length_scales_mm`` with the highest log marginal likelihood, chosen at every fit;
    a fixed list keeps the fit deterministic and cheap (N ≤ a few hundred probes).
    ``predict`` returns the latent function's mean and SD (noise excluded).
    """

    def __init__(
        self,
        *,
        length_scales_mm: Sequence[float] = (4.0, 6.0, 8.0),
        noise: float = 0.05,
        amplitude: float = 0.5,
        prior_mean: float = 0.5,
    ) -> None:
        scales = [float(s) for s in length_scales_mm]
        if not scales or not all(math.isfinite(s) and s > 0 for s in scales):
            raise ValueError(f"length_scales_mm must be positive mm, got {length_scales_mm!r}")
        for name, value in (("noise", noise), ("amplitude", amplitude)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        self.length_scales_mm = scales
        self.noise = float(noise)
        self.amplitude = float(amplitude)
        self.prior_mean = float(prior_mean)
        self.length_mm = scales[len(scales) // 2]
        """The length scale chosen at the last fit, mm."""
        self._x = np.zeros((0, 2))
        self._alpha = np.zeros(0)
        self._chol: np.ndarray | None = None
        self._cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def fit(self, points_xy_mm: npt.NDArray[np.float64], values: npt.NDArray[np.float64]) -> None:
        """Fit to ``values`` (N,) at ``points_xy_mm`` (N, 2) mm; N = 0 leaves the prior."""
        from scipy.linalg import cho_factor, cho_solve

        x = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
        y = np.asarray(values, dtype=np.float64).reshape(-1) - self.prior_mean
        self._x = x
        if x.shape[0] == 0:
            self._chol, self._alpha = None, np.zeros(0)
            return
        distance = distances(x, x)
        best: tuple[float, float, Any, np.ndarray] | None = None
        for length in self.length_scales_mm:
            k = self.amplitude**2 * matern52(distance, length)
            k[np.diag_indices_from(k)] += self.noise**2
            factor = cho_factor(k, lower=True)
            alpha = cho_solve(factor, y)
            log_det = 2.0 * float(np.log(np.diag(factor[0])).sum())
            evidence = -0.5 * float(y @ alpha) - 0.5 * log_det
            if best is None or evidence > best[0] + 1e-9:
                best = (evidence, length, factor, alpha)
        assert best is not None
        _, self.length_mm, factor, self._alpha = best
        self._chol = factor[0]

    def _cross_distances(self, points: np.ndarray) -> np.ndarray:
        """Distances (N, M) from the training points to ``points``; rows for training
        points already seen with the same query points are reused (an active search
        asks about the same candidates after every probe)."""
        cached = self._cache
        if (
            cached is not None
            and cached[0].shape == points.shape
            and np.array_equal(cached[0], points)
            and cached[1].shape[0] <= self._x.shape[0]
            and np.array_equal(cached[1], self._x[: cached[1].shape[0]])
        ):
            known = cached[1].shape[0]
            rows = np.vstack([cached[2], distances(self._x[known:], points)])
        else:
            rows = distances(self._x, points)
        self._cache = (points.copy(), self._x.copy(), rows)
        return rows

    def predict(
        self, points_xy_mm: npt.NDArray[np.float64]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Posterior mean and SD of the probability at (M, 2) points, mm; both (M,)."""
        from scipy.linalg import solve_triangular

        points = np.asarray(points_xy_mm, dtype=np.float64).reshape(-1, 2)
        if self._chol is None or self._x.shape[0] == 0:
            return (
                np.full(points.shape[0], self.prior_mean),
                np.full(points.shape[0], self.amplitude),
            )
        cross = self.amplitude**2 * matern52(self._cross_distances(points), self.length_mm)
        mean = self.prior_mean + cross.T @ self._alpha
        v = solve_triangular(self._chol, cross, lower=True, check_finite=False)
        variance = self.amplitude**2 - (v * v).sum(axis=0)
        return mean, np.sqrt(np.maximum(variance, 1e-12))
