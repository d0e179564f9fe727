"""``kix envs``: the environments kix knows, Tasks 0-3 and the transfer maze."""

from __future__ import annotations

import json
from typing import Annotated

import typer


def envs_command(
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
) -> None:
    """List the environments: tasks 0-3 and the transfer env."""
    from kix_cli.envs.catalog import ENVS

    if as_json:
        print(json.dumps([spec.as_dict() for spec in ENVS], indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="kix environments")
    for column in ("name", "task", "gymnasium id", "description"):
        table.add_column(column)
    for spec in ENVS:
        task = "-" if spec.task is None else str(spec.task)
        table.add_row(spec.name, task, spec.id, spec.description)
    Console().print(table)
