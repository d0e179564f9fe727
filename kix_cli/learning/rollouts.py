"""Where a learner's experience comes from: one protocol, two kinds of collector.

A learner (:class:`~kix_cli.learning.flat.FlatPPO` for BASE and skill pretraining,
:class:`~kix_cli.learning.kix.KixTrainer` for the meta stage) owns its update and its
statistics; a :class:`Rollouts` hands it each batch as a list of *shares*. A share is
what one collector's ``collect_share()`` returns for its slice of the environments
(plain arrays and records, so it can cross a process boundary): the learner merges
them in order, its own first, and does not know which collector produced them.

* :class:`LocalRollouts`: this process collects every environment (the default).
* :class:`~kix_cli.learning.ray_rollouts.RayRollouts`: this process collects its
  share while Ray actors collect the others (``--rollout-workers N``; synchronous PPO).
* :class:`~kix_cli.learning.ray_rollouts.OverlappedRayRollouts`: Ray actors collect
  the next batch while the learner updates on the last (``--overlap-rollouts``; one
  update of policy lag).

The shares are cut by :func:`split_evenly`, the same way for every collector, so a
share's seeds do not depend on where it is collected. A run collects in this process
alone unless :func:`ray_collectors` names the option that asks for actors.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

Share = Any
"""One collector's batch share: what its ``collect_share()`` returns."""


class CollectorError(RuntimeError):
    """A collector failed or died for good; the message is one line saying why."""


class Rollouts(Protocol):
    """A source of experience: every share of one batch, per call."""

    def collect(self) -> list[Share]:
        """The next batch's shares, this process's own (if any) first."""
        ...

    def close(self) -> None:
        """Stop whatever collects elsewhere (a no-op in-process)."""
        ...


class LocalRollouts:
    """Every environment collected in this process, by ``collect_share``."""

    def __init__(self, collect_share: Callable[[], Share]) -> None:
        self._collect_share = collect_share

    def collect(self) -> list[Share]:
        return [self._collect_share()]

    def close(self) -> None:
        pass


def split_evenly(items: list[Any], parts: int) -> list[list[Any]]:
    """``items`` in ``parts`` contiguous slices whose sizes differ by at most one."""
    if parts < 1:
        raise ValueError("parts must be at least 1")
    size, extra = divmod(len(items), parts)
    slices, start = [], 0
    for part in range(parts):
        end = start + size + (1 if part < extra else 0)
        slices.append(items[start:end])
        start = end
    return slices


def usable_workers(requested: int, envs: int) -> int:
    """Collectors that make sense: at most one per environment."""
    return max(1, min(int(requested), envs))


def ray_collectors(config: Any) -> str | None:
    """The option that makes a run (a :class:`~kix_cli.learning.config.TrainConfig`)
    collect in Ray actors, as it is typed (for messages), or ``None`` when the run
    collects in this process alone: overlapped rollouts always use actors, and more
    than one usable collector does."""
    if config.overlap_rollouts:
        return "--overlap-rollouts"
    if usable_workers(config.rollout_workers, config.envs) > 1:
        return f"--rollout-workers {config.rollout_workers}"
    return None


__all__ = [
    "CollectorError",
    "LocalRollouts",
    "Rollouts",
    "Share",
    "ray_collectors",
    "split_evenly",
    "usable_workers",
]
