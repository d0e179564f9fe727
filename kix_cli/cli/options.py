"""What several commands share: options and the one ``--task`` parser.

Commands import this, never each other; nothing outside :mod:`kix_cli.cli` does.
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated, Any

import typer

from kix_cli.cli.errors import fail

TASKS = (0, 1, 2, 3)

# kix train and kix transfer
SaveEveryOption = Annotated[
    float, typer.Option("--save-every", min=1.0, help="Seconds between checkpoints.")
]
JsonSummaryOption = Annotated[bool, typer.Option("--json", help="Print a JSON summary on stdout.")]
ThreadsOption = Annotated[
    int,
    typer.Option("--threads", min=1, help="torch threads (kix bench compares 1 and 2)."),
]


def choices(*values: str) -> dict[str, Any]:
    """``typer.Option`` keywords for a text option with fixed choices: ``--help`` lists
    them and shell completion offers them, while a wrong value still gets the
    command's own one-line message (an Enum would turn it into a usage panel)."""

    def complete(incomplete: str) -> list[str]:
        return [value for value in values if value.startswith(incomplete)]

    return {"metavar": "|".join(values), "autocompletion": complete}


class Backend(str, Enum):
    """Where experience is collected and episodes are played."""

    local = "local"
    ray = "ray"


BackendOption = Annotated[
    Backend,
    typer.Option(
        "--backend",
        help="local (this machine) or ray (Ray: this machine's cores, or a cluster with "
        "--ray-address; needs the ray extra).",
    ),
]
RayAddressOption = Annotated[
    str | None,
    typer.Option(
        "--ray-address",
        metavar="ADDR",
        help="Join this Ray cluster (auto, or ray://host:port) instead of starting Ray "
        "locally (with --backend ray).",
    ),
]


def check_backend(backend: Backend, ray_address: str | None) -> None:
    """Refuse an address without Ray, and Ray without the package, before any work."""
    if ray_address is not None and backend is not Backend.ray:
        raise fail("--ray-address needs --backend ray", True)
    if backend is Backend.ray:
        from kix_cli.learning.ray_rollouts import check_reachable, require_ray

        require_ray()
        if ray_address is not None:  # one line now, not minutes of Ray's retries
            check_reachable(ray_address)


RolloutWorkersOption = Annotated[
    int | None,
    typer.Option(
        "--rollout-workers",
        min=1,
        help="Collectors, each with a share of the environments (default 1: this process "
        "alone). N > 1: this process and N - 1 Ray actors, on this machine's cores unless "
        "--backend ray --ray-address (needs the ray extra).",
    ),
]
OverlapRolloutsOption = Annotated[
    bool | None,
    typer.Option(
        "--overlap-rollouts/--no-overlap-rollouts",
        help="Ray actors collect the next batch while this process updates on the last "
        "(asynchronous PPO, one update of policy lag; needs the ray extra; default off).",
    ),
]


def parse_tasks(task: str | None, allow_all: bool = True) -> list[int]:
    """``--task``: nothing (``[]``), one of 0-3, or ``all`` (when ``allow_all``)."""
    if task is None:
        return []
    text = task.strip().lower()
    if allow_all and text == "all":
        return list(TASKS)
    if text not in {str(t) for t in TASKS}:
        choices = "0, 1, 2, 3 or all" if allow_all else "0, 1, 2 or 3"
        raise fail(f"--task must be {choices}, got {task!r}", usage=True)
    return [int(text)]


def task_env(task: int) -> str:
    """The environment name of Task ``task`` (Task 0 is ObstructedMaze-Full)."""
    return "full" if task == 0 else f"task{task}"


def command_group(name: str, help_text: str, completion: bool = False) -> typer.Typer:
    """A typer app as every kix command group is made: help when called bare, errors
    left to :func:`kix_cli.cli.main`. ``completion`` adds typer's
    ``--install-completion``/``--show-completion`` (the top-level app only)."""
    return typer.Typer(
        name=name,
        help=help_text,
        no_args_is_help=True,
        add_completion=completion,
        pretty_exceptions_enable=False,
    )
