"""What many test files share: running ``kix`` as a user would, and one tiny run.

``kix()`` runs the command line in a fresh process (``python -m kix_cli``), so each
test sees exit codes, stdout and stderr exactly as a user does. ``kix_r_run`` is one
small KIX-R training run (both stages) that the train, eval, plot, render and
transfer tests read; it is made once per test session.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# Small enough for seconds, large enough that every stage updates at least once.
TINY = ["--envs", "2", "--skill-eval-episodes", "4", "--save-every", "600"]


def kix(*args: str, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``kix ARGS`` to completion; ``env`` adds to the environment variables."""
    return subprocess.run(
        [sys.executable, "-m", "kix_cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )


def popen_kix(*args: str) -> subprocess.Popen:
    """Start ``kix ARGS`` and return at once (for tests that signal it)."""
    return subprocess.Popen(
        [sys.executable, "-m", "kix_cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def one_line(result: subprocess.CompletedProcess) -> str:
    """The single line a refused command prints (asserts it is one, not a traceback)."""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr and "internal error" not in result.stderr
    return lines[0]


def kix_in_process(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str]:
    """``kix ARGS`` in this process (no interpreter start): (exit code, stderr).

    For refusals, which happen before any work; tests that need real exit statuses
    or signals use :func:`kix`."""
    from kix_cli.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main(list(args))
    code = exit_.value.code
    return (0 if code is None else code), capsys.readouterr().err


def metrics(path: Path) -> dict[str, list[float]]:
    """A run's metrics CSV as {metric: values in row order}."""
    out: dict[str, list[float]] = {}
    with path.open() as handle:
        for row in csv.DictReader(handle):
            out.setdefault(row["metric"], []).append(float(row["value"]))
    return out


@pytest.fixture(scope="session")
def kix_r_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """(checkpoint, JSON summary) of a tiny KIX-R run on 1Dlhb, both stages."""
    out = tmp_path_factory.mktemp("kixr") / "r.ckpt"
    result = kix(
        "train", "--agent", "kix-r", "--env", "1dlhb", "--frames", "600",
        "--pretrain-frames", "256", "--out", str(out), "--json", *TINY,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return out, json.loads(result.stdout)
