"""The colours of a class's probability, 0 (blue) through 0.5 (violet) to 1 (red), as the
console, its figures and the exported recordings draw them."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

UNCLASSIFIED_RGB = (150, 150, 150)
PROBABILITY_STOPS_RGB = ((35, 85, 255), (165, 60, 200), (235, 35, 35))
"""Probability 0, 0.5 and 1: saturated blue, violet, red. No stop is pale, so a probe
of either class is clearly coloured even a few pixels across and under the scene's
lights (a diverging map's white middle made P near 0.3 look white)."""


def _colormap_lut() -> npt.NDArray[np.uint8]:
    stops = np.asarray(PROBABILITY_STOPS_RGB, dtype=np.float64)
    at = np.linspace(0.0, 1.0, 256)
    where = np.linspace(0.0, 1.0, len(stops))
    channels = [np.interp(at, where, stops[:, k]) for k in range(3)]
    return np.column_stack(channels).round().astype(np.uint8)


LUT = _colormap_lut()
"""(256, 3) RGB: probability 0 (blue) through 0.5 (violet) to 1 (red)."""


def probability_cmap() -> Any:
    """The console's probability colours as a matplotlib colormap (for figures)."""
    from matplotlib.colors import ListedColormap

    return ListedColormap(LUT / 255.0, name="delineate-probability")


def probability_rgb(p: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """Colours (N, 3) for probabilities (N,) in [0, 1] (clipped; NaN becomes grey)."""
    values = np.asarray(p, dtype=np.float64).reshape(-1)
    index = np.clip(np.nan_to_num(values, nan=0.5) * 255, 0, 255).round().astype(int)
    out = LUT[index].copy()
    out[~np.isfinite(values)] = UNCLASSIFIED_RGB
    return out
