"""Where a learner's experience comes from: one protocol, three collectors.

A learner (:class:`~kix_cli.learning.flat.FlatPPO` for BASE and skill pretraining,
:class:`~kix_cli.learning.kix.KixTrainer` for the meta stage) owns its update and its
statistics; a :class:`Rollouts` hands it each batch as a list of *shares*. A share is
what one collector's ``collect_share()`` returns for its slice of the environments
(plain arrays and records, so it can cross a process boundary): the learner merges
them in order, its own first, and does not know which collector produced them.

* :class:`LocalRollouts`: this process collects every environment (the default).
* :class:`ForkedRollouts`: this process collects its share while forked processes
  collect theirs (``--rollout-workers N``; synchronous PPO).
* :class:`OverlappedRollouts`: one forked process collects the next batch while the
  learner updates on the last (``--overlap-rollouts``; one update of policy lag).

A distributed collector (Ray actors, say) implements the same two methods.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import torch

from kix_cli.learning.workers import CollectorProcess, share

Share = Any
"""One collector's batch share: what its ``collect_share()`` returns."""


class Rollouts(Protocol):
    """A source of experience: every share of one batch, per call."""

    def collect(self) -> list[Share]:
        """The next batch's shares, this process's own (if any) first."""
        ...

    def close(self) -> None:
        """Stop whatever processes collect (a no-op in-process)."""
        ...


class LocalRollouts:
    """Every environment collected in this process, by ``collect_share``."""

    def __init__(self, collect_share: Callable[[], Share]) -> None:
        self._collect_share = collect_share

    def collect(self) -> list[Share]:
        return [self._collect_share()]

    def close(self) -> None:
        pass


class ForkedRollouts:
    """This process's share and forked processes' shares, collected at the same time.

    The networks must already be in shared memory (:func:`~kix_cli.learning.workers.share`)
    so the children act with the learner's current weights; updates run only while they
    wait, so nobody reads weights being written."""

    def __init__(
        self, collect_share: Callable[[], Share], others: list[Callable[[], Share]]
    ) -> None:
        self._collect_share = collect_share
        self._collectors = [CollectorProcess(collect) for collect in others]

    def collect(self) -> list[Share]:
        for collector in self._collectors:
            collector.start()
        shares = [self._collect_share()]
        shares.extend(collector.result() for collector in self._collectors)
        return shares

    def close(self) -> None:
        for collector in self._collectors:
            collector.close()
        self._collectors = []


class OverlappedRollouts:
    """A rollout process that collects the next batch while the learner updates.

    ``pairs`` are (learner's module, acting copy) pairs; the copies are what the
    process's ``collect_share`` acts with. :meth:`collect` returns the batch collected
    since the last call (the first call collects one first) and starts the next one
    with the learner's weights as they are now.
    """

    def __init__(
        self, pairs: list[tuple[torch.nn.Module, torch.nn.Module]], collect: Callable[[], Share]
    ) -> None:
        self.pairs = pairs
        share([acting for _, acting in pairs])
        self._sync()
        self.process = CollectorProcess(collect)

    def _sync(self) -> None:
        with torch.no_grad():
            for module, acting in self.pairs:
                for target, source in zip(
                    acting.state_dict().values(), module.state_dict().values()
                ):
                    target.copy_(source)

    def collect(self) -> list[Share]:
        if not self.process.pending:
            self.process.start()
        result = self.process.result()
        self._sync()  # the process is idle: safe to write its weights
        self.process.start()
        return [result]

    def close(self) -> None:
        self.process.close()


__all__ = ["ForkedRollouts", "LocalRollouts", "OverlappedRollouts", "Rollouts", "Share"]
