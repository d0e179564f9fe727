"""An episode's Exp(1) draws, made a block at a time.

Sampling as ``torch.multinomial`` does is ``argmax(p / q)`` with ``q`` drawn by
``exponential_`` (see :func:`~kix_cli.interaction.recommender.exponential_noise`).
An evaluation gives every episode its own generator, so each tick asks each
environment's generator for a handful of draws: a skill's seven actions, a
decision's candidates and interactions. Each ``exponential_`` call costs about 3 µs
whatever its size, against some 50 ns a draw in a block of a few hundred.

``exponential_`` calls in a row on one generator give the numbers one call of their
total size gives (``tests/test_interaction.py``). So :class:`ExponentialStream`
draws a block ahead and hands out its numbers in order: each caller gets exactly
the numbers its own call would have drawn. Whatever else draws from the generator
(another dtype, ``torch.randint``) takes it through :meth:`ExponentialStream.synced`,
which puts it back where the calls one by one would have left it: at the block's
start, then past the draws already handed out.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

#: Draws made at once: most of an episode's decisions and skill steps between two
#: calls, and few thrown away when the episode ends (about 12 µs for 256).
BLOCK = 256


class ExponentialStream:
    """``generator``'s float32 Exp(1) draws, in the order ``exponential_`` makes them."""

    def __init__(self, generator: torch.Generator | None = None, block: int = BLOCK) -> None:
        self.generator = generator if generator is not None else torch.Generator()
        self.block = int(block)
        self._buffer: np.ndarray | None = None
        self._used = 0
        # the generator's state just before the buffer was drawn (for synced)
        self._start: torch.Tensor | None = None

    def manual_seed(self, seed: int) -> ExponentialStream:
        """Reseed the generator; the draws made ahead are dropped."""
        self._buffer = None
        self.generator.manual_seed(seed)
        return self

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` draws: ``torch.empty(n).exponential_(1, generator=...)``'s
        numbers, as a read-only float32 array."""
        buffer, used = self._buffer, self._used
        if buffer is not None and used + n <= len(buffer):
            self._used = used + n
            return buffer[used : used + n]
        # What is left of this block, then the start of the next: the generator stands
        # just past this block, where the next call one by one would start.
        head = buffer[used:] if buffer is not None else buffer
        rest = n - (0 if head is None else len(head))
        self._start = self.generator.get_state()
        block = torch.empty(max(self.block, rest)).exponential_(1, generator=self.generator)
        self._buffer = block.numpy()
        self._buffer.flags.writeable = False
        self._used = rest
        tail = self._buffer[:rest]
        if head is None or not len(head):
            return tail
        joined = np.concatenate([head, tail])
        joined.flags.writeable = False
        return joined

    def synced(self) -> torch.Generator:
        """The generator, at the state the draws handed out so far would have left it
        in (the rest of the block is dropped): for any other kind of draw."""
        if self._buffer is not None:
            assert self._start is not None
            self.generator.set_state(self._start)
            if self._used:
                torch.empty(self._used).exponential_(1, generator=self.generator)
            self._buffer = None
        return self.generator


def exponential(n: int, source: torch.Generator | ExponentialStream) -> np.ndarray:
    """``n`` float32 Exp(1) draws from a torch generator, or from a stream of one."""
    if isinstance(source, ExponentialStream):
        return source.take(n)
    return torch.empty(n).exponential_(1, generator=source).numpy()


def exponential_rows(n: int, sources: Sequence[torch.Generator | ExponentialStream]) -> np.ndarray:
    """(len(sources), n) float32: row ``r`` is ``exponential(n, sources[r])``, the rows
    drawn in order into one array (a stream's ``take`` called directly), without the
    list and the stack of one array per row (a skill step's sampling, a row per
    environment)."""
    out = np.empty((len(sources), n), dtype=np.float32)
    for row, source in enumerate(sources):
        out[row] = source.take(n) if type(source) is ExponentialStream else exponential(n, source)
    return out


def exponential_each(
    counts: Sequence[int], sources: Sequence[torch.Generator | ExponentialStream]
) -> list[np.ndarray]:
    """``[exponential(n, source) for n, source in zip(counts, sources)]``, a stream's
    ``take`` called directly (a decision each)."""
    return [
        source.take(n) if type(source) is ExponentialStream else exponential(n, source)
        for n, source in zip(counts, sources)
    ]


def generator_of(source: torch.Generator | ExponentialStream) -> torch.Generator:
    """A torch generator to draw from directly, synced if it is a stream's."""
    return source.synced() if isinstance(source, ExponentialStream) else source


__all__ = [
    "BLOCK",
    "ExponentialStream",
    "exponential",
    "exponential_each",
    "exponential_rows",
    "generator_of",
]
