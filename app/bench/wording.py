"""Words the operator reads: counts with the right plural."""

from __future__ import annotations

IRREGULAR = {"vertex": "vertices"}


def counted(n: int, noun: str) -> str:
    """``n`` and ``noun`` in the right number: ``1 probe``, ``2 probes``, ``1 vertex``,
    ``3 vertices`` (thousands separated: ``1,200 probes``)."""
    word = noun if n == 1 else IRREGULAR.get(noun, noun + "s")
    return f"{n:,} {word}"
