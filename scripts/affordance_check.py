"""Check the agent's own map against the hidden grid, on a checkpoint's decisions.

Usage: .venv/bin/python scripts/affordance_check.py CKPT [EPISODES]

For every recommendation whose preconditions hold and whose target is neither carried
nor in front, compares the fail-fast judgement read off the agent's dead-reckoned map
("some free cell beside the target is known to be reachable") with the truth from
the full grid (privileged: this script is a diagnosis, the agent never sees it).
Prints the counts of (map says, grid says) pairs over validation episodes (seeds
2,000,000 onwards): off-diagonal counts would be the map's mistakes, and the
(False, False) count is how many decisions went to targets that cannot be reached.
"""

from __future__ import annotations

import sys
from collections import Counter, deque
from typing import Any

import torch

from kix_cli.agent import KixAgent

VALIDATION_SEED = 2_000_000
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


def truly_approachable(base: Any, tx: int, ty: int) -> bool:
    """A free cell beside (tx, ty) is reachable from the agent in the real grid."""
    grid = base.grid
    start = (int(base.agent_pos[0]), int(base.agent_pos[1]))
    goals = {(tx + dx, ty + dy) for dx, dy in _NEIGHBOURS}
    if start in goals:
        return True
    seen, queue = {start}, deque([start])
    while queue:
        x, y = queue.popleft()
        for dx, dy in _NEIGHBOURS:
            cell = (x + dx, y + dy)
            if cell in seen or not (0 <= cell[0] < grid.width and 0 <= cell[1] < grid.height):
                continue
            obj = grid.get(*cell)
            if obj is not None and not obj.can_overlap():
                continue
            if cell in goals:
                return True
            seen.add(cell)
            queue.append(cell)
    return False


def main(argv: list[str]) -> None:
    if not argv:
        sys.exit(__doc__.strip().splitlines()[2])
    path, episodes = argv[0], int(argv[1]) if len(argv) > 1 else 8
    torch.set_num_threads(1)
    agent = KixAgent.from_checkpoint(path, fail_fast=True)
    seeds = iter(range(VALIDATION_SEED, VALIDATION_SEED + episodes))
    envs = agent.task_envs(16)
    runner = agent.runner(envs, VALIDATION_SEED, episode_seeds=seeds)
    tally: Counter = Counter()
    judge = runner._feasible

    def checked(i: int, instance: Any, decision: Any) -> bool:
        verdict = judge(i, instance, decision)
        node = decision.target_node
        front = tuple(int(v) for v in instance.positions[node]) == (0, 1)
        holds = runner.recommender.preconditions_hold(instance, node, decision.interaction)
        target = envs[i].object_of(decision.target_id)
        placed = target is not None and target.cur_pos is not None
        if node != instance.carried and not front and holds and placed:
            x, y = (int(v) for v in target.cur_pos)
            tally[(verdict, truly_approachable(envs[i].unwrapped, x, y))] += 1
        return verdict

    runner._feasible = checked  # type: ignore[method-assign]
    done = 0
    while done < episodes:
        done += len(runner.tick().episodes)
    print("(map says approachable, grid says approachable): decisions")
    for key, count in sorted(tally.items()):
        print(f"  {key}: {count}")


if __name__ == "__main__":
    main(sys.argv[1:])
