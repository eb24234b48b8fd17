"""What the console and the CLI show while a classifier trains on the simulator."""

from __future__ import annotations

from collections.abc import Callable
from typing import TextIO

TRAINING_LABEL = (
    "training a classifier on the simulated scene's materials (first start; cached for next time)"
)


def training_progress(stream: TextIO) -> Callable[[int, int], None]:
    """A ``progress(done, total)`` for ``train_scene_model`` that shows the training
    probes on ``stream``: one line rewritten in place (``\\r``) on a terminal, else a
    line at the start, at every further tenth of the probes and at the end."""
    tty = stream.isatty()
    shown = [-1]  # the last tenth printed (not on a terminal)

    def report(done: int, total: int) -> None:
        line = f"{TRAINING_LABEL}: {done}/{total} probes"
        if tty:
            stream.write(f"\r{line}" + ("\n" if done >= total else ""))
        else:
            tenth = done * 10 // max(total, 1)
            if tenth <= shown[0] and done < total:
                return
            shown[0] = 10 if done >= total else tenth
            stream.write(line + "\n")
        stream.flush()

    return report
