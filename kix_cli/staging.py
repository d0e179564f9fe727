"""Hidden staging folders that a killed process cannot leave behind for good.

``kix skills export`` writes its files into ``<out>/.kix-export-XXXX/`` and
``kix ckpt card`` builds its folder as ``.<name>.XXXX.tmp/`` beside ``--out``, so
that the result appears whole or not at all. The process that made a staging folder
holds an exclusive ``flock`` on it until it is done, as every writer does on its
temporary file (:func:`kix_registry.weights.atomic_write`). A folder nobody holds
belongs to a process that died (``kill -9``, power loss), and the next
:func:`staging_folder` in the same place removes it; one in use by a live process is
never touched. Where ``fcntl`` does not exist (Windows) nothing is cleaned.
"""

from __future__ import annotations

import contextlib
import glob
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from kix_registry.weights import remove_unheld

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]


_FOLDER_FLAGS = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0)


def _open_folder(path: Path) -> int:
    return os.open(path, _FOLDER_FLAGS)


def remove_stale_staging(parent: Path, prefix: str, suffix: str = "") -> list[Path]:
    """Remove the staging folders ``parent/<prefix>*<suffix>`` that no live process
    holds; returns what was removed."""
    removed: list[Path] = []
    if fcntl is None:
        return removed
    try:
        candidates = [
            p
            for p in Path(parent).glob(f"{glob.escape(prefix)}*{glob.escape(suffix)}")
            if p.is_dir() and not p.is_symlink()
        ]
    except OSError:
        return removed
    return remove_unheld(candidates, _remove_folder, _FOLDER_FLAGS)


def _remove_folder(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


@contextlib.contextmanager
def staging_folder(parent: Path, prefix: str, suffix: str = "") -> Iterator[Path]:
    """A new hidden folder in ``parent``, held (``flock``) while the block runs and
    removed after it unless the block renamed it away. Stale ones left by dead
    processes are removed first."""
    parent = Path(parent)
    remove_stale_staging(parent, prefix, suffix)
    while True:
        path = Path(tempfile.mkdtemp(dir=parent, prefix=prefix, suffix=suffix))
        fd = _open_folder(path)
        if fcntl is None:
            break
        fcntl.flock(fd, fcntl.LOCK_EX)  # waits only for a cleaner mid-check
        try:
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)  # a cleaner took it for stale: make another
    try:
        yield path
    finally:
        try:
            if os.path.isdir(path) and os.stat(path).st_ino == os.fstat(fd).st_ino:
                shutil.rmtree(path, ignore_errors=True)
        finally:
            os.close(fd)  # releases the lock, after the removal


def replace_all(moves: list[tuple[Path, Path]], backups: Path) -> None:
    """Move each staged file onto its target, all or none: a target that exists is
    first linked (or copied) into ``backups``, and if any move fails, every target
    already replaced gets its old file back (a new one is removed) before the error
    is raised. Readers see each target's old file or its new one, never neither."""
    backups.mkdir(exist_ok=True)
    done: list[tuple[Path, Path | None]] = []
    try:
        for staged, target in moves:
            backup = None
            if target.exists():
                backup = backups / target.name
                try:
                    os.link(target, backup)
                except OSError:
                    shutil.copy2(target, backup)
            os.replace(staged, target)
            done.append((target, backup))
    except BaseException:
        for target, backup in reversed(done):
            if backup is None:
                target.unlink(missing_ok=True)
            else:
                os.replace(backup, target)
        raise


def missing_folders(folder: Path) -> list[Path]:
    """``folder`` and those above it that do not exist yet, deepest first: what a
    failed command that creates ``folder`` must remove again."""
    folder = Path(folder)
    return [above for above in (folder, *folder.parents) if not above.exists()]


def remove_folders(folders: list[Path]) -> None:
    """Remove ``folders`` (deepest first) while they are empty."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            break
