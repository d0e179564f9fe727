"""The compiled observation kernel is minigrid's ``gen_obs`` image, bit for bit.

Random play on a batch holding every environment (each task twice, so several
grids of two sizes share one call), all actions including pickup, drop and toggle
(doors open and close, boxes give up their content, Task 3's ball moves), and every
image compared with minigrid's own ``gen_obs()`` after every step.
"""

from __future__ import annotations

import numpy as np
import pytest

from kix_cli.envs.catalog import ENVS, make_env
from kix_cli.envs.compiled_view import CompiledViews
from kix_cli.envs.fast_view import FastObservationWrapper


def _compare(ticks: int, seed: int) -> int:
    envs = [FastObservationWrapper(make_env(spec.name)) for spec in ENVS for _ in range(2)]
    episode = seed
    for env in envs:
        env.reset(seed=episode)
        episode += 1
    views = CompiledViews(envs)
    rng = np.random.default_rng(seed)
    checked = 0
    for tick in range(ticks):
        images = views.images()
        for n, env in enumerate(envs):
            expected = env.unwrapped.gen_obs()["image"]
            assert np.array_equal(images[n], expected), (ENVS[n // 2].name, tick)
            checked += 1
        for env in envs:
            _, _, terminated, truncated, _ = env.step(int(rng.integers(0, 7)))
            if terminated or truncated:
                env.reset(seed=episode)
                episode += 1
    return checked


def test_compiled_images_are_minigrids() -> None:
    assert _compare(400, seed=0) == 400 * 2 * len(ENVS)  # 4,000 images


@pytest.mark.slow
def test_compiled_images_are_minigrids_long() -> None:
    for seed in (1, 2, 3):
        assert _compare(5000, seed=seed) > 0
