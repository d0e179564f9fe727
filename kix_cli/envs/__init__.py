"""Environments: the ObstructedMaze tasks, their gymnasium IDs and the privileged planner."""

from kix_cli.envs.catalog import ENVS, EnvSpec, UnknownEnvError, make_env, resolve_env, task_spec

__all__ = ["ENVS", "EnvSpec", "UnknownEnvError", "make_env", "resolve_env", "task_spec"]
