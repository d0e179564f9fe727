"""The faster paths compute exactly what they replace.

Each speed-up of docs/performance.md that claims to be bit-identical is checked here
against the code it replaced (kept below as a reference), on real environments and
fixed seeds. Speed itself is ``kix bench``'s business, never asserted here.
"""

from __future__ import annotations

import os
import subprocess
import sys

import torch

# ------------------------------------------------------------- thread counts


def _blas_threads_in_child(env: dict[str, str]) -> tuple[str, str]:
    """(OPENBLAS_NUM_THREADS, OpenBLAS's own thread count) in a fresh ``import kix_cli``."""
    code = (
        "import kix_cli, os, ctypes, glob, numpy\n"
        "libs = glob.glob(os.path.join(os.path.dirname(os.path.dirname(numpy.__file__)),"
        " 'numpy.libs', '*openblas*.so'))\n"
        "get = getattr(ctypes.CDLL(libs[0]), 'scipy_openblas_get_num_threads64_', None)"
        " if libs else None\n"
        "print(os.environ.get('OPENBLAS_NUM_THREADS'), get() if get else 'unknown')\n"
    )
    base = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run(
        [sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    variable, threads = out.stdout.split()
    return variable, threads


def test_importing_kix_limits_openblas_to_one_thread() -> None:
    variable, threads = _blas_threads_in_child({})
    assert variable == "1"
    assert threads in ("1", "unknown")  # "unknown": a numpy without its bundled OpenBLAS


def test_an_explicit_openblas_thread_count_is_kept() -> None:
    variable, threads = _blas_threads_in_child({"OPENBLAS_NUM_THREADS": "2"})
    assert variable == "2"
    assert threads in ("2", "unknown")


def test_a_training_run_builds_its_networks_on_one_thread(tmp_path) -> None:
    """The initial weights do not depend on --threads (nor on the machine's cores)."""
    from kix_cli.learning.config import make_config
    from kix_cli.training import TrainingRun

    before = torch.get_num_threads()
    try:
        weights = []
        for threads in (1, 2):
            torch.set_num_threads(2)
            config = make_config(agent="base", seed=4)
            run = TrainingRun(config, tmp_path / "a.ckpt", threads=threads)
            assert torch.get_num_threads() == 1
            weights.append(run.modules["base"].state_dict())
    finally:
        torch.set_num_threads(before)
    for key, tensor in weights[0].items():
        assert torch.equal(tensor, weights[1][key]), key
