"""kix: Knowledge-Interaction-eXecution agents for MiniGrid.

Importing the package registers the kix gymnasium IDs (``KIX/ObstructedMaze-*``), so
``gymnasium.make("KIX/ObstructedMaze-Full-Task2-v0")`` works after ``import kix_cli``.
Nothing heavier than gymnasium is imported here: torch and minigrid load on first use.

It also limits numpy's OpenBLAS to one thread (``OPENBLAS_NUM_THREADS=1``) unless
``OPENBLAS_NUM_THREADS`` is already set. kix's numpy works on small matrices (a
decision's graphs, a tick's observations), where a second BLAS thread only spins
against the other processes: one thread halves the CPU time of ``kix eval``.
OpenBLAS reads the variable once, when numpy is first imported, so this runs before
anything imports numpy; child processes (evaluation workers, a local Ray) inherit it.
A program that imported numpy before kix keeps the count it started with.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from kix_cli.envs.catalog import register_envs  # noqa: E402  (after the thread count)

__version__ = "0.1.0"

register_envs()
