"""Gymnasium IDs for the kix tasks and the short names the CLI accepts.

Registration uses string entry points, so it imports neither minigrid nor the task
classes until an environment is actually made.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
from kix_registry.errors import UserError


class UnknownEnvError(UserError, ValueError):
    """An --env or --task value that names no environment."""

    exit_code = 2  # bad input


@dataclass(frozen=True)
class EnvSpec:
    name: str
    id: str
    task: int | None
    description: str
    entry_point: str
    max_episode_steps: int
    """The environment's own step limit (minigrid's ``max_steps``), also set on the
    gymnasium spec as SB3 and CleanRL read it."""

    def as_dict(self) -> dict[str, object]:
        data = asdict(self)
        del data["entry_point"]
        return data


ENVS: tuple[EnvSpec, ...] = (
    EnvSpec(
        "full",
        "KIX/ObstructedMaze-Full-Task0-v0",
        0,
        "Task 0 (training): MiniGrid-ObstructedMaze-Full-v1, blue ball in a corner room",
        "kix_cli.envs.tasks:ObstructedMazeTask0",
        3600,
    ),
    EnvSpec(
        "task1",
        "KIX/ObstructedMaze-Full-Task1-v0",
        1,
        "Task 1 (no context in training): the blue ball is hidden inside a box",
        "kix_cli.envs.tasks:HiddenGoalTask",
        3600,
    ),
    EnvSpec(
        "task2",
        "KIX/ObstructedMaze-Full-Task2-v0",
        2,
        "Task 2 (different context): central doors locked, their keys loose in the centre",
        "kix_cli.envs.tasks:LockedCenterTask",
        3600,
    ),
    EnvSpec(
        "task3",
        "KIX/ObstructedMaze-Full-Task3-v0",
        3,
        "Task 3 (dynamic change): the ball moves to a neighbouring room once, on first entry",
        "kix_cli.envs.tasks:MovingGoalTask",
        3600,
    ),
    EnvSpec(
        "1dlhb",
        "KIX/ObstructedMaze-1Dlhb-v0",
        None,
        "Transfer: MiniGrid-ObstructedMaze-1Dlhb-v0, two rooms, locked blocked door, key in box",
        "minigrid.envs:ObstructedMaze_1Dlhb",
        288,
    ),
)

_ALIASES = {"task0": "full", "transfer": "1dlhb"}


def register_envs() -> None:
    """Register every kix environment with gymnasium (idempotent)."""
    for spec in ENVS:
        if spec.id not in gym.registry:
            gym.register(
                id=spec.id, entry_point=spec.entry_point, max_episode_steps=spec.max_episode_steps
            )


def task_spec(task: int) -> EnvSpec:
    """The spec of task 0..3."""
    for spec in ENVS:
        if spec.task == task:
            return spec
    raise UnknownEnvError(f"task {task} does not exist; tasks are 0, 1, 2 and 3")


def resolve_env(name: str) -> str:
    """Map a CLI --env value (short name, kix ID or any gymnasium ID) to a gymnasium ID."""
    key = name.strip().lower()
    key = _ALIASES.get(key, key)
    for spec in ENVS:
        if key in (spec.name, spec.id.lower()):
            return spec.id
    if name not in gym.registry:
        import minigrid  # noqa: F401  (registers the MiniGrid-* IDs)
    if name in gym.registry:
        return name
    names = ", ".join(spec.name for spec in ENVS)
    raise UnknownEnvError(
        f"unknown environment {name!r}: use one of {names} or a registered gymnasium ID"
    )


def make_env(env: str | int, **kwargs: object) -> gym.Env:
    """Make an environment from a task number, short name or gymnasium ID."""
    import minigrid  # noqa: F401  (registers the MiniGrid-* IDs)

    env_id = task_spec(env).id if isinstance(env, int) else resolve_env(env)
    return gym.make(env_id, **kwargs)


def make_minigrid(env: str, flag: str = "--env") -> gym.Env:
    """:func:`make_env`, refused in one line (:class:`UnknownEnvError`, exit 2) unless
    the environment can be made and is a MiniGrid one: kix's agents, the planner and
    the renderer read MiniGrid's grid. Every command that plays episodes checks this
    before any work."""
    from minigrid.minigrid_env import MiniGridEnv

    try:
        made = make_env(env)
    except UserError:
        raise
    except Exception as error:  # gymnasium raises many kinds for an unusable ID
        raise UnknownEnvError(f"{flag} {env}: cannot be created ({error})") from None
    if not isinstance(made.unwrapped, MiniGridEnv):
        made.close()
        raise UnknownEnvError(
            f"{flag} {env} is not a MiniGrid environment; kix runs on MiniGrid tasks "
            "(see `kix envs`, or give a MiniGrid-* ID)"
        )
    return made


def short_name(env_id: str) -> str:
    """The short name of a gymnasium ID (the ID itself when it has none)."""
    return next((spec.name for spec in ENVS if spec.id == env_id), env_id)


def make_task_envs(env: str, count: int, reference_obs: bool = False) -> list[Any]:
    """``count`` environments of ``env`` with kix's observations (the view plus object
    identities): the fast path, or minigrid's own with ``reference_obs`` (slow)."""
    if reference_obs:
        from kix_cli.knowledge import ObjectViewWrapper as wrap
    else:
        from kix_cli.envs.fast_view import FastObservationWrapper as wrap
    return [wrap(make_env(env)) for _ in range(count)]
