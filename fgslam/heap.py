"""The garbage collector in a long-running estimator: the start-up heap frozen out of the full collections.

A full (generation-2) collection walks every object the collector tracks with the GIL held, so it stalls every
thread of the process; after the imports (gtsam, OpenCV, scipy, the CLI) most of those objects are start-up state
that never becomes garbage. :func:`freeze_startup_heap` moves it to the collector's permanent generation, which
collections skip; what the run creates is collected as before. Figures: decision log, "... the start-up heap out
of the GC"."""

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
