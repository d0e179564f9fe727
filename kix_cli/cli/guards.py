"""Checks that run before a command writes anything: each failure is one line.

Commands call these up front, so bad input is refused before minutes of work and
before any file appears: a seed out of range, an environment that is not MiniGrid, an
output folder that cannot be written (:func:`kix_cli.runlock.check_output`),
``--resume`` flags that contradict the checkpoint. The rules of starting a training
run itself are :func:`kix_cli.training.start.start_run`'s.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from kix_cli.cli.errors import fail
from kix_cli.learning.flags import OPTION_SETTINGS
from kix_cli.learning.ranges import MAX_SEED

# Every command's output checks are kix_cli.runlock's, re-exported here.
from kix_cli.runlock import check_folder as check_folder
from kix_cli.runlock import check_output as check_output

if TYPE_CHECKING:
    from kix_registry.manager import SkillRegistry


def check_seed(seed: int, flag: str = "--seed") -> None:
    """Seeds must fit numpy's 32-bit generators."""
    if not 0 <= seed <= MAX_SEED:
        raise fail(f"{flag} must be between 0 and {MAX_SEED}, got {seed}", usage=True)


def check_minigrid(env_id: str, flag: str = "--env") -> Any:
    """The environment ``env_id`` made, refused in one line (exit 2) unless it is a
    MiniGrid one (:func:`kix_cli.envs.catalog.make_minigrid`)."""
    from kix_cli.envs.catalog import make_minigrid

    return make_minigrid(env_id, flag)


# Options that may change when resuming; every other option given on the command line
# must agree with the checkpoint's config.
RESUME_MAY_CHANGE = frozenset(
    {"frames", "pretrain_frames", "out", "resume", "save_every", "threads", "as_json"}
)
# Option name -> config field, where they differ (--skill-eval-episodes sets
# pretrain_eval_episodes): the everyday settings' table says.
CONFIG_FIELDS = OPTION_SETTINGS


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def resume_conflicts(
    given: Mapping[str, Any], config: Mapping[str, Any], resolve: Mapping[str, Any] | None = None
) -> list[str]:
    """``--flag X (checkpoint: Y)`` for each option given that contradicts the config.

    ``given`` holds the options typed on the command line; ``resolve`` maps an option
    to a function turning its value into the config's form (``--env 1dlhb`` into the
    gym ID). Options the config does not know (``--skills-from``) are not compared.
    """
    resolve = resolve or {}
    conflicts = []
    for name, value in given.items():
        field = CONFIG_FIELDS.get(name, name)
        if name in RESUME_MAY_CHANGE or field not in config or value is None:
            continue
        wanted = resolve[name](value) if name in resolve else value
        if wanted != config[field]:
            conflicts.append(f"{_flag(name)} {value} (checkpoint: {config[field]})")
    return conflicts


def given_on_command_line(context: Any) -> dict[str, Any]:
    """The options of the running command (its ``typer.Context``) that the user typed."""
    return {
        name: value
        for name, value in context.params.items()
        if getattr(context.get_parameter_source(name), "name", None) == "COMMANDLINE"
    }


def load_registry(console: Any | None = None) -> SkillRegistry:
    """Discover the skill plugins, warn about each broken one, and turn a conflict
    between plugins into one line."""
    from kix_registry.manager import PluginError, discover

    try:
        registry = discover()
    except PluginError as error:
        raise fail(str(error)) from None
    if console is not None:
        for problem in registry.problems:
            console.print(
                f"[yellow]warning:[/] skipped {problem}",
                markup=True,
                highlight=False,
                soft_wrap=True,
            )
    return registry
