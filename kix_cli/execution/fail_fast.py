"""When an interaction ends at once, after one no-op step, instead of running its
reach and skill budget (``fail_fast``, ``fail_fast_preconditions``,
``feasibility_fail_fast``; beyond the paper).

Two verdicts, each on what the agent has, never on the hidden grid:
- **it cannot succeed, visibly** (``fail_fast``): its target is out of reach on the
  agent's own map (:mod:`~kix_cli.execution.reachability`), or, with
  ``fail_fast_preconditions``, the skill's declared preconditions visibly fail (a
  rule written for the skill: the declared preset's, not the learned one's);
- **it is judged hopeless** (``feasibility_fail_fast``): the meta-policy's learned
  feasibility head rates it below the threshold. One such attempt in
  :data:`TRY_HOPELESS` runs anyway, so the head keeps learning from real outcomes.

The runner asks :class:`FailFast` and carries the verdict out; a new way of failing
fast lands here, not in the runner.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kix_cli.execution.reachability import within_reach
from kix_cli.interaction.recommender import Decision, Recommender
from kix_cli.knowledge.egomap import EgoMap

# The share of attempts the feasibility head rates hopeless that run anyway.
TRY_HOPELESS = 0.2


@dataclass(frozen=True)
class FailFast:
    """The fail-fast settings of one runner, and the two verdicts."""

    visible: bool = False
    """``fail_fast``: end interactions that visibly cannot succeed."""
    preconditions: bool = True
    """``fail_fast_preconditions``: with ``visible``, the skills' declared
    preconditions count as well as the map's reachability."""
    below: float = 0.0
    """``feasibility_fail_fast``: the learned chance of success under which an
    interaction is judged hopeless (0: never)."""

    def cannot_succeed(
        self, recommender: Recommender, ego: EgoMap | None, instance: Any, decision: Decision
    ) -> bool:
        """With ``visible``: the decision's target is out of reach on the agent's map
        ``ego`` (None: no map, so in reach), or (``preconditions``) its declared
        preconditions fail in ``instance``, the graph of what the agent sees."""
        if not self.visible:
            return False
        node = decision.target_node
        if self.preconditions and not recommender.preconditions_hold(
            instance, node, decision.interaction
        ):
            return True
        return ego is not None and not within_reach(ego, instance, node)

    def judged_hopeless(self, decision: Decision, rng: np.random.Generator) -> bool:
        """The feasibility head rates the decision below ``below``, and this attempt
        is not one of the :data:`TRY_HOPELESS` that run anyway (one draw of ``rng``,
        only when the head rates it below)."""
        if not decision.feasibility < self.below:  # nan: no head
            return False
        return bool(rng.random() >= TRY_HOPELESS)


__all__ = ["TRY_HOPELESS", "FailFast"]
