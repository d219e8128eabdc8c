"""The garbage collector in a long-running estimator: the start-up heap frozen out of the full collections.

A full (generation-2) collection walks every object the collector tracks and holds the GIL meanwhile. After its
imports (gtsam, OpenCV, scipy, the CLI) an online run tracks about 110 000 objects, and a full collection of them
took 90-105 ms on the 2-core VM, 3-4 times in the 73 s TU Delft flight: each one a stall of every thread of the
process. :func:`freeze_startup_heap` moves what exists at start-up to the collector's permanent generation, which
collections skip; what the run creates is collected as before (decision log: "... the start-up heap out of the GC").
"""

from __future__ import annotations

import gc


def freeze_startup_heap() -> int:
    """Collect once, then freeze every object left (start-up state: modules, classes, bindings); their count."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def unfreeze_heap() -> None:
    """Undo :func:`freeze_startup_heap` (the frozen objects go back to the oldest generation)."""
    gc.unfreeze()
