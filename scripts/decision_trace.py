"""Trace a KIX checkpoint's meta decisions on fixed-seed episodes.

Usage: .venv/bin/python scripts/decision_trace.py CKPT [N] [--env E] [--seed S] [--failures]

Prints, for every episode (or only the failed ones with --failures), its
recommendations in order as ``interaction:object+`` (succeeded) or ``-`` (failed),
then, over successful and failed episodes apart, how many decisions were taken with
a door in view, the counts of each (interaction, outcome, door in view or not), and
for the interactions whose preconditions relate objects (open-with-key, open,
pickup) what the agent saw when it chose them: the door's state and what it carried
(a key of the door's colour, another key, something else, nothing), so a failure
reads as a wrong choice (no key of the colour) or a skill that failed where the
choice was right.
Seeds are eval's, 1,000,000 onwards, unless ``--seed`` gives the first (use the
validation seeds, 2,000,000 onwards, to diagnose without tuning on evaluation).
"""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
import torch

from kix_cli.agent import KixAgent
from kix_cli.envs.catalog import resolve_env
from kix_cli.knowledge.graphs import CARRYING, COLORS, NODE_TYPES, STATES, TypeGraph

SEED = 1_000_000
_TYPES, _COLORS = len(NODE_TYPES), len(COLORS)


def seen_at_decision(interaction: str, graph: TypeGraph, target: int) -> str | None:
    """What the type graph showed of the chosen interaction's preconditions: the
    door's state and what the agent carried against the door's colour (or, for a
    pickup, whether its hands were full); None for the other interactions."""
    x = graph.x
    carried = [
        int(dst)
        for (src, dst), attr in zip(graph.edge_index.T, graph.edge_attr)
        if src == 0 and attr[CARRYING]
    ]
    held = "nothing"
    if carried:
        node = carried[0]
        kind = NODE_TYPES[int(np.argmax(x[node, :_TYPES]))]
        held = kind
        if kind == "key" and x[target, :_TYPES].argmax() == NODE_TYPES.index("door"):
            same = np.array_equal(
                x[node, _TYPES : _TYPES + _COLORS], x[target, _TYPES : _TYPES + _COLORS]
            )
            held = "a key of its colour" if same else "a key of another colour"
    if interaction == "pickup":
        return "hands full" if carried else "hands empty"
    if interaction in ("open", "open-with-key"):
        state = STATES[int(np.argmax(x[target, _TYPES + _COLORS :]))]
        return f"{state} door, carrying {held}"
    return None


def main(argv: list[str]) -> None:
    failures_only = "--failures" in argv
    argv = [a for a in argv if a != "--failures"]
    global SEED
    if "--seed" in argv:  # validation seeds (2,000,000 onwards) for diagnosis
        at = argv.index("--seed")
        SEED = int(argv[at + 1])
        del argv[at : at + 2]
    env = None
    if "--env" in argv:
        at = argv.index("--env")
        env = resolve_env(argv[at + 1])
        del argv[at : at + 2]
    if not argv:
        sys.exit(__doc__.strip().splitlines()[2])
    path, episodes = argv[0], int(argv[1]) if len(argv) > 1 else 50
    torch.set_num_threads(1)
    agent = KixAgent.from_checkpoint(path, env)
    seeds = iter(range(SEED, SEED + episodes))
    runner = agent.runner(agent.task_envs(16), SEED, episode_seeds=seeds)
    counts: dict[bool, Counter] = {True: Counter(), False: Counter()}
    why: dict[bool, Counter] = {True: Counter(), False: Counter()}
    played: dict[int, list[tuple[str, str, bool, bool]]] = {}
    done = 0
    while done < episodes:
        out = runner.tick()
        for i, t in out.transitions:
            x = t.decision.type_graph.x[:, : len(NODE_TYPES)]
            kinds = [NODE_TYPES[int(k)] for k in np.argmax(x, axis=1)]
            played.setdefault(i, []).append(
                (
                    t.interaction,
                    kinds[t.decision.target_node],
                    t.success,
                    "door" in kinds,
                    seen_at_decision(t.interaction, t.decision.type_graph, t.decision.target_node),
                )
            )
        for episode in out.episodes:
            steps = played.pop(episode.env, [])
            if episode.seed is None or episode.seed >= SEED + episodes:
                continue
            done += 1
            if not (failures_only and episode.success):
                trace = " ".join(f"{a}:{o}{'+' if ok else '-'}" for a, o, ok, *_ in steps)
                verdict = "success" if episode.success else "failure"
                print(f"{episode.seed} {verdict} {episode.length} steps: {trace}")
            tally = counts[episode.success]
            for interaction, _, ok, door, seen in steps:
                tally["decisions"] += 1
                tally["door in view"] += door
                tally[
                    f"{interaction}{'+' if ok else '-'} door {'in' if door else 'out of'} view"
                ] += 1
                if seen is not None:
                    why[episode.success][f"{interaction}{'+' if ok else '-'} ({seen})"] += 1
    for success, tally in counts.items():
        if tally["decisions"]:
            share = tally["door in view"] / tally["decisions"]
            print(
                f"\n{'successful' if success else 'failed'} episodes: "
                f"{tally['decisions']} decisions, door in view at {share:.0%}"
            )
            for key, value in tally.most_common():
                if key not in ("decisions", "door in view"):
                    print(f"  {key}: {value}")
            print("  what the agent saw when it chose (door state, what it carried):")
            for key, value in sorted(why[success].items()):
                print(f"    {key}: {value}")


if __name__ == "__main__":
    main(sys.argv[1:])
