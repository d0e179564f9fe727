"""Errors a user can cause, and the exit codes they end with.

Kept apart from :mod:`kix_cli.cli` so that command modules and helpers can raise them
without importing the app that imports them.
"""

from __future__ import annotations

EXIT_USAGE = 2  # bad input and unknown names


class KixError(Exception):
    """An error a user can fix; printed as one line."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code
