"""What wrote a file: the versions of the libraries a run depends on and kix's commit.

Every checkpoint records :func:`runtime_versions` in its ``kix.versions`` header, so a
model card (``kix ckpt card``) can say which numpy, torch, minigrid and kix produced
it: a result that does not reproduce can then be traced to a library upgrade or to a
change in kix itself. Only package metadata is read (nothing is imported) and git is
asked at most twice per process, so writing a checkpoint stays cheap.
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from pathlib import Path

# The distributions whose versions a checkpoint records, in the order cards show them.
DISTRIBUTIONS: tuple[str, ...] = (
    "numpy",
    "torch",
    "gymnasium",
    "minigrid",
    "torch-geometric",
    "safetensors",
    "kix-cli",
    "kix-registry",
    "kix-skills",
)
PYTHON = "python"
COMMIT = "kix-commit"
# Every key of ``kix.versions`` written today; older checkpoints have a subset.
RECORDED: tuple[str, ...] = (PYTHON, *DISTRIBUTIONS, COMMIT)
_GIT_TIMEOUT_S = 5.0
# Variables that would point git at another repository than kix's own.
_GIT_REDIRECTS = ("GIT_DIR", "GIT_WORK_TREE", "GIT_INDEX_FILE", "GIT_COMMON_DIR")


def runtime_versions() -> dict[str, str | None]:
    """``{"python": ..., "numpy": ..., ..., "kix-commit": ...}`` for this process.

    A distribution that is not installed maps to ``None``, as does the commit when kix
    does not run from a git checkout; nothing here raises.
    """
    from importlib.metadata import PackageNotFoundError, version

    versions: dict[str, str | None] = {PYTHON: platform.python_version()}
    for dist in DISTRIBUTIONS:
        try:
            versions[dist] = version(dist)
        except PackageNotFoundError:
            versions[dist] = None
    versions[COMMIT] = source_commit()
    return versions


def source_root() -> Path:
    """The folder holding the ``kix_cli`` package (the repository root in a checkout)."""
    return Path(__file__).resolve().parent.parent


@functools.cache
def source_commit() -> str | None:
    """The git commit of the kix source that is running, ``-dirty`` when tracked files
    have uncommitted changes; ``None`` outside a git checkout or without git.

    Cached: the code a process runs is the code it imported, whatever is committed
    later. The checkout must be kix's own (its top level holds ``kix_cli``), so a kix
    installed into some other project's folder does not report that project's commit.
    """
    root = source_root()
    if not (root / ".git").exists():  # a file in worktrees, a folder otherwise
        return None
    env = {k: v for k, v in os.environ.items() if k not in _GIT_REDIRECTS}
    top = _git(root, env, "rev-parse", "--show-toplevel", "HEAD")
    if top is None:
        return None
    lines = top.splitlines()
    if len(lines) != 2 or Path(lines[0]).resolve() != root:
        return None
    commit = lines[1].strip()
    # Tracked files only (untracked ones are not part of what ran unless imported,
    # and listing them is the slow part); no index lock is taken.
    status = _git(root, env, "--no-optional-locks", "status", "--porcelain", "-uno")
    if status:
        commit += "-dirty"
    return commit


def _git(root: Path, env: dict[str, str], *args: str) -> str | None:
    """git's stdout for ``args`` run in ``root``; ``None`` if git is missing or fails."""
    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args],
            capture_output=True,
            text=True,
            timeout=_GIT_TIMEOUT_S,
            env=env,
            stdin=subprocess.DEVNULL,
            # Its own session: a Ctrl-C meant for a run (which then saves) spares git.
            start_new_session=True,
            check=False,
        )
    except (OSError, subprocess.SubprocessError, ValueError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None
