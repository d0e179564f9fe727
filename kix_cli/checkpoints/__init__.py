"""The checkpoints shipped with kix: what ``kix eval`` and ``kix render`` use by
default, and what ``scripts/bundle_checkpoint.py`` writes here. Every command that
takes a checkpoint also takes a bundled one by name (:func:`resolve_checkpoint`)."""

from __future__ import annotations

import os
from pathlib import Path

BUNDLED_DIR = Path(__file__).parent


def bundled_names() -> list[str]:
    """The names of the shipped checkpoints (``kix-r-task0``, ...), sorted."""
    return sorted(path.stem for path in BUNDLED_DIR.glob("*.ckpt"))


def resolve_checkpoint(name: str | Path) -> Path:
    """The file ``name`` means: an existing path, else a bundled checkpoint's name
    (``kix-r-task0`` or ``kix-r-task0.ckpt``), so a fresh clone can use what it ships
    without knowing where the package lives. Neither is a
    :class:`~kix_cli.checkpoint.CheckpointNotFoundError` that lists the bundled names."""
    from kix_cli.checkpoint import CheckpointNotFoundError

    path = Path(name)
    if path.exists():
        return path
    text = str(name)
    if "/" not in text and os.sep not in text:
        bundled = BUNDLED_DIR / (text if text.endswith(".ckpt") else f"{text}.ckpt")
        if bundled.is_file():
            return bundled
    names = ", ".join(bundled_names()) or "none"
    raise CheckpointNotFoundError(
        f"checkpoint {text}: no such file or bundled checkpoint; check the path (bundled: {names})"
    )


def bundled_checkpoints(env: str) -> list[Path]:
    """Shipped checkpoints trained on ``env``'s maze (any of Tasks 0-3 means Task 0,
    the only one agents train on)."""
    from kix_cli.checkpoint import CheckpointError, read_checkpoint_info
    from kix_cli.envs.catalog import resolve_env, task_spec

    env_id = resolve_env(env)
    tasks = {task_spec(t).id for t in range(4)}
    trained_on = task_spec(0).id if env_id in tasks else env_id
    found = []
    for path in sorted(BUNDLED_DIR.glob("*.ckpt")):
        try:
            if read_checkpoint_info(path)["env"] == trained_on:
                found.append(path)
        except CheckpointError:
            continue
    return found
