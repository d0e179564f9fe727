"""The command line's errors and exit codes.

Every error a user can cause derives from :class:`kix_registry.errors.UserError`
(checkpoints, weights, plugins, environments, training, evaluation):
:func:`kix_cli.cli.main` prints it as one line and exits with its ``exit_code``.
:class:`KixError` is the command modules' own: a message about the command line
itself (a bad flag, a combination that makes no sense), made by :func:`fail`.
"""

from __future__ import annotations

from kix_registry.errors import UserError

EXIT_ERROR = 1  # the command could not do what was asked
EXIT_USAGE = 2  # bad input and unknown names (typer's own usage errors use 2 too)


class KixError(UserError):
    """A user error raised by a command, with its exit code."""

    def __init__(self, message: str, exit_code: int = EXIT_ERROR) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def fail(message: str, usage: bool = False) -> KixError:
    """The error to raise for ``message``: exit code 2 for bad input, else 1."""
    return KixError(message, EXIT_USAGE if usage else EXIT_ERROR)


def fail_from(error: Exception, message: str | None = None) -> KixError:
    """The error to raise for ``error`` (worded as ``message``), keeping its exit code:
    a path that does not exist is bad input (2) wherever it is reported."""
    return KixError(message or str(error), getattr(error, "exit_code", EXIT_ERROR))
