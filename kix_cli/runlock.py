"""Outputs: one that can be written, and one writer per output.

:func:`check_output` refuses in one line an output whose folder cannot be created or
written, before minutes of work.

``kix train``, ``kix transfer``, ``kix skills import`` and :func:`kix_cli.api.train`
hold ``<out>.lock`` (an ``fcntl.flock`` on a file beside the output, with the
holder's PID in it) from before they check the output until they exit. A second
process on the same output is refused with one line naming the first one's PID,
instead of both writing and the last save winning. The kernel drops the lock when
the holder dies, even by ``kill -9``, so a crashed run never blocks the next one; a
lock file left behind by a crash is simply taken over.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from kix_registry.errors import UserError

try:
    import fcntl
except ImportError:  # Windows: no locking, as before
    fcntl = None  # type: ignore[assignment]


class OutputLockedError(UserError, RuntimeError):
    """Another process holds the output's lock (the message is one line)."""


class OutputPathError(UserError, ValueError):
    """An output that cannot be written where it was asked for (bad input)."""

    exit_code = 2


def check_folder(folder: Path, flag: str, shown: Path | None = None) -> None:
    """``folder`` exists or can be created, and a file can be written in it."""
    shown = shown or folder
    for above in (folder, *folder.parents):
        if above.exists():
            if not above.is_dir():
                raise OutputPathError(
                    f"{flag} {shown}: {above} is a file, not a folder; choose another path"
                )
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise OutputPathError(
            f"{flag} {shown}: cannot create {folder} ({reason}); choose another path"
        ) from None
    reason = unwritable_reason(folder)
    if reason is not None:
        raise OutputPathError(
            f"{flag} {shown}: cannot write in {folder} ({reason}); choose another path"
        )


def unwritable_reason(folder: Path) -> str | None:
    """Why no file can be made in the existing ``folder``, or None if one can. The
    honest test (making one): permissions, read-only mounts, /proc, full quotas,
    immutable folders, root included."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        return error.strerror or type(error).__name__
    return None


def check_output(path: Path, flag: str = "--out") -> None:
    """``path`` can be written: its folder exists or can be created and is writable."""
    check_folder(path.parent, flag, shown=path)
    if path.is_dir():
        raise OutputPathError(f"{flag} {path} is a folder; give a file name")


def lock_path(out: Path) -> Path:
    """The lock file of an output: ``<out>.lock`` beside it."""
    return out.with_name(out.name + ".lock")


def _holder(path: Path) -> str:
    """Who holds the lock, from what the holder wrote: ``kix train (PID 123)``."""
    try:
        pid, _, command = path.read_text().strip().partition(" ")
    except OSError:
        pid, command = "", ""
    if not pid.isdigit():
        return "another process"
    return f"{command or 'kix'} (PID {pid})"


@contextlib.contextmanager
def output_lock(out: str | Path, what: str = "kix train") -> Iterator[Path]:
    """Hold the exclusive lock of ``out`` for the ``with`` block (``what`` names the
    holder in the other process's error).

    Raises :class:`OutputLockedError` at once (no waiting) when another process holds
    it, and ``OSError`` when the lock file cannot be created (e.g. a read-only folder).
    """
    out = Path(out)
    path = lock_path(out)
    if fcntl is None:
        yield path
        return
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise OutputLockedError(
                f"{out} is being written by {_holder(path)}; wait for it to "
                "finish or choose another --out"
            ) from None
        # The holder we waited on may have removed the file: then lock the new one.
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {what}\n".encode())
        yield path
    finally:
        # Remove the file before unlocking, so nobody takes a lock on a removed name.
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)
