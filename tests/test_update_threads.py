"""The meta update and the skills' updates side by side in two threads
(``KixTrainer``'s overlap) give the same run as one after the other, bit for bit:
every tensor of the checkpoint (networks and optimiser state), its counters and
optimiser JSON, and every metric of the CSV but the timing ones."""

from __future__ import annotations

import csv
import json
import threading
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from kix_cli.learning import kix
from tests.conftest import kix_in_process

# Metadata that records when and how fast, not what was learnt.
_TIMING_COUNTERS = ("wall_s",)
_TIMING_METRICS = ("charts/SPS",)


def _train(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, overlap: bool, *args: str):
    """Run ``kix train ARGS`` with the overlap on or off (whatever this machine's
    cores); returns the checkpoint and the names of the threads that ran skill updates."""
    monkeypatch.setattr(kix.KixTrainer, "overlap_updates", overlap)
    threads: list[str] = []
    original = kix.SkillLearner.update

    def update(self: kix.SkillLearner) -> dict[str, float]:
        threads.append(threading.current_thread().name)
        return original(self)

    monkeypatch.setattr(kix.SkillLearner, "update", update)
    out = tmp_path / f"{'on' if overlap else 'off'}.ckpt"
    result = kix_in_process("train", *args, "--out", str(out), "--save-every", "600")
    assert result.returncode == 0, result.stderr
    monkeypatch.undo()
    return out, threads


def _metadata(path: Path) -> dict[str, object]:
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata()
    counters = json.loads(metadata["kix.counters"])
    for key in _TIMING_COUNTERS:
        counters.pop(key)
    return {
        "counters": counters,
        "optimizers": json.loads(metadata["kix.optimizers"]),
        "config": json.loads(metadata["kix.config"]),
        "sha256": metadata["kix.sha256"],
    }


def _metric_rows(path: Path) -> list[tuple[str, str, str, str]]:
    """(stage, frames, metric, value) of every row but the timing ones, in file order."""
    with path.with_suffix(".csv").open() as handle:
        return [
            (row["stage"], row["frames"], row["metric"], row["value"])
            for row in csv.DictReader(handle)
            if row["metric"] not in _TIMING_METRICS
        ]


def _assert_same_run(off: Path, on: Path) -> None:
    a, b = load_file(str(off)), load_file(str(on))
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
    # The skills were fine-tuned: their optimisers' state is in the comparison.
    assert any(key.startswith("optim/skill:") for key in a)
    assert _metadata(off) == _metadata(on)
    rows = _metric_rows(off)
    assert any(metric.startswith("skill/") for _, _, metric, _ in rows)
    assert rows == _metric_rows(on)


def _ran_beside(threads: list[str]) -> bool:
    return any(name.startswith("kix-update") for name in threads)


TINY = ["--envs", "2", "--skill-eval-episodes", "4"]


def test_overlapped_updates_train_the_same_kix_r_run(tmp_path, monkeypatch) -> None:
    """Pretraining, then the meta stage fine-tuning the skills it pretrained."""
    args = ["--agent", "kix-r", "--env", "1dlhb", "--frames", "2000"]
    args += ["--pretrain-frames", "256", "--seed", "3", "--finetune-skills", *TINY]
    off, alone = _train(tmp_path, monkeypatch, False, *args)
    on, beside = _train(tmp_path, monkeypatch, True, *args)
    _assert_same_run(off, on)
    assert alone and not _ran_beside(alone)
    assert _ran_beside(beside) and len(beside) == len(alone)


def test_overlapped_updates_train_the_same_learned_run(tmp_path, monkeypatch) -> None:
    """The learned preset from the bundled skills, fine-tuned, with the feasibility
    head (fitted after PPO in the meta update's thread), over a curriculum phase."""
    args = ["--agent", "kix-r", "--env", "full", "--preset", "learned"]
    args += ["--skills-from", "bundled", "--finetune-skills", "--seed", "5", "--frames", "3000"]
    args += ["--set", 'curriculum=["1dlhb:1500"]', "--set", "feasibility_head=true", *TINY]
    off, alone = _train(tmp_path, monkeypatch, False, *args)
    on, beside = _train(tmp_path, monkeypatch, True, *args)
    _assert_same_run(off, on)
    assert alone and not _ran_beside(alone)
    assert _ran_beside(beside) and len(beside) == len(alone)
    assert any(metric == "meta/losses/feasibility_bce" for _, _, metric, _ in _metric_rows(on))


def _trainer(overlap: bool | None = True) -> kix.KixTrainer:
    """A trainer with no learners, whose ``_run_updates`` the tests below call."""
    from kix_cli.learning.rollouts import LocalRollouts

    trainer = kix.KixTrainer(None, None, {}, rollouts=LocalRollouts(lambda: None))
    trainer.overlap_updates = overlap
    return trainer


def _recorder(log: list[tuple[str, str]], name: str):
    def update() -> dict[str, float]:
        log.append((name, threading.current_thread().name))
        return {name: float(torch.get_num_threads())}

    return update


def test_updates_come_back_in_order_and_the_worker_keeps_the_thread_count() -> None:
    """Whichever thread runs an update, its logs come back in the updates' order and
    it runs on as many torch threads as the caller, also after the caller changed
    the count (the worker thread stays)."""
    trainer = _trainer()
    log: list[tuple[str, str]] = []
    before = torch.get_num_threads()
    try:
        for threads in (1, 2, 1):
            torch.set_num_threads(threads)
            started = threading.Event()
            skill = _recorder(log, "a")

            def first(skill=skill, started=started) -> dict[str, float]:
                started.set()
                return skill()

            def meta(started=started) -> dict[str, float]:
                assert started.wait(30)  # the worker has taken the first skill update
                return _recorder(log, "meta")()

            results = trainer._run_updates([meta, first, _recorder(log, "b")])
            assert results == [{"meta": threads}, {"a": threads}, {"b": threads}]
    finally:
        torch.set_num_threads(before)
        trainer.close()
    assert [name for update, name in log if update == "meta"] == ["MainThread"] * 3
    assert [name for update, name in log if update == "a"] == ["kix-update_0"] * 3
    assert trainer._pool is None  # close() stopped the worker


def test_the_caller_takes_back_the_updates_the_worker_has_not_started() -> None:
    """The worker is held in the first skill update until the caller has run the
    others (from the back), so the split is known."""
    trainer = _trainer()
    log: list[tuple[str, str]] = []
    started, released = threading.Event(), threading.Event()

    def first() -> dict[str, float]:
        started.set()
        assert released.wait(30)
        return _recorder(log, "a")()

    def meta() -> dict[str, float]:
        assert started.wait(30)
        return _recorder(log, "meta")()

    def last() -> dict[str, float]:
        released.set()
        return _recorder(log, "b")()

    try:
        results = trainer._run_updates([meta, first, _recorder(log, "c"), last])
    finally:
        trainer.close()
    assert [next(iter(r)) for r in results] == ["meta", "a", "c", "b"]
    assert log == [
        ("meta", "MainThread"),
        ("b", "MainThread"),
        ("c", "MainThread"),
        ("a", "kix-update_0"),
    ]


def test_an_update_that_fails_raises_once_the_other_thread_is_done() -> None:
    """Nothing may still write parameters when the error reaches the code that saves
    the checkpoint."""
    import time

    trainer = _trainer()
    started, finished = threading.Event(), threading.Event()

    def skill() -> dict[str, float]:
        started.set()
        time.sleep(0.2)  # still running when the meta update fails
        finished.set()
        return {}

    def meta() -> dict[str, float]:
        assert started.wait(30)
        raise RuntimeError("meta update failed")

    try:
        with pytest.raises(RuntimeError, match="meta update failed"):
            trainer._run_updates([meta, skill])
        assert finished.is_set()
    finally:
        trainer.close()


def test_without_the_overlap_every_update_runs_in_the_caller(monkeypatch) -> None:
    """Off unless asked for; asked for with ``None``, off where the cores do not allow."""
    assert kix.KixTrainer.overlap_updates is False
    monkeypatch.setattr(kix, "cores_for_overlap", lambda: False)
    for overlap in (False, None):
        log: list[tuple[str, str]] = []
        trainer = _trainer(overlap)
        trainer._run_updates([_recorder(log, name) for name in ("meta", "a", "b")])
        assert log == [("meta", "MainThread"), ("a", "MainThread"), ("b", "MainThread")]
        assert trainer._pool is None


def test_the_overlap_needs_two_cores_per_torch_thread(monkeypatch) -> None:
    before = torch.get_num_threads()
    try:
        for cores, threads, overlap in ((1, 1, False), (2, 1, True), (2, 2, False), (4, 2, True)):
            monkeypatch.setattr(kix.os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
            torch.set_num_threads(threads)
            assert kix.cores_for_overlap() is overlap, (cores, threads)
    finally:
        torch.set_num_threads(before)
