"""The interpreter's heap of a long-running console process."""

from __future__ import annotations

import gc


def freeze_startup_objects() -> None:
    """Keep what start-up made (modules, functions, the scene, the classifier: about
    200 000 objects) out of the cyclic garbage collector's later passes.

    A full pass over them takes 90–140 ms, long enough to drop a 15 Hz frame for every
    browser every few seconds; frozen, a pass looks only at what was made since. Call it
    once, when start-up is done: what is garbage now is collected first, and what is
    frozen stays for the life of the process (as it would anyway).
    """
    gc.collect()
    gc.freeze()
