"""Forked rollout processes: the process mechanics behind :mod:`kix_cli.learning.rollouts`.

Two ways to use them:

* **Shares** (``--rollout-workers N``): PPO stays synchronous. Each iteration the
  trainer asks every :class:`CollectorProcess` to collect its share of the
  environments, collects its own share at the same time, takes the children's
  results and runs the update alone. The networks' parameters are moved to shared
  memory (``Module.share_memory``) before the fork, so a child always acts with the
  trainer's current weights without copying them, and because updates only run while
  the children wait, nobody reads weights that are being written.
* **Overlap** (``--overlap-rollouts``,
  :class:`~kix_cli.learning.rollouts.OverlappedRollouts`): one process collects
  every environment's next batch while the trainer updates on the last one. It acts
  with its own copy of the networks in shared memory, which the trainer refreshes
  between two batches, so each batch comes from the weights one update before those
  it updates (the policy lag of asynchronous PPO; the clipped ratio corrects for it).

``fork`` rather than ``spawn``: the child inherits its environments, networks and
generators as they are, with nothing to rebuild or pickle. Children run one torch
thread (OpenMP thread pools do not survive a fork), ignore Ctrl-C (the trainer
handles it and stops them) and die with the trainer, however it ends
(:func:`die_with_parent`). Results come back over a pipe.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import torch


class CollectorError(RuntimeError):
    """A rollout process failed or died; the message carries its traceback's last line."""


class _Failure:
    def __init__(self, text: str) -> None:
        self.text = text


PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
PARENT_POLL_S = 1.0


def die_with_parent(parent: int) -> None:
    """Make this (forked) process end when ``parent`` does, even by ``kill -9``.

    On Linux the kernel sends SIGKILL at the parent's death (``PR_SET_PDEATHSIG``);
    elsewhere a thread polls ``os.getppid()``. A parent already gone exits at once
    (it may have died before the request was made).
    """
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:
        os._exit(1)
    if armed:
        return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="kix-parent-watch", daemon=True).start()


def _serve(connection: Any, collect: Callable[[], Any], parent: int, parent_end: Any) -> None:
    die_with_parent(parent)
    # The trainer's end of the pipe came along with the fork; holding it would keep
    # the pipe open, so a dead trainer would never read as EOF here.
    parent_end.close()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    torch.set_num_threads(1)
    while True:
        try:
            command = connection.recv()
        except (EOFError, OSError):
            return
        if command != "collect":
            return
        try:
            result = collect()
        except BaseException:  # report it: the trainer raises it where it waits
            connection.send(_Failure(traceback.format_exc()))
            return
        connection.send(result)


class CollectorProcess:
    """A forked process that runs ``collect()`` each time it is asked to."""

    def __init__(self, collect: Callable[[], Any]) -> None:
        context = multiprocessing.get_context("fork")
        self._connection, child_end = context.Pipe()
        self._process = context.Process(
            target=_serve,
            args=(child_end, collect, os.getpid(), self._connection),
            daemon=True,
        )
        self._process.start()
        child_end.close()
        self._pending = False

    @property
    def pending(self) -> bool:
        """A collection was asked for and its result not yet taken."""
        return self._pending

    def start(self) -> None:
        """Ask for one collection; :meth:`result` waits for it."""
        self._connection.send("collect")
        self._pending = True

    def result(self) -> Any:
        try:
            message = self._connection.recv()
        except (EOFError, OSError):
            self._process.join(timeout=5.0)
            code = self._process.exitcode
            raise CollectorError(f"a rollout process died (exit code {code})") from None
        finally:
            self._pending = False
        if isinstance(message, _Failure):
            last = message.text.strip().splitlines()[-1]
            raise CollectorError(f"a rollout process failed: {last}")
        return message

    def close(self) -> None:
        if self._pending:  # busy collecting a result nobody will read
            self._process.terminate()
        if self._process.is_alive():
            with contextlib.suppress(BrokenPipeError, OSError):
                self._connection.send("stop")
            self._process.join(timeout=2.0)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(timeout=2.0)
        self._connection.close()


def split_evenly(items: list[Any], parts: int) -> list[list[Any]]:
    """``items`` in ``parts`` contiguous slices whose sizes differ by at most one."""
    if parts < 1:
        raise ValueError("parts must be at least 1")
    size, extra = divmod(len(items), parts)
    slices, start = [], 0
    for part in range(parts):
        end = start + size + (1 if part < extra else 0)
        slices.append(items[start:end])
        start = end
    return slices


def share(modules: list[torch.nn.Module]) -> None:
    """Move the modules' parameters and buffers to shared memory, in place (the
    optimisers keep working on the same tensors)."""
    for module in modules:
        module.share_memory()


def usable_workers(requested: int, envs: int) -> int:
    """Rollout processes that make sense: at most one per environment."""
    return max(1, min(int(requested), envs))


__all__ = [
    "CollectorError",
    "CollectorProcess",
    "share",
    "split_evenly",
    "usable_workers",
]
