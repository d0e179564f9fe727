"""Compare the ``declared`` (once ``default``) and ``paper`` presets on skill pretraining
at equal frames.

Usage: .venv/bin/python benchmarks/presets.py [--skill reach] [--frames 200000]

Each preset pretrains the same skill (kix-r variant) from the same seed on the same
scenes for the same frames with 16 environments, then measures its success on 200
fresh scenes. Prints one line per preset.
"""

from __future__ import annotations

import argparse
import time

import torch

from kix_cli.envs.scenes import SkillSceneEnv
from kix_cli.learning.config import make_config
from kix_cli.learning.flat import FlatPPO
from kix_cli.training import evaluate_skill, seed_everything


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skill", default="reach")
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    from kix_registry.manager import discover

    torch.set_num_threads(1)
    skill = discover().get(args.skill).skill
    for name in ("declared", "paper"):
        config = make_config(name)
        seed_everything(args.seed)
        policy = skill.policy.build()
        envs = [SkillSceneEnv(skill, "kix-r") for _ in range(16)]
        trainer = FlatPPO(envs, policy, config.skill_ppo, config.exp_size, args.seed)
        start = time.monotonic()
        while trainer.frames < args.frames:
            trainer.train_iteration()
        wall = time.monotonic() - start
        rate = evaluate_skill(policy, skill, "kix-r", 200, args.seed)
        print(
            f"{name}: {args.skill} after {trainer.frames:,} frames: "
            f"{rate:.1%} success on 200 fresh scenes "
            f"(training window {trainer.stats.summary()['success_rate']:.1%}, {wall:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
