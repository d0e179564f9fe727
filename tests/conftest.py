"""What many test files share: running ``kix`` as a user would, and one tiny run.

``kix_in_process()`` runs the command line in the test's own process and returns
what a process would (exit code, stdout, stderr): most tests use it, as a fresh
interpreter costs seconds of imports. ``kix()`` runs it in a fresh process
(``python -m kix_cli``), for the tests of real exit statuses, signals, locks held by
other processes and process trees. ``kix_r_run`` is one small KIX-R training run
(both stages) that the train, eval, plot, render and transfer tests read; it is made
once per test session.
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


def kix_in_process(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """``kix ARGS`` run in this process, as :func:`kix` runs it in a fresh one.

    No interpreter start and no second import of torch: most tests run the command
    line this way. ``env`` adds to the environment variables for the call (a
    ``PYTHONPATH`` entry goes on ``sys.path`` for it); the environment, ``sys.path``,
    the modules imported from there, the random generators, torch's thread count and
    the working directory are as they were afterwards, so calls do not leak into each
    other. Tests of real exit statuses, signals and process trees use :func:`kix`."""
    import io
    import random
    import warnings
    from contextlib import redirect_stderr, redirect_stdout

    import numpy as np
    import torch

    from kix_cli.cli import main

    saved_env, saved_path, saved_cwd = dict(os.environ), list(sys.path), os.getcwd()
    saved_modules = set(sys.modules)
    states = random.getstate(), np.random.get_state(), torch.get_rng_state()
    threads = torch.get_num_threads()
    extra_path = [p for p in (env or {}).get("PYTHONPATH", "").split(os.pathsep) if p]
    os.environ.update({k: v for k, v in (env or {}).items() if k != "PYTHONPATH"})
    sys.path[:0] = [p for p in extra_path if p not in sys.path]
    out, err = io.StringIO(), io.StringIO()
    code: int | str | None = 0
    try:
        # Warnings print as they would in a process of their own, not into pytest's record.
        with warnings.catch_warnings(), redirect_stdout(out), redirect_stderr(err):
            _python_default_filters(warnings)
            warnings.showwarning = _print_warning
            try:
                main(list(args))
            except SystemExit as done:
                code = done.code
    finally:
        os.environ.clear()
        os.environ.update(saved_env)
        sys.path[:] = saved_path
        os.chdir(saved_cwd)
        for name in set(sys.modules) - saved_modules:
            where = getattr(sys.modules[name], "__file__", None) or ""
            if any(where.startswith(p) for p in extra_path):
                del sys.modules[name]
        random.setstate(states[0])
        np.random.set_state(states[1])
        torch.set_rng_state(states[2])
        torch.set_num_threads(threads)
    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message") prints it and exits 1
        err.write(f"{code}\n")
        code = 1
    return subprocess.CompletedProcess(["kix", *args], code, out.getvalue(), err.getvalue())


def train_on_each_engine(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: list[str], engine: type
) -> tuple[list[Path], list[list[int]]]:
    """``kix ARGS`` (a ``train`` command) in this process, once on the compiled engine
    and once on minigrid (``KIX_ENGINE``): the two checkpoints, and after each run the
    sizes of every ``engine`` (a class) built so far."""
    built: list[int] = []
    original = engine.__init__

    def counted(self, envs, **kwargs) -> None:  # type: ignore[no-untyped-def]
        built.append(len(envs))
        original(self, envs, **kwargs)

    monkeypatch.setattr(engine, "__init__", counted)
    runs, builds = [], []
    for name in ("compiled", "minigrid"):
        monkeypatch.setenv("KIX_ENGINE", name)
        out = tmp_path / f"{name}.ckpt"
        result = kix_in_process(*args, "--out", str(out))
        assert result.returncode == 0, result.stderr
        runs.append(out)
        builds.append(list(built))
    return runs, builds


def _print_warning(message, category, filename, lineno, file=None, line=None) -> None:
    import warnings

    sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _python_default_filters(warnings) -> None:
    """The warning filters of a plain ``python`` process (pytest's own show more)."""
    warnings.resetwarnings()
    for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
        warnings.filterwarnings("ignore", category=category)


def invoke_kix(*args: str):
    """``kix ARGS`` through click's test runner: the result keeps the exception a
    command raised (``.exception``) besides its exit code and output."""
    from typer.testing import CliRunner

    from kix_cli.cli import build_app

    return CliRunner().invoke(build_app(), list(args))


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
    result = kix_in_process(
        "train", "--agent", "kix-r", "--env", "1dlhb", "--frames", "600",
        "--pretrain-frames", "256", "--out", str(out), "--json", *TINY,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return out, json.loads(result.stdout)


# Whether the local Ray instance running now was started by the local_ray fixture.
_RAY_STARTED: list[bool] = []


@pytest.fixture
def local_ray():
    """A local Ray instance with two CPUs, started as kix starts one (``start_ray``),
    shared by every test that asks for it: they run one after another (see
    :func:`pytest_collection_modifyitems`) and it is shut down after the last of them,
    so the suite pays one Ray start-up. One an earlier test left running is used and
    left as it was."""
    ray = pytest.importorskip("ray", reason='the ray extra (pip install -e ".[ray]")')
    if not ray.is_initialized():
        from kix_cli.learning.ray_rollouts import start_ray

        start_ray(num_cpus=2)
        _RAY_STARTED.append(True)
    return ray


def _uses_ray(item: pytest.Item | None) -> bool:
    return item is not None and "local_ray" in getattr(item, "fixturenames", ())


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests on the shared Ray instance move together, to where the first of them
    is (in tests/test_ray.py and tests/test_workers.py); every other test keeps its
    place. A Ray start-up takes seconds, and an idle instance costs CPU meanwhile."""
    users = [item for item in items if _uses_ray(item)]
    if not users:
        return
    first = items.index(users[0])
    rest = [item for item in items if not _uses_ray(item)]
    items[:] = [*rest[:first], *users, *rest[first:]]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None):
    yield
    # After the last test on the shared instance (the next one does not use it).
    if _RAY_STARTED and _uses_ray(item) and not _uses_ray(nextitem):
        import ray

        _RAY_STARTED.clear()
        ray.shutdown()
