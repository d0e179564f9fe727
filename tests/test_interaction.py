"""The interaction level's sampling: batched noise draws reproduce torch.multinomial."""

from __future__ import annotations

import numpy as np
import pytest
import torch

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
