"""What several commands share: options (the everyday settings' flags among them) and
the one ``--task`` parser.

Commands import this, never each other; nothing outside :mod:`kix_cli.cli` does.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Iterable, Mapping
from enum import Enum
from typing import Annotated, Any

import typer

from kix_cli.cli.errors import fail
from kix_cli.learning.choices import CHOICES, renamed_hint
from kix_cli.learning.flags import CONFIG_DEFAULT, Everyday, declared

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


# --- the everyday settings' flags ---------------------------------------------------------
# Made from the table of everyday settings (kix_cli/learning/flags.py) rather than
# written out one by one. typer builds a command's options from its signature, so
# setting_flags gives the command a signature with one parameter per row: the flag's
# spelling, panel and help from the row, its type, default, range and choices from the
# setting's field. The command receives the values as keyword arguments named by
# Everyday.param; typed_settings turns them into settings by name.


def flag_option(row: Everyday) -> inspect.Parameter:
    """The keyword parameter that gives ``row``'s setting its typer option."""
    field = declared(row.setting)
    kind = field.kind
    default = field.default if row.default is CONFIG_DEFAULT else row.default
    extra: dict[str, Any] = {}
    if row.setting in CHOICES:
        extra.update(choices(*CHOICES[row.setting]))
    valid = field.valid
    if valid is not None and row.flag_range:
        # typer has no open end; check_config refuses such a value in one line.
        if valid.low is not None and not valid.low_open:
            extra["min"] = kind(valid.low)
        if valid.high is not None:
            extra["max"] = kind(valid.high)
    option = typer.Option(row.flag, help=row.help, rich_help_panel=row.panel, **extra)
    return inspect.Parameter(
        row.param,
        inspect.Parameter.KEYWORD_ONLY,
        default=default,
        annotation=Annotated[kind if default is not None else kind | None, option],
    )


def setting_flags(
    rows: Iterable[Everyday], after: str
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorate a command taking ``**settings`` with one typer option per row with a
    flag, in the rows' order, placed after its own parameter ``after`` (``--help``
    lists options in that order, panel by panel)."""
    generated = [flag_option(row) for row in rows if row.flag is not None]

    def decorate(command: Callable[..., Any]) -> Callable[..., Any]:
        own = list(inspect.signature(command, eval_str=True).parameters.values())
        if own[-1].kind is not inspect.Parameter.VAR_KEYWORD:
            raise TypeError(f"{command.__name__} must take **settings for its flags")
        own = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own[:-1]]
        at = [p.name for p in own].index(after) + 1

        @functools.wraps(command)
        def with_flags(**values: Any) -> Any:
            return command(**values)

        parameters = [*own[:at], *generated, *own[at:]]
        with_flags.__signature__ = inspect.Signature(parameters)  # type: ignore[attr-defined]
        return with_flags

    return decorate


def typed_settings(rows: Iterable[Everyday], values: Mapping[str, Any]) -> dict[str, Any]:
    """Setting name -> the value its flag gave (None: not given; a repeatable flag
    given no times is None too), for each row with a flag."""
    settings = {}
    for row in rows:
        if row.flag is None:
            continue
        value = values[row.param]
        if isinstance(value, (list, tuple)):
            value = list(value) or None
        settings[row.setting] = value
    return settings


def check_choices(settings: Mapping[str, Any], rows: Iterable[Everyday]) -> None:
    """Refuse a flag's value outside its setting's choices in one line (typer's choice
    type would print a usage panel instead)."""
    for row in rows:
        known = CHOICES.get(row.setting)
        value = settings.get(row.setting)
        if row.flag is not None and known is not None and value is not None and value not in known:
            hint = renamed_hint(row.setting, value)
            raise fail(f"{row.option} must be one of {', '.join(known)}, got {value!r}{hint}", True)
