"""The checkpoints shipped with kix: what ``kix eval`` and ``kix render`` use by
default, and what ``scripts/bundle_checkpoint.py`` writes here."""

from __future__ import annotations

from pathlib import Path

BUNDLED_DIR = Path(__file__).parent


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
