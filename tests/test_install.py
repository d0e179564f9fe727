"""kix installs without the Makefile: ``pip install ./registry ./skills .`` in a fresh venv.

Marked slow (minutes: a venv, the CPU torch, every dependency); ``make
test-install`` runs it alone, and CI runs it with the other slow tests (``make
test-slow``) after ``make test``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from tests.test_registry import BUILTINS

ROOT = Path(__file__).resolve().parents[1]
TORCH = "torch==2.13.0"  # the CPU build; a bare "torch" would pull CUDA wheels
# What a source checkout holds that an install must not depend on.
NOT_SOURCES = shutil.ignore_patterns(
    ".git", ".venv", "runs", "build", "dist", "*.egg-info", "__pycache__", ".*_cache"
)


def _run(*args: str | Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    result = subprocess.run(
        [str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=env
    )
    assert result.returncode == 0, f"{args}: {result.stdout[-2000:]}{result.stderr[-2000:]}"
    return result


@pytest.mark.slow
def test_pip_install_of_the_three_packages_gives_a_working_kix(tmp_path: Path) -> None:
    # Build from a copy: pip builds in the source tree and would leave build/ there.
    source = tmp_path / "src"
    shutil.copytree(ROOT, source, ignore=NOT_SOURCES)
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    bin_dir = env_dir / ("Scripts" if sys.platform == "win32" else "bin")
    pip = [bin_dir / "python", "-m", "pip", "install", "--quiet"]
    _run(*pip, TORCH)
    _run(*pip, source / "registry", source / "skills", source)
    kix = bin_dir / "kix"
    assert _run(kix, "--version").stdout.startswith("kix ")
    skills = json.loads(_run(kix, "skills", "list", "--json").stdout)
    assert [s["name"] for s in skills] == BUILTINS
    assert all(s["weights"]["source"] == "bundled" for s in skills)  # package data installed
    # The bundled checkpoints came too: with no --ckpt, eval runs them (two episodes).
    result = json.loads(_run(kix, "eval", "--env", "1dlhb", "--episodes", "2", "--json").stdout)
    agents = {row["agent"]: row for row in result["agents"]}
    assert {"base", "kix-a", "kix-r", "planner"} <= set(agents)
    assert all(row["episodes"] == 2 for row in agents.values())
