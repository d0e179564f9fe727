"""What the agent's own map says it can reach: the test behind failing fast and the
reachability mask (``fail_fast``, ``mask_unreachable``; beyond the paper).

A target is within reach when it is the agent itself (the explore option), is
carried, is in front, or has a free cell beside it that the agent's dead-reckoned map
(:class:`~kix_cli.knowledge.egomap.EgoMap`) knows a way to. Fail-fast ends an
interaction on a target out of reach after one no-op step; the mask does not offer
such targets at all. Both read the map only, never the hidden grid.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from kix_cli.knowledge.egomap import EgoMap


def within_reach(ego: EgoMap, instance: Any, node: int) -> bool:
    """Node ``node`` of instance graph ``instance`` is the agent, carried, in front, or
    beside a free cell the map knows a way to."""
    return bool(reachable_mask(ego, instance, [node])[0])


def reachable_mask(ego: EgoMap, instance: Any, candidates: Sequence[int]) -> np.ndarray:
    """(K,) bool over the candidate nodes: :func:`within_reach` for each, in one
    compiled pass over the map (:meth:`EgoMap.within_reach`)."""
    carried = instance.carried if instance.carried is not None else -1
    return ego.within_reach(instance.positions, np.asarray(candidates), carried)


__all__ = ["reachable_mask", "within_reach"]
