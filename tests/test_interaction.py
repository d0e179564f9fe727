"""The interaction level's sampling: batched noise draws reproduce torch.multinomial."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kix_cli.interaction.draws import (
    ExponentialStream,
    exponential_each,
    exponential_rows,
    generator_of,
)
from kix_cli.interaction.recommender import exponential_noise


def _probabilities(rng: np.random.Generator, size: int) -> torch.Tensor:
    p = torch.from_numpy(rng.random(size).astype(np.float32))
    p[torch.from_numpy(rng.random(size) < 0.3)] = 0.0  # masked entries
    p[0] += 1e-3
    return p / p.sum()


def _generators(shared: bool, seed: int, count: int) -> torch.Generator | list[torch.Generator]:
    if shared:
        return torch.Generator().manual_seed(seed)
    return [torch.Generator().manual_seed(seed * 100 + d) for d in range(count)]


@pytest.mark.parametrize("shared", [True, False])
def test_exponential_noise_samples_as_multinomial_does(shared: bool) -> None:
    """Two draws per decision (object, then interaction), decision after decision, with
    torch.multinomial on one shared generator or one generator each: the batched noise
    must pick the same indices, or seeded runs would change."""
    rng = np.random.default_rng(0)
    for trial in range(50):
        sizes = [(int(k), 7) for k in rng.integers(1, 30, size=rng.integers(1, 17))]
        objects = [_probabilities(rng, k) for k, _ in sizes]
        interactions = [_probabilities(rng, p) for _, p in sizes]

        reference, gens = [], _generators(shared, trial, len(sizes))
        for d, (obj, inter) in enumerate(zip(objects, interactions)):
            g = gens if shared else gens[d]
            k = int(torch.multinomial(obj, 1, generator=g))
            p = int(torch.multinomial(inter, 1, generator=g))
            reference.append((k, p))
        noise = exponential_noise(sizes, _generators(shared, trial, len(sizes)))
        batched = [
            (int(np.argmax(obj.numpy() / qk)), int(np.argmax(inter.numpy() / qp)))
            for obj, inter, (qk, qp) in zip(objects, interactions, noise)
        ]
        assert batched == reference


def test_an_exponential_stream_hands_out_the_calls_numbers() -> None:
    """Blocks drawn ahead give each caller the numbers its own ``exponential_`` call
    would have drawn; a draw of another kind (``randint``, float64) through
    ``synced`` finds the generator where the calls one by one left it."""
    rng = np.random.default_rng(3)
    for trial in range(40):
        stream = ExponentialStream(
            torch.Generator().manual_seed(trial), block=int(rng.integers(1, 64))
        )
        plain = torch.Generator().manual_seed(trial)
        for _ in range(60):
            what = rng.random()
            if what < 0.8:
                n = int(rng.integers(0, 90))
                got = stream.take(n)
                assert got.dtype == np.float32 and not got.flags.writeable
                assert np.array_equal(got, torch.empty(n).exponential_(1, generator=plain).numpy())
            elif what < 0.9:
                assert int(torch.randint(50, (1,), generator=stream.synced())) == int(
                    torch.randint(50, (1,), generator=plain)
                )
            else:
                ours = torch.empty(5, dtype=torch.float64).exponential_(
                    1, generator=stream.synced()
                )
                theirs = torch.empty(5, dtype=torch.float64).exponential_(1, generator=plain)
                assert torch.equal(ours, theirs)
        assert torch.equal(generator_of(stream).get_state(), plain.get_state())
        stream.manual_seed(trial + 1000)
        plain.manual_seed(trial + 1000)
        assert np.array_equal(
            stream.take(7), torch.empty(7).exponential_(1, generator=plain).numpy()
        )


def test_rows_and_lists_of_draws_are_each_sources_own_draws() -> None:
    """``exponential_rows`` and ``exponential_each`` give every source the numbers
    its own ``exponential_`` call would have drawn, across block ends, for streams
    and plain generators mixed (a plugin's generator beside the runner's streams)."""
    rng = np.random.default_rng(5)
    ours: list[torch.Generator | ExponentialStream] = [
        ExponentialStream(torch.Generator().manual_seed(d), block=int(rng.integers(1, 40)))
        for d in range(6)
    ]
    ours[2] = torch.Generator().manual_seed(2)
    plain = [torch.Generator().manual_seed(d) for d in range(6)]
    for _ in range(50):
        rows = sorted(rng.choice(6, size=int(rng.integers(1, 7)), replace=False).tolist())
        n = int(rng.integers(1, 12))
        got = exponential_rows(n, [ours[r] for r in rows])
        assert got.shape == (len(rows), n) and got.dtype == np.float32
        for line, r in zip(got, rows):
            assert np.array_equal(line, torch.empty(n).exponential_(1, generator=plain[r]).numpy())
        counts = rng.integers(0, 30, size=len(rows)).tolist()
        for r, n, draws in zip(rows, counts, exponential_each(counts, [ours[r] for r in rows])):
            expected = torch.empty(n).exponential_(1, generator=plain[r]).numpy()
            assert np.array_equal(draws, expected)
    for mine, theirs in zip(ours, plain):
        assert torch.equal(generator_of(mine).get_state(), theirs.get_state())


def test_exponential_noise_from_streams_equals_the_generators() -> None:
    rng = np.random.default_rng(4)
    streams = [ExponentialStream(torch.Generator().manual_seed(d), block=32) for d in range(5)]
    plain = [torch.Generator().manual_seed(d) for d in range(5)]
    for _ in range(30):
        sizes = [(int(k), 7) for k in rng.integers(1, 30, size=5)]
        ours = exponential_noise(sizes, streams)
        theirs = exponential_noise(sizes, plain)
        for (a, b), (c, d) in zip(ours, theirs):
            assert np.array_equal(a, c) and np.array_equal(b, d)
