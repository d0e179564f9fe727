"""The ``kix`` command line: the app, its commands, and how errors end.

One module per command (``train``, ``eval``, ``transfer``, ``skills``, ``plan``,
``envs``, ``bench``, ``plot``, ``render``); what several share is in
:mod:`~kix_cli.cli.options` (options, the ``--task`` parser),
:mod:`~kix_cli.cli.display` (stderr, progress bars) and :mod:`~kix_cli.cli.guards`
(checks before anything is written). Commands import those, never each other, and
nothing outside this package imports it.

Nothing heavy (torch, minigrid) is imported until a command runs, so ``kix --help``
stays fast: command modules import the library inside their functions for that
reason. Every error a user can cause is a :class:`~kix_registry.errors.UserError`
and ends as one line on stderr with its exit code; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer
from kix_registry.errors import UserError

from kix_cli.cli.bench import bench_command
from kix_cli.cli.ckpt import build_ckpt_app
from kix_cli.cli.display import stderr
from kix_cli.cli.envs import envs_command
from kix_cli.cli.eval import eval_command
from kix_cli.cli.options import command_group
from kix_cli.cli.plan import plan_command
from kix_cli.cli.plot import plot_command
from kix_cli.cli.render import render_command
from kix_cli.cli.skills import build_skills_app
from kix_cli.cli.train import train_command
from kix_cli.cli.transfer import transfer_command


class _State:
    debug = False


def build_app() -> typer.Typer:
    app = command_group(
        "kix",
        "KIX: knowledge-centric metacognitive agents for MiniGrid ObstructedMaze.",
        completion=True,
    )

    @app.callback()
    def main_options(
        debug: Annotated[
            bool, typer.Option("--debug", help="Show full tracebacks on errors.")
        ] = False,
        version: Annotated[
            bool,
            typer.Option(
                "--version",
                help="Print the versions of kix and its plugin SDK, and exit.",
                callback=_print_version,
                is_eager=True,
            ),
        ] = False,
    ) -> None:
        _State.debug = debug

    app.command(name="envs")(envs_command)
    app.command(name="plan")(plan_command)
    app.command(name="train")(train_command)
    app.command(name="eval")(eval_command)
    app.command(name="plot")(plot_command)
    app.command(name="render")(render_command)
    app.command(name="transfer")(transfer_command)
    app.command(name="bench")(bench_command)
    app.add_typer(build_skills_app(), name="skills")
    app.add_typer(build_ckpt_app(), name="ckpt")
    return app


def _print_version(value: bool) -> None:
    if not value:
        return
    import kix_registry

    import kix_cli

    print(f"kix {kix_cli.__version__} (kix-registry {kix_registry.__version__})")
    raise typer.Exit()


# Width of tables and help when stdout is not a terminal (a pipe, a file): rich would
# use 80 columns and cut gymnasium IDs and option names short. COLUMNS overrides it.
PIPED_WIDTH = 200


def _wide_when_piped() -> None:
    import os

    try:
        piped = not sys.stdout.isatty()
    except (AttributeError, ValueError):
        piped = True
    if piped and not os.environ.get("COLUMNS"):
        os.environ["COLUMNS"] = str(PIPED_WIDTH)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the app, turning user errors into one line.

    SIGTERM (a cluster scheduler's stop, ``kill``) ends every command as Ctrl-C does,
    from the first moment: clean-ups run (locks, staging folders), a training run
    saves and says how to resume, and the exit code is 130."""
    import signal

    from kix_cli.cli import display

    display.INTERRUPT_REPORTED.clear()
    _State.debug = False  # until --debug is read: a usage error never sees the callback
    _wide_when_piped()
    try:
        previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    except ValueError:  # not the main thread: signals stay as they are
        previous = None
    try:
        app = build_app()
        # Standalone mode: typer reports its own usage errors (exit code 2), and turns
        # KeyboardInterrupt into exit code 130.
        app(args=argv)
    except UserError as err:
        _report(err, err.exit_code)
    except KeyboardInterrupt:
        _interrupted()
    except SystemExit as done:
        if done.code == 130 and not display.INTERRUPT_REPORTED:
            _interrupted()
        raise
    except Exception as err:
        _report(err, 1, unexpected=True)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _interrupted() -> None:
    """The line of a command stopped before it had anything to report."""
    stderr().print("interrupted: nothing was written", style="yellow")
    sys.exit(130)


def _report(err: Exception, code: int, unexpected: bool = False) -> None:
    if _State.debug:
        import traceback

        traceback.print_exception(err)
    prefix = "internal error" if unexpected else "error"
    hint = " (run with --debug for the traceback)" if unexpected and not _State.debug else ""
    from rich.text import Text

    # soft_wrap: the message stays one line however narrow the terminal.
    stderr().print(
        Text.assemble((f"{prefix}: ", "bold red"), f"{err}{hint}"), highlight=False, soft_wrap=True
    )
    sys.exit(code)


if __name__ == "__main__":
    main()
