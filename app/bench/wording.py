"""Words the operator reads: counts with the right plural."""

from __future__ import annotations

IRREGULAR = {"vertex": "vertices"}


def counted(n: int, noun: str) -> str:
    """``n`` and ``noun`` in the right number: ``1 probe``, ``2 probes``, ``1 vertex``,
    ``3 vertices`` (thousands separated: ``1,200 probes``)."""
    word = noun if n == 1 else IRREGULAR.get(noun, noun + "s")
    return f"{n:,} {word}"


ALARM_WORDS = {
    "estop": "E-stop",
    "host_estop": "E-stop",
    "estop_pin": "the E-stop button on the bench",
    "force_limit": "force limit",
    "hard_limit": "limit switch",
    "soft_limit": "soft limit (a move outside the travel)",
    "heartbeat": "lost heartbeat (the PC stopped talking to the bench)",
}
"""Each latched alarm's code as the status says it."""


def alarm_words(code: str) -> str:
    """A latched alarm's ``code`` in plain words (an unknown code as it is)."""
    return ALARM_WORDS.get(code, code.replace("_", " "))
