"""Python's cyclic garbage collector, run less often in kix's hot loops.

CPython collects its youngest generation every 700 net allocations of container
objects. An evaluation tick allocates thousands (observation dicts, step tuples,
decisions), and every tenth young collection is followed by an older one, and every
tenth of those by a full one over the whole heap. In a 40-s evaluation of the bundled
KIX-R on Task 0 that came to 8.4 of 77 CPU seconds (3,719 young, 339 middle and 16
full collections, each full one 0.1-0.7 s); with the young threshold at 50,000 it was
2.5 s. Collection only frees cyclic garbage, so no result depends on when it runs,
and at this threshold the garbage waiting for it stays small (the young generation
holds at most 50,000 objects).
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

#: Net container allocations between two young collections (CPython's default: 700).
YOUNG_THRESHOLD = 50_000


@contextmanager
def fewer_collections() -> Iterator[None]:
    """Collect the young generation every :data:`YOUNG_THRESHOLD` allocations while
    the block runs (the older generations' ratios unchanged), then restore the
    thresholds as they were."""
    before = gc.get_threshold()
    gc.set_threshold(YOUNG_THRESHOLD, *before[1:])
    try:
        yield
    finally:
        gc.set_threshold(*before)
