"""The one base of every error a user can cause.

Bad weights files, plugins, architectures, skills and checkpoints all derive from
:class:`UserError`, so the kix command turns any of them into one line and an exit
code instead of a traceback. Each subclass keeps its older base too (``ValueError``,
``KeyError``), so existing handlers still catch it.
"""

from __future__ import annotations


class UserError(Exception):
    """An error the user can fix; the kix command prints it as one line."""

    exit_code: int = 1
