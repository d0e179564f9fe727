"""Nothing lost, nothing orphaned, nothing hangs: the promises of docs/reliability.md.

Process tests run real ``kix`` processes and send real signals. Each test names the
defect it guards against (the numbered items of the reliability issue).
"""

from __future__ import annotations

import csv
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from kix_cli.checkpoint import load_checkpoint, save_checkpoint
from tests.conftest import kix, kix_in_process, one_line, popen_kix
from tests.plugins.fakedist import write_builtin_duplicate, write_dist

BUNDLED = Path(__file__).resolve().parents[1] / "kix_cli" / "checkpoints"
KIX_R = BUNDLED / "kix-r-1dlhb.ckpt"
BASE = ["--agent", "base", "--envs", "2", "--save-every", "600"]
ROOT = os.geteuid() == 0 if hasattr(os, "geteuid") else False
LINUX = sys.platform.startswith("linux")


def wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory) -> Path:
    """A finished 256-frame BASE run and its metrics."""
    out = tmp_path_factory.mktemp("base") / "a.ckpt"
    result = kix_in_process("train", *BASE, "--frames", "256", "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out


def copy_run(source: Path, folder: Path, name: str = "r.ckpt") -> Path:
    target = folder / name
    shutil.copy(source, target)
    if source.with_suffix(".csv").exists():
        shutil.copy(source.with_suffix(".csv"), target.with_suffix(".csv"))
    return target


def metric_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


# --- 1. --resume never overwrites another file --------------------------------------


def test_resume_refuses_to_overwrite_an_existing_other_out(base_run, tmp_path) -> None:
    victim = tmp_path / "v.ckpt"
    shutil.copy(KIX_R, victim)
    before = victim.read_bytes()
    result = kix_in_process(
        "train", "--resume", str(base_run), "--frames", "512", "--out", str(victim)
    )
    assert result.returncode == 2
    assert "v.ckpt exists" in one_line(result)
    assert victim.read_bytes() == before


# --- 2. one writer per output ----------------------------------------------------------


def test_a_second_trainer_on_the_same_out_is_refused_naming_the_first(tmp_path) -> None:
    out = tmp_path / "o.ckpt"
    first = popen_kix("train", *BASE, "--frames", "100000000", "--out", str(out))
    try:
        lock = out.with_name("o.ckpt.lock")
        wait_for(lambda: lock.exists() and lock.read_text().strip(), 60, "the first lock")
        second = kix_in_process("train", *BASE, "--frames", "256", "--out", str(out))
        assert second.returncode == 1
        assert f"PID {first.pid}" in one_line(second)
        assert first.poll() is None  # the first run goes on
        # Stopped before its first update, a run saves nothing (and says so): wait for
        # the first update's metrics row, so the stop below has an update to save.
        metrics = out.with_suffix(".csv")
        wait_for(
            lambda: metrics.exists() and len(metrics.read_text().splitlines()) > 1,
            120,
            "the first update",
        )
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=60)
    assert load_checkpoint(out).counters["frames"] > 0  # the first run's save
    assert not out.with_name("o.ckpt.lock").exists()


def test_a_lock_left_by_a_killed_holder_is_taken_over(tmp_path) -> None:
    from kix_cli.runlock import OutputLockedError, lock_path, output_lock

    out = tmp_path / "x.ckpt"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom kix_cli.runlock import output_lock\n"
            f"with output_lock({str(out)!r}):\n    print('held', flush=True)\n    time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(OutputLockedError, match=f"PID {holder.pid}"), output_lock(out):
        pass
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=10)
    assert lock_path(out).exists()  # left behind by kill -9 ...
    with output_lock(out):  # ... and simply taken over
        assert lock_path(out).read_text().split()[0] == str(os.getpid())
    assert not lock_path(out).exists()


@pytest.mark.parametrize("command", ["transfer", "skills import"])
def test_transfer_and_skills_import_take_the_lock_too(tmp_path, command) -> None:
    from kix_cli.runlock import output_lock

    target = copy_run(KIX_R, tmp_path, "held.ckpt")
    before = target.read_bytes()
    if command == "transfer":
        target.unlink()
        args = ["transfer", "--skills-from", "bundled", "--frames", "64", "--out", str(target)]
    else:
        weights = tmp_path / "w"
        assert kix_in_process("skills", "export", str(KIX_R), "--out", str(weights)).returncode == 0
        args = ["skills", "import", str(weights), "--into", str(target)]
    with output_lock(target, "a test"):
        result = kix_in_process(*args)
    assert result.returncode == 1
    assert f"a test (PID {os.getpid()})" in one_line(result)
    assert (target.read_bytes() == before) if command != "transfer" else not target.exists()


# --- 3. concurrent writers of one file ------------------------------------------------

_SAVE_LOOP = """
import sys
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from kix_cli.plots import _save
fig, ax = plt.subplots()
ax.plot([0, 1], [int(sys.argv[2]), 1])
for _ in range(int(sys.argv[3])):
    _save(fig, sys.argv[1])
"""


@pytest.mark.slow  # ~5 s: two processes racing 40 saves each
def test_two_processes_saving_one_plot_in_a_loop_never_fail(tmp_path) -> None:
    target = tmp_path / "same.png"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _SAVE_LOOP, str(target), str(i), "40"],
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
    assert target.read_bytes().startswith(b"\x89PNG")
    assert [p.name for p in tmp_path.iterdir()] == ["same.png"]  # no temporaries left


@pytest.mark.parametrize("step", ["write", "fsync", "replace"])
def test_a_write_failing_at_any_step_leaves_the_old_file(tmp_path, monkeypatch, step) -> None:
    from kix_registry import weights

    target = tmp_path / "w.safetensors"
    target.write_bytes(b"old")

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device")

    def write(handle) -> None:
        handle.write(b"new")
        if step == "write":
            fail()

    if step != "write":
        monkeypatch.setattr(weights.os, step, fail)
    with pytest.raises(OSError, match="No space"):
        weights.atomic_write(target, write)
    monkeypatch.undo()
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["w.safetensors"]


# --- 4. metrics rows are never duplicated ---------------------------------------------


def test_a_new_run_starts_a_new_metrics_file(tmp_path) -> None:
    out = tmp_path / "n.ckpt"
    out.with_suffix(".csv").write_text(
        "wall_s,stage,frames,metric,value\n1.0,base,999999,charts/stale,1\n"
    )
    result = kix_in_process("train", *BASE, "--frames", "256", "--out", str(out))
    assert result.returncode == 0, result.stderr
    rows = metric_rows(out.with_suffix(".csv"))
    assert rows and all(row["metric"] != "charts/stale" for row in rows)
    assert max(int(row["frames"]) for row in rows) == 256


def test_resume_drops_metrics_rows_past_the_checkpoint(base_run, tmp_path) -> None:
    run = copy_run(base_run, tmp_path)
    frames = load_checkpoint(run).counters["frames"]
    # What a crash after the last save leaves: rows the resumed run will log again,
    # and a row cut off in the middle.
    with run.with_suffix(".csv").open("a") as handle:
        handle.write(f"9.9,base,{frames + 256},charts/fps,1\n9.9,base,{frames + 512},char")
    result = kix_in_process("train", "--resume", str(run), "--frames", "512")
    assert result.returncode == 0, result.stderr
    rows = metric_rows(run.with_suffix(".csv"))
    keys = [(row["stage"], row["frames"], row["metric"]) for row in rows]
    assert len(keys) == len(set(keys)), "duplicated rows"
    assert {int(row["frames"]) for row in rows} == {frames, 512}
    assert all(row["value"] != "1" or row["wall_s"] != "9.9" for row in rows)


def test_kill_9_loses_at_most_the_work_since_the_last_save(tmp_path) -> None:
    out = tmp_path / "k.ckpt"
    trainer = popen_kix(
        "train",
        "--agent",
        "base",
        "--envs",
        "2",
        "--save-every",
        "1",
        "--frames",
        "100000000",
        "--out",
        str(out),
    )
    try:
        wait_for(out.exists, 60, "the first save")
        time.sleep(1.5)  # more rows and saves, then a kill mid-run
    finally:
        trainer.send_signal(signal.SIGKILL)
        trainer.communicate(timeout=30)
    saved = load_checkpoint(out).counters["frames"]
    assert saved > 0
    result = kix_in_process("train", "--resume", str(out), "--frames", str(saved + 256))
    assert result.returncode == 0, result.stderr
    rows = metric_rows(out.with_suffix(".csv"))
    keys = [(row["stage"], row["frames"], row["metric"]) for row in rows]
    assert len(keys) == len(set(keys)), "a frame count logged twice"
    assert max(int(row["frames"]) for row in rows) == saved + 256


# --- 5. a run that fails to start writes nothing ----------------------------------------


def test_a_run_failing_before_its_first_update_writes_nothing(tmp_path, monkeypatch) -> None:
    from kix_cli.learning.config import make_config
    from kix_cli.training import TrainingRun, stages

    out = tmp_path / "f.ckpt"
    run = TrainingRun(make_config("declared", agent="base", envs=1), out)

    def broken(run: TrainingRun) -> None:
        raise RuntimeError("the environment failed")

    monkeypatch.setattr(stages, "run_base", broken)
    with pytest.raises(RuntimeError):
        run.run()
    assert list(tmp_path.iterdir()) == []


def test_a_refused_start_leaves_nothing_and_the_rerun_works(tmp_path) -> None:
    out = tmp_path / "out" / "cp.ckpt"
    bad = kix_in_process(
        "train", *BASE, "--env", "CartPole-v1", "--frames", "64", "--out", str(out)
    )
    assert bad.returncode == 2 and "not a MiniGrid environment" in one_line(bad)
    assert list(out.parent.iterdir()) == []
    good = kix_in_process("train", *BASE, "--frames", "64", "--out", str(out))
    assert good.returncode == 0, good.stderr


# --- 6. temporaries of crashed writes are cleaned up -----------------------------------

_CRASHING_WRITE = """
import os, signal, sys, time
from kix_registry.weights import atomic_write

def write(handle):
    handle.write(b"half")
    handle.flush()
    if sys.argv[2] == "crash":
        os.kill(os.getpid(), signal.SIGKILL)
    print("writing", flush=True)
    time.sleep(60)

atomic_write(sys.argv[1], write)
"""


def test_the_next_save_removes_temporaries_of_crashed_saves_only(tmp_path) -> None:
    from kix_registry.weights import atomic_write_bytes

    target = tmp_path / "x.ckpt"
    live = subprocess.Popen(
        [sys.executable, "-c", _CRASHING_WRITE, str(target), "hold"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert live.stdout.readline().strip() == "writing"
        (writing,) = tmp_path.glob(".x.ckpt.*.tmp")
        crashed = subprocess.run(
            [sys.executable, "-c", _CRASHING_WRITE, str(target), "crash"], timeout=60
        )
        assert crashed.returncode == -signal.SIGKILL
        assert len(list(tmp_path.glob(".x.ckpt.*.tmp"))) == 2  # the crash left its own
        atomic_write_bytes(target, b"new")
        assert target.read_bytes() == b"new"
        assert list(tmp_path.glob(".x.ckpt.*.tmp")) == [writing]  # the live write is kept
    finally:
        live.kill()
        live.wait(timeout=10)


# --- 7. rollout actors die with the trainer ---------------------------------------------


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _running(pid: int, name: bytes) -> list[int]:
    """The descendants of ``pid`` whose command line holds ``name`` (Ray names its
    worker processes after what they run)."""
    found = []
    for child in _descendants(pid):
        try:
            command = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if name in command:
            found.append(child)
    return found


def _actors(pid: int) -> list[int]:
    """The Ray rollout actors among ``pid``'s descendants."""
    return _running(pid, b"_ShareActor")


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not LINUX, reason="reads /proc")
@pytest.mark.parametrize(
    "mode",
    [
        pytest.param(["--rollout-workers", "2"], marks=pytest.mark.slow),  # ~35 s
        pytest.param(["--overlap-rollouts"], marks=pytest.mark.slow),  # ~17 s
    ],
)
def test_rollout_processes_exit_when_the_trainer_is_killed(tmp_path, mode) -> None:
    pytest.importorskip("ray", reason="rollout actors run on Ray")
    trainer = popen_kix(
        "train", *BASE, *mode, "--frames", "100000000", "--out", str(tmp_path / "k.ckpt")
    )
    try:
        wait_for(lambda: _actors(trainer.pid), 90, "the rollout actor")
        (actor,) = _actors(trainer.pid)
        time.sleep(0.5)  # let it get busy collecting
        trainer.send_signal(signal.SIGKILL)
        # The Ray instance the run started shares its fate, and its actors with it.
        wait_for(lambda: not _alive(actor), 10, f"rollout actor {actor} to exit")
    finally:
        trainer.kill()
        trainer.communicate(timeout=30)


@pytest.mark.skipif(not LINUX, reason="reads /proc")
@pytest.mark.parametrize(
    "how",
    [pytest.param(signal.SIGTERM, marks=pytest.mark.slow), signal.SIGKILL],  # ~12 s each
)
def test_evaluation_workers_exit_when_kix_eval_is_stopped(how) -> None:
    """A stopped `kix eval --workers 2` must not leave its worker processes computing
    episodes nobody will read (they used to run on, orphaned, to the end)."""
    evaluation = popen_kix("eval", "--task", "0", "--ckpt", "base-task0", "--episodes",
                           "400", "--workers", "2")  # fmt: skip
    try:
        wait_for(lambda: len(_descendants(evaluation.pid)) >= 2, 60, "the evaluation workers")
        time.sleep(3.0)  # let them get busy with episodes
        workers = _descendants(evaluation.pid)
        evaluation.send_signal(how)
        wait_for(lambda: not any(_alive(w) for w in workers), 15, "the workers to exit")
    finally:
        evaluation.kill()
        evaluation.communicate(timeout=30)


# --- 8. --frames bounds every run: no skill can ever apply -> refused up front -----------


def test_an_env_where_no_skill_can_apply_is_refused_not_hung(tmp_path) -> None:
    result = kix_in_process(
        "train", "--agent", "kix-r", "--skills-from", "bundled", "--env", "MiniGrid-Empty-5x5-v0",
        "--frames", "64", "--envs", "1", "--out", str(tmp_path / "e.ckpt"),
    )  # fmt: skip
    assert result.returncode == 2
    assert "no kix-r skill can ever apply" in one_line(result)
    assert list(tmp_path.iterdir()) == []


# --- 9 and 10. plugin faults --------------------------------------------------------------


def _exiting_plugin(root: Path, at: str) -> dict:
    """A plugin distribution that calls sys.exit(7) at import or in its hook."""
    body = (
        "import sys\nsys.exit(7)\n"
        if at == "import"
        else "from kix_registry import hookimpl\n\n@hookimpl\ndef register_skills(register):\n"
        "    raise SystemExit(7)\n"
    )
    write_dist(
        root, "kix-skill-exits", {"exits": "kix_exits_plugin"}, {"kix_exits_plugin.py": body}
    )
    return {"PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}


@pytest.mark.parametrize("at", ["import", "hook"])
def test_a_plugin_calling_sys_exit_is_reported_and_skipped(tmp_path, at) -> None:
    from kix_registry.manager import discover

    env = _exiting_plugin(tmp_path, at)
    listed = kix("skills", "list", env=env)
    assert listed.returncode == 0, listed.stderr
    assert "kix-skill-exits" in listed.stderr and "SystemExit" in listed.stderr
    sys.path.insert(0, str(tmp_path))
    try:
        registry = discover()
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("kix_exits_plugin", None)
    (problem,) = registry.problems
    assert (problem.plugin, problem.distribution) == ("exits", "kix-skill-exits")


WARNED = {
    "eval": lambda d: ["eval", "--ckpt", str(KIX_R), "--episodes", "1", "--workers", "1"],
    # These two are refused afterwards for their environment, but warn first.
    "train": lambda d: ["train", "--env", "MiniGrid-Empty-5x5-v0", "--out", str(d / "n.ckpt")],
    "transfer": lambda d: [
        *["transfer", "--skills-from", "bundled", "--env", "MiniGrid-Empty-5x5-v0", "--out"],
        str(d / "n.ckpt"),
    ],
}


@pytest.mark.parametrize("command", list(WARNED))
def test_train_eval_and_transfer_warn_about_a_broken_plugin(tmp_path, command) -> None:
    env = _exiting_plugin(tmp_path, "import")
    result = kix_in_process(*WARNED[command](tmp_path), env=env)
    assert result.returncode == (0 if command == "eval" else 2), result.stderr
    warning = "skipped plugin 'exits' from kix-skill-exits (import-error): SystemExit: 7"
    assert warning in result.stderr.splitlines()[0]


def _broken_open(root: Path) -> dict:
    """The built-in 'open' deselected, and a broken plugin that would provide it."""
    write_dist(
        root,
        "kix-skill-open2",
        {"open": "kix_open2_plugin"},
        {"kix_open2_plugin.py": "import kix_no_such_module_anywhere\n"},
    )
    only = "reach,open-with-key,reveal,pickup,drop,kix-skill-open2"
    return {
        "PYTHONPATH": f"{root}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
        "KIX_PLUGINS": only,
    }


FROM_KIX_R = ["--skills-from", str(KIX_R), "--frames", "64"]
NEEDS_OPEN = {
    "eval": lambda d: ["eval", "--ckpt", str(KIX_R), "--episodes", "1", "--workers", "1"],
    "resume": lambda d: ["train", "--resume", str(copy_run(KIX_R, d)), "--frames", "64"],
    "skills-from": lambda d: ["train", *FROM_KIX_R, "--out", str(d / "s.ckpt")],
    "transfer": lambda d: ["transfer", *FROM_KIX_R, "--out", str(d / "t.ckpt")],
}


@pytest.mark.parametrize("command", list(NEEDS_OPEN))
def test_a_needed_skill_whose_plugin_failed_names_the_import_error(tmp_path, command) -> None:
    env = _broken_open(tmp_path)
    result = kix_in_process(*NEEDS_OPEN[command](tmp_path), env=env)
    assert result.returncode == 1, result.stderr
    line = result.stderr.strip().splitlines()[-1]  # after the warning about the plugin
    assert "'open', which is not installed" in line and "kix_no_such_module_anywhere" in line
    assert "state_dict" not in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "s.ckpt").exists() and not (tmp_path / "t.ckpt").exists()


def test_a_plugin_duplicating_a_builtin_is_one_line_in_eval_and_train(tmp_path) -> None:
    write_builtin_duplicate(tmp_path)
    env = {"PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    for command in (
        ["eval", "--ckpt", str(KIX_R), "--episodes", "1", "--workers", "1"],
        ["train", "--agent", "kix-r", "--frames", "64", "--out", str(tmp_path / "d.ckpt")],
    ):
        result = kix_in_process(*command, env=env)
        assert result.returncode == 1
        assert "registered by both" in one_line(result) and "kix-skill-myopen" in result.stderr


# --- 11. one clear line, exit 2 --------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["train", *BASE, "--seed", "-1"], "--seed must be between 0 and 2147483647, got -1"),
        (["train", *BASE, "--seed", "99999999999999999999"], "--seed must be between 0 and"),
        (["train", *BASE, "--seed", "4294967295"], "--seed must be between 0 and"),  # + updates
        (["train", *BASE, "--env", "CartPole-v1"], "--env CartPole-v1 is not a MiniGrid"),
        (["transfer", "--skills-from", "bundled", "--agent", "base"], "--agent must be one of"),
        (["transfer", "--skills-from", "bundled", "--seed", "-3"], "--seed must be between"),
    ],
)
def test_bad_values_are_one_line_usage_errors(args, expected, tmp_path) -> None:
    # In this process: a real process's exit 2 is tests/test_cli.py's.
    result = kix_in_process(*args, "--out", str(tmp_path / "x.ckpt"))
    assert result.returncode == 2
    assert expected in one_line(result)
    assert list(tmp_path.iterdir()) == []


def _unwritable(tmp_path: Path, how: str) -> Path:
    """A folder kix cannot write in."""
    if how == "read-only":
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o500)
        return folder
    if how == "parent-is-a-file":
        (tmp_path / "file").write_text("")
        return tmp_path / "file" / "sub"
    return Path("/proc")  # not writable, even by root


WRITERS = {
    "train": lambda d: ["train", *BASE, "--frames", "64", "--out", str(d / "x.ckpt")],
    "transfer": lambda d: ["transfer", "--skills-from", "bundled", "--out", str(d / "x.ckpt")],
    "export": lambda d: ["skills", "export", str(KIX_R), "--out", str(d / "w")],
    "eval --plot": lambda d: [
        "eval",
        "--ckpt",
        "planner",
        "--env",
        "1dlhb",
        "--episodes",
        "1",
        "--plot",
        str(d / "p.png"),
    ],  # fmt: skip
}


@pytest.mark.parametrize("how", ["read-only", "parent-is-a-file", "proc"])
@pytest.mark.parametrize("command", list(WRITERS))
def test_an_unwritable_output_is_one_line_before_any_work(tmp_path, command, how) -> None:
    if how == "read-only" and ROOT:
        pytest.skip("root writes into read-only folders")
    if how == "proc" and not LINUX:
        pytest.skip("needs /proc")
    folder = _unwritable(tmp_path, how)
    try:
        result = kix_in_process(*WRITERS[command](folder))
    finally:
        if how == "read-only":
            folder.chmod(0o700)
    assert result.returncode == 2
    assert "choose another" in one_line(result)


@pytest.mark.skipif(ROOT, reason="root reads unreadable files")
def test_an_unreadable_skills_from_is_one_line(tmp_path) -> None:
    source = copy_run(KIX_R, tmp_path, "u.ckpt")
    source.chmod(0)
    result = kix_in_process(
        "transfer", "--skills-from", str(source), "--out", str(tmp_path / "t.ckpt")
    )
    assert result.returncode == 1
    assert "cannot read it" in one_line(result)


def test_an_unknown_agent_in_a_checkpoint_is_refused_by_eval_and_resume(tmp_path) -> None:
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(KIX_R), framework="pt") as handle:
        metadata = {**handle.metadata(), "kix.agent": "foo"}
        tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    edited = tmp_path / "foo.ckpt"
    save_file(tensors, str(edited), metadata=metadata)
    before = edited.read_bytes()
    for command in (
        ["eval", "--ckpt", str(edited), "--episodes", "1", "--workers", "1"],
        ["train", "--resume", str(edited), "--frames", "64"],
    ):
        result = kix_in_process(*command)
        assert result.returncode == 1
        assert "kix.agent is 'foo'" in one_line(result)
    assert edited.read_bytes() == before  # resume did not rewrite it as kix-r


# --- 12. wrong-shape tensors name the tensor, the module and both shapes -------------------


def _reshaped(source: Path, out: Path, module: str) -> tuple[Path, str]:
    ckpt = load_checkpoint(source)
    state = ckpt.modules[module]
    name = sorted(k for k in state if k.endswith("weight"))[-1]
    state[name] = torch.zeros(*state[name].shape[:-1], state[name].shape[-1] + 1)
    save_checkpoint(out, ckpt)
    return out, name


def test_a_wrong_shape_tensor_is_named_with_both_shapes(tmp_path, base_run) -> None:
    ckpt, name = _reshaped(KIX_R, tmp_path / "m.ckpt", "meta")
    result = kix_in_process("eval", "--ckpt", str(ckpt), "--episodes", "1", "--workers", "1")
    line = one_line(result)
    assert result.returncode == 1 and "the meta-policy" in line and repr(name) in line
    assert "has shape [" in line and "expected [" in line
    run, name = _reshaped(base_run, tmp_path / "b.ckpt", "base")
    resumed = kix_in_process("train", "--resume", str(run), "--frames", "512")
    line = one_line(resumed)
    assert "module 'base'" in line and repr(name) in line and "expected [" in line


# --- 13. export writes every file or none -------------------------------------------------


def test_export_is_all_or_nothing(tmp_path) -> None:
    last = load_checkpoint(KIX_R).skill_names()[-1]
    ckpt, _ = _reshaped(KIX_R, tmp_path / "bad.ckpt", f"skill/{last}")
    out = tmp_path / "weights"
    result = kix_in_process("skills", "export", str(ckpt), "--out", str(out))
    assert result.returncode == 1
    line = one_line(result)
    assert f"skill {last!r}" in line and "nothing was written" in line
    assert "has shape [" in line and "expected [" in line  # the tensor, both shapes
    assert not out.exists()  # not the skills before it, a staging folder, nor --out itself


# --- 14. --resume refuses flags that contradict the checkpoint ----------------------------


def test_resume_refuses_contradicting_flags_listing_them(base_run, tmp_path) -> None:
    run = copy_run(base_run, tmp_path)
    before = run.read_bytes()
    result = kix_in_process(
        "train", "--resume", str(run), "--frames", "512", "--agent", "kix-r", "--envs", "8",
        "--seed", "0", "--env", "1dlhb",
    )  # fmt: skip
    assert result.returncode == 2
    line = one_line(result)
    assert "--agent kix-r (checkpoint: base)" in line and "--envs 8 (checkpoint: 2)" in line
    assert "--seed" not in line and "--env 1dlhb" not in line  # these agree
    assert run.read_bytes() == before


# --- Round two ------------------------------------------------------------------------------
# --- R1. "saved" only for a file that is there ----------------------------------------------


@pytest.mark.parametrize("frames", ["100", "256"])
def test_a_resume_asking_for_no_more_frames_is_refused_writing_nothing(
    base_run, tmp_path, frames
) -> None:
    out = tmp_path / "b.ckpt"
    args = ("train", "--resume", str(base_run), "--frames", frames, "--out", str(out))
    result = kix_in_process(*args)
    code = result.returncode
    line = one_line(result)
    assert code == 2
    assert f"already has 256 frames; --frames {int(frames):,} asks for no more" in line
    assert list(tmp_path.iterdir()) == []  # no b.ckpt, no b.csv, no lock


def test_saved_is_never_printed_when_no_checkpoint_was_written(
    base_run, tmp_path, monkeypatch
) -> None:
    from kix_cli.training import TrainingRun

    # Past the up-front check, a run with nothing to do still writes nothing: say so.
    monkeypatch.setattr(TrainingRun, "finished_stages", lambda self: None)
    out = tmp_path / "b.ckpt"
    result = kix_in_process(
        "train", "--resume", str(base_run), "--frames", "100", "--out", str(out)
    )
    code, err = result.returncode, result.stderr
    assert code == 1 and f"saved {out}" not in err
    assert f"nothing was left to train, so {out} was not written" in err
    assert not out.exists()


# --- R2. export: all or nothing, also when a target cannot be replaced ----------------------


def _export_folder(tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    """A folder holding an export of the base run's bundled KIX-R skills, edited so
    that a second export changes every file; and its contents."""
    out = tmp_path / "w"
    result = kix_in_process("skills", "export", str(KIX_R), "--out", str(out))
    code, err = result.returncode, result.stderr
    assert code == 0, err
    for path in out.iterdir():
        path.write_bytes(path.read_bytes() + b"old")  # not what the next export writes
    return out, {p.name: p.read_bytes() for p in out.iterdir()}


def _contents(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def test_an_export_whose_last_move_fails_puts_every_file_back(tmp_path, monkeypatch):
    out, before = _export_folder(tmp_path)
    last = out / sorted(before)[-1]
    real = os.replace

    def replace(src, dst, *args, **kwargs):
        if Path(dst) == last and ".kix-export-" in str(src):
            raise PermissionError(1, "Operation not permitted", str(src), None, str(dst))
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    result = kix_in_process("skills", "export", str(KIX_R), "--out", str(out))
    code = result.returncode
    line = one_line(result)
    assert code == 1 and f"cannot write {last.name}" in line and "nothing was written" in line
    assert _contents(out) == before  # the files moved before it have their old bytes back


@pytest.mark.skipif(not (ROOT and shutil.which("chattr")), reason="chattr +i needs root")
def test_an_export_onto_an_immutable_file_leaves_the_folder_as_it_was(tmp_path):
    out, before = _export_folder(tmp_path)
    locked = out / sorted(before)[len(before) // 2]
    if subprocess.run(["chattr", "+i", str(locked)], capture_output=True).returncode:
        pytest.skip("this filesystem has no immutable files")
    try:
        result = kix_in_process("skills", "export", str(KIX_R), "--out", str(out))
        code = result.returncode
    finally:
        subprocess.run(["chattr", "-i", str(locked)], check=True)
    assert code == 1 and locked.name in one_line(result)
    assert _contents(out) == before


def test_a_folder_in_the_way_of_an_export_is_refused_before_any_write(tmp_path):
    out, before = _export_folder(tmp_path)
    blocked = out / sorted(before)[0]
    blocked.unlink()
    blocked.mkdir()
    result = kix_in_process("skills", "export", str(KIX_R), "--out", str(out))
    code = result.returncode
    line = one_line(result)
    assert code == 2 and f"{blocked.name} is in the way" in line
    assert sorted(p.name for p in out.iterdir()) == sorted(before)
    assert all((out / n).read_bytes() == b for n, b in before.items() if n != blocked.name)


def test_a_failed_export_leaves_no_out_folder(tmp_path, monkeypatch):
    from kix_registry import weights

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(weights, "atomic_write_bytes", full)
    out = tmp_path / "a" / "b"
    result = kix_in_process("skills", "export", str(KIX_R), "--out", str(out))
    code = result.returncode
    assert code == 1 and "No space left on device" in one_line(result)
    assert list(tmp_path.iterdir()) == []  # neither b nor a, which the export made


# --- R3. staging folders of killed runs are cleaned up, live ones are not -------------------


def _held_folder(path: Path):
    """Open and flock ``path`` as a live export or card does."""
    import fcntl

    path.mkdir()
    (path / "part").write_bytes(b"x" * 100)
    fd = os.open(path, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    return fd


@pytest.mark.skipif(not LINUX, reason="flock on folders")
def test_stale_staging_folders_are_removed_by_the_next_export_and_card(tmp_path):
    out = tmp_path / "w"
    out.mkdir()
    stale, live = out / ".kix-export-dead", out / ".kix-export-live"
    stale.mkdir()
    (stale / "x.safetensors").write_bytes(b"x" * 100)  # left by kill -9: nobody holds it
    fd = _held_folder(live)
    try:
        result = kix_in_process("skills", "export", str(KIX_R), "--out", str(out))
        code, err = result.returncode, result.stderr
        assert code == 0, err
        assert not stale.exists() and (live / "part").exists()
    finally:
        os.close(fd)
    card = tmp_path / "card"
    stale, live = tmp_path / ".card.dead.tmp", tmp_path / ".card.live.tmp"
    stale.mkdir()
    fd = _held_folder(live)
    try:
        args = ("ckpt", "card", str(KIX_R), "--out", str(card), "--episodes", "0", "--no-gif")
        result = kix_in_process(*args)
        code, err = result.returncode, result.stderr
        assert code == 0, err
        assert not stale.exists() and (live / "part").exists() and card.is_dir()
    finally:
        os.close(fd)


# --- R11. a card into a folder it cannot write is refused before any evaluation -------------


def test_a_card_into_an_unwritable_empty_folder_is_refused_before_evaluating(
    tmp_path, monkeypatch
) -> None:
    from kix_cli import modelcard

    def evaluate(*args, **kwargs):
        raise AssertionError("the card evaluated before checking its --out")

    monkeypatch.setattr(modelcard, "_evaluate", evaluate)
    out = tmp_path / "card"
    out.mkdir()
    if ROOT:
        if not shutil.which("chattr") or subprocess.run(["chattr", "+i", str(out)]).returncode:
            pytest.skip("root writes into read-only folders, and chattr +i is not available")
        undo = ["chattr", "-i", str(out)]
    else:
        out.chmod(0o555)
        undo = ["chmod", "755", str(out)]
    try:
        args = ("ckpt", "card", str(KIX_R), "--out", str(out), "--episodes", "2")
        result = kix_in_process(*args)
        code = result.returncode
    finally:
        subprocess.run(undo, check=True)
    line = one_line(result)
    assert code == 2 and f"--out {out}: cannot write in {out}" in line
    assert list(out.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["card"]


# --- R7. every setting outside its range is one line, exit 2 (flags, --set, --config) -------


def _outside(valid, integer: bool) -> list:
    """Values just and far outside ``valid`` (a declared Range); non-finite ones too
    for a float setting."""
    values: list = [] if integer else [float("nan"), float("inf"), float("-inf")]
    step, far = (1, 10**9) if integer else (1e-6, 1e9)
    if valid.low is not None:
        low = int(valid.low) if integer else float(valid.low)
        values += [low - step, low - far] + ([low] if valid.low_open else [])
    if valid.high is not None:
        high = int(valid.high) if integer else float(valid.high)
        values += [high + step, high + far]
    return values


def _ranged_settings() -> dict:
    from kix_cli.learning.settings import setting_names, setting_range

    return {name: setting_range(name) for name in setting_names() if setting_range(name)}


def test_every_numeric_setting_declares_its_range() -> None:
    from kix_cli.learning.config import TrainConfig
    from kix_cli.learning.settings import coerce, setting_names

    defaults = TrainConfig().to_dict()
    ranged = _ranged_settings()
    for name in setting_names():
        group, _, sub = name.partition(".")
        value = defaults[group][sub] if sub else defaults[name]
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            assert name in ranged, f"{name} declares no range (Annotated[..., at_least(...)])"
            assert coerce(name, value) == value  # the default itself is inside


def test_out_of_range_settings_are_one_line_and_exit_2(tmp_path) -> None:
    """A deterministic sweep (bounded: a few seconds): for every setting with a declared
    range, values just and far outside it (and NaN, infinities for floats) are refused
    by ``--set`` and ``--config`` parsing; the first of each goes through ``kix train``
    itself, which must print one line and exit 2 before any work."""
    from kix_cli.learning.config import TrainConfig
    from kix_cli.learning.settings import SettingsError, parse_assignment, read_config_file

    out = str(tmp_path / "x.ckpt")
    defaults = TrainConfig().to_dict()
    toml = tmp_path / "bad.toml"
    checked = 0
    started = time.monotonic()
    for name, valid in _ranged_settings().items():
        group, _, sub = name.partition(".")
        integer = isinstance(defaults[group][sub] if sub else defaults[name], int)
        for i, value in enumerate(_outside(valid, integer)):
            text = repr(value) if isinstance(value, float) else str(value)
            text = {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity"}.get(text, text)
            with pytest.raises(SettingsError, match=rf"^{re.escape(name)} must be [^\n]*$"):
                parse_assignment(f"{name}={text}")
            # TOML spells the non-finite ones nan, inf
            written = {"NaN": "nan", "Infinity": "inf", "-Infinity": "-inf"}.get(text, text)
            toml.write_text(f"[{group}]\n{sub} = {written}\n" if sub else f"{name} = {written}\n")
            with pytest.raises(SettingsError, match=f"^--config {re.escape(str(toml))}: {name}"):
                read_config_file(toml)
            checked += 1
            if i == 0:
                result = kix_in_process("train", "--agent", "base", "--set",
                                        f"{name}={text}", "--out", out)  # fmt: skip
                code = result.returncode
                line = one_line(result)
                assert code == 2 and line.startswith(f"error: {name} must be"), (name, line)
    result = kix_in_process("train", "--config", str(toml), "--out", out)
    code = result.returncode
    assert code == 2 and f"--config {toml}: " in one_line(result)
    assert checked > 60 and not (tmp_path / "x.ckpt").exists()
    assert time.monotonic() - started < 30  # refusals come before any work


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--rollout-workers", "3", "--envs", "2"], "rollout_workers (3) must be at most envs (2)"),
        (["--set", "rollout_workers=5"], "rollout_workers (5) must be at most envs (2)"),
        (["--interaction-cost", "-1"], "Invalid value"),  # typer's own range check
    ],
)
def test_flags_are_range_checked_like_settings(tmp_path, args, expected) -> None:
    argv = ["train", "--agent", "base", "--envs", "2", *args, "--out", str(tmp_path / "x.ckpt")]
    if expected == "Invalid value":  # typer's usage panel: exit 2, no traceback
        result = kix_in_process(*argv)
        assert result.returncode == 2 and expected in result.stderr
        assert "Traceback" not in result.stderr
        return
    result = kix_in_process(*argv)
    code = result.returncode
    assert code == 2 and expected in one_line(result)
    assert list(tmp_path.iterdir()) == []


def test_the_api_checks_ranges_too() -> None:
    from kix_cli.api import make_train_config
    from kix_cli.learning.settings import SettingsError

    with pytest.raises(SettingsError, match="meta_ppo.epochs must be at least 1, got 0"):
        make_train_config(meta_ppo={"epochs": 0})
    with pytest.raises(SettingsError, match="envs must be at least 1, got -3"):
        make_train_config(envs=-3)


# --- R8. a non-MiniGrid environment is one line in every command that plays episodes --------


@pytest.mark.parametrize(
    "args",
    [
        ["eval", "--env", "CartPole-v1", "--ckpt", "kix-r-1dlhb", "--episodes", "1"],
        ["render", "--env", "CartPole-v1", "--out", "{tmp}/r.gif"],
        ["plan", "--env", "CartPole-v1", "--episodes", "1"],
        ["ckpt", "card", "kix-r-1dlhb", "--tasks", "CartPole-v1", "--out", "{tmp}/card"],
        ["train", "--agent", "base", "--env", "CartPole-v1", "--out", "{tmp}/x.ckpt"],
    ],
    ids=["eval", "render", "plan", "card", "train"],
)
def test_a_non_minigrid_env_is_one_line_everywhere(tmp_path, args) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    result = kix_in_process(*argv)
    code = result.returncode
    line = one_line(result)
    assert code == 2 and "CartPole-v1 is not a MiniGrid environment" in line
    assert list(tmp_path.iterdir()) == []


# --- R9. a full disk is one line; a failing TensorBoard writer warns once --------------------


def _full_disk_at_checkpoints(monkeypatch) -> None:
    """Checkpoint writes run out of space part way through the data (ENOSPC)."""
    import errno

    from kix_registry.weights import atomic_write

    from kix_cli import checkpoint

    def full(path, data):
        def write(handle):
            handle.write(data[:100])
            raise OSError(errno.ENOSPC, "No space left on device")

        atomic_write(path, write)

    monkeypatch.setattr(checkpoint, "atomic_write_bytes", full)


def test_a_full_disk_is_one_line_and_the_last_checkpoint_stays(
    base_run, tmp_path, monkeypatch
) -> None:
    _full_disk_at_checkpoints(monkeypatch)
    new = tmp_path / "new.ckpt"
    result = kix_in_process("train", *BASE, "--frames", "128", "--out", str(new))
    code, err = result.returncode, result.stderr
    line = err.strip().splitlines()[-1]
    assert code == 1 and line.startswith("error: no space left on /")
    assert f"writing {new}; no checkpoint was saved" in line
    assert "Traceback" not in err and "internal error" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.csv"]  # no checkpoint, no .tmp
    run = copy_run(base_run, tmp_path)
    before = run.read_bytes()
    result = kix_in_process("train", "--resume", str(run), "--frames", "512")
    code, err = result.returncode, result.stderr
    line = err.strip().splitlines()[-1]
    assert code == 1 and f"writing {run}; the last checkpoint ({run}) is intact" in line
    assert "Traceback" not in err and "internal error" not in err
    assert run.read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_a_failing_tensorboard_writer_warns_once_and_the_run_goes_on(tmp_path, monkeypatch) -> None:
    import errno

    pytest.importorskip("tensorboard")
    from tensorboard.summary.writer import event_file_writer

    def full(self):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(event_file_writer._AsyncWriterThread, "_run", full)
    out, board = tmp_path / "t.ckpt", tmp_path / "tb"
    args = ("train", *BASE, "--frames", "256", "--out", str(out), "--tensorboard", str(board))
    result = kix_in_process(*args)
    code, err = result.returncode, result.stderr
    assert code == 0, err
    assert err.count("warning: TensorBoard events stopped: No space left on device") == 1
    assert "Traceback" not in err and "Exception in thread" not in err
    assert load_checkpoint(out).counters["frames"] >= 256 and f"saved {out}" in err
    assert metric_rows(out.with_suffix(".csv"))  # the CSV went on


# --- R4-R6, R11. SIGTERM, Ray addresses, what --backend ray does ------------------------------


def test_sigterm_right_after_the_start_is_a_clean_interrupt(tmp_path) -> None:
    """Before the run's own handler is in place (its first seconds) SIGTERM used to
    kill kix outright: no message, and the lock file left behind."""
    out = tmp_path / "s.ckpt"
    trainer = popen_kix("train", *BASE, "--frames", "100000000", "--out", str(out))
    try:
        lock = out.with_name("s.ckpt.lock")
        wait_for(lambda: lock.exists(), 60, "the lock")
        trainer.send_signal(signal.SIGTERM)
        _, err = trainer.communicate(timeout=60)
    finally:
        trainer.kill()
    assert trainer.returncode == 130, err
    assert "interrupted" in err.strip().splitlines()[-1] and "Traceback" not in err
    assert not lock.exists()


def test_an_unreachable_ray_address_is_one_line_within_its_bound(monkeypatch) -> None:
    pytest.importorskip("ray")
    monkeypatch.setenv("KIX_RAY_CONNECT_TIMEOUT", "1.5")
    for command in (
        ["eval", "--ckpt", "planner", "--env", "1dlhb", "--episodes", "1"],
        ["train", "--agent", "base", "--rollout-workers", "2", "--envs", "2"],
    ):
        started = time.monotonic()
        result = kix_in_process(*command, "--backend", "ray", "--ray-address", "127.0.0.1:1")
        code, err = result.returncode, result.stderr
        line = one_line(result)
        assert code == 1 and "cannot reach the Ray cluster at 127.0.0.1:1 within 1.5 s" in line
        assert time.monotonic() - started < 15  # the bound, plus kix's own start
    monkeypatch.setenv("KIX_RAY_CONNECT_TIMEOUT", "soon")
    result = kix_in_process("eval", "--ckpt", "planner", "--env", "1dlhb",
                            "--backend", "ray", "--ray-address", "127.0.0.1:1")  # fmt: skip
    code, err = result.returncode, result.stderr
    assert code == 1 and "KIX_RAY_CONNECT_TIMEOUT must be a number of seconds" in err


def test_the_planner_under_backend_ray_says_it_plays_here() -> None:
    pytest.importorskip("ray")
    result = kix_in_process("eval", "--ckpt", "planner", "--env", "1dlhb",
                            "--episodes", "1", "--backend", "ray")  # fmt: skip
    code, err = result.returncode, result.stderr
    assert code == 0, err
    assert "note: the planner plays its episodes in this process" in err


@pytest.mark.slow  # Ray's start and a first update take ~30 s on two cores
@pytest.mark.skipif(not LINUX, reason="Ray's signal handlers")
def test_sigterm_to_a_ray_run_saves_and_says_how_to_resume(tmp_path) -> None:
    pytest.importorskip("ray")
    out = tmp_path / "r.ckpt"
    trainer = popen_kix(
        "train", *BASE, "--rollout-workers", "2", "--frames", "100000000", "--out", str(out)
    )
    try:
        wait_for(lambda: out.with_suffix(".csv").exists(), 120, "the first update")
        trainer.send_signal(signal.SIGTERM)
        _, err = trainer.communicate(timeout=60)
    finally:
        trainer.kill()
    assert trainer.returncode == 130, err  # not 134 with a native stack dump
    assert f"continue with --resume {out}" in err.strip().splitlines()[-1]
    assert "SIGTERM received" not in err and "***" not in err
    assert load_checkpoint(out).counters["frames"] > 0


def _ray_tasks(pid: int) -> list[int]:
    """Ray worker processes running an evaluation share among ``pid``'s descendants."""
    return _running(pid, b"_ray_evaluate_share")


@pytest.mark.slow  # Ray's start takes ~20 s on two cores
@pytest.mark.skipif(not LINUX, reason="reads /proc")
def test_sigterm_to_a_ray_evaluation_is_a_clean_interrupt() -> None:
    pytest.importorskip("ray")
    evaluation = popen_kix("eval", "--task", "0", "--ckpt", "base-task0", "--episodes", "400",
                           "--workers", "2", "--backend", "ray")  # fmt: skip
    try:
        wait_for(lambda: _ray_tasks(evaluation.pid), 120, "an evaluation task")
        evaluation.send_signal(signal.SIGTERM)
        _, err = evaluation.communicate(timeout=60)
    finally:
        evaluation.kill()
    assert evaluation.returncode == 130, err  # not 134 with a native stack dump
    assert "interrupted" in err.strip().splitlines()[-1]
    assert "SIGTERM received" not in err and "***" not in err


# --- R11. one exit code for bad paths: 2, inputs and outputs alike --------------------------


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (
            [
                "train",
                "--agent",
                "kix-r",
                "--init-from",
                "{tmp}/none.ckpt",
                "--out",
                "{tmp}/a.ckpt",
            ],
            "cannot read --init-from",
        ),
        (["train", "--resume", "{tmp}/none.ckpt"], "cannot resume"),
        (
            ["transfer", "--skills-from", "{tmp}/none.ckpt", "--out", "{tmp}/t.ckpt"],
            "cannot read --skills-from",
        ),
        (["eval", "--ckpt", "{tmp}/none.ckpt", "--episodes", "1"], "no such file"),
        (["ckpt", "card", "{tmp}/none.ckpt", "--out", "{tmp}/card"], "no such file"),
        (["plot", "{tmp}/none.csv"], "no such metrics file"),
        (["skills", "export", "{tmp}/none.ckpt", "--out", "{tmp}/w"], "no such file"),
        (
            ["train", *BASE, "--tensorboard", "{tmp}/f/tb", "--out", "{tmp}/b.ckpt"],
            "--tensorboard {tmp}/f/tb: {tmp}/f is a file",
        ),
        (["train", *BASE, "--out", "{tmp}/f/b.ckpt"], "--out {tmp}/f/b.ckpt: {tmp}/f is a file"),
        (["ckpt", "card", str(KIX_R), "--out", "{tmp}/f/card"], "--out {tmp}/f/card: {tmp}/f is"),
    ],  # fmt: skip
    ids=[
        "init-from",
        "resume",
        "skills-from",
        "eval",
        "card-in",
        "plot",
        "export-in",
        "tensorboard",
        "out",
        "card-out",
    ],  # fmt: skip
)
def test_bad_paths_are_exit_2_in_every_command(tmp_path, args, expected) -> None:
    (tmp_path / "f").write_text("a file where a folder is wanted")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    result = kix_in_process(*argv)
    code = result.returncode
    line = one_line(result)
    assert code == 2 and expected.replace("{tmp}", str(tmp_path)) in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # nothing written
