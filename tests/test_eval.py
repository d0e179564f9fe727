"""`kix eval` at test size: fixed seeds, refusals, the reference and parallel paths,
the planner row, plots, and the bundled checkpoints."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kix_cli.checkpoint import load_checkpoint
from tests.conftest import PNG_MAGIC, TINY, kix, kix_in_process, one_line


def test_eval_reports_fixed_seed_episodes_reproducibly(kix_r_run) -> None:
    out, _ = kix_r_run
    args = ("eval", "--ckpt", str(out), "--episodes", "3", "--envs", "2", "--seed", "7", "--json")
    args = (*args, "--workers", "1")  # a pool's episodes: test_parallel_evaluation_equals_serial
    # One in a fresh process, one in this one: the same seeds give the same report.
    first, second = kix(*args), kix_in_process(*args)
    assert first.returncode == 0, first.stderr
    (report,) = json.loads(first.stdout)["agents"]
    assert report["episodes"] == 3 and report["agent"] == "kix-r"
    low, high = report["success_ci95"]
    assert 0.0 <= low <= report["success_rate"] <= high <= 1.0
    assert set(report["skill_success"]) <= {
        "reach",
        "open",
        "open-with-key",
        "reveal",
        "pickup",
        "drop",
    }
    assert json.loads(second.stdout) == json.loads(first.stdout)  # same seeds, same result


def test_eval_refuses_a_missing_checkpoint_and_a_bad_task(tmp_path) -> None:
    missing = kix_in_process("eval", "--ckpt", str(tmp_path / "none.ckpt"))
    assert missing.returncode == 2 and "no such file" in missing.stderr
    bad = kix_in_process("eval", "--ckpt", str(tmp_path / "none.ckpt"), "--task", "5")
    assert bad.returncode == 2 and "--task must be" in bad.stderr


def _altered_copy(source: Path, out: Path, alter) -> Path:
    from kix_cli.checkpoint import save_checkpoint

    ckpt = load_checkpoint(source)
    alter(ckpt)
    save_checkpoint(out, ckpt)
    return out


def _rename_skill(ckpt, old: str, new: str) -> None:
    ckpt.modules[f"skill/{new}"] = ckpt.modules.pop(f"skill/{old}")
    ckpt.module_specs[f"skill/{new}"] = ckpt.module_specs.pop(f"skill/{old}")
    ckpt.skills[new] = {**ckpt.skills.pop(old), "skill": new}
    meta = ckpt.module_specs["meta"]["config"]
    meta["interactions"] = [new if n == old else n for n in meta["interactions"]]


def test_eval_refuses_a_checkpoint_whose_skill_is_not_installed(kix_r_run, tmp_path) -> None:
    source, _ = kix_r_run
    ckpt = _altered_copy(source, tmp_path / "fly.ckpt", lambda c: _rename_skill(c, "open", "fly"))
    result = kix_in_process("eval", "--ckpt", str(ckpt), "--episodes", "1", "--workers", "1")
    assert result.returncode == 1
    assert "uses skill 'fly', which is not installed" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr


def _three_channel_reach(ckpt) -> None:
    ckpt.skills["reach"]["obs_spec"] = {**ckpt.skills["reach"]["obs_spec"], "shape": [3, 7, 7]}


def _wider_type_graphs(ckpt) -> None:
    ckpt.module_specs["meta"]["config"]["node_features"] += 1


@pytest.mark.parametrize(
    ("alter", "expected"),
    [
        (_three_channel_reach, "skill 'reach' was trained on observations with shape [3, 7, 7]"),
        (_wider_type_graphs, "the meta-policy reads"),
    ],
)
def test_a_different_observation_spec_is_refused(kix_r_run, tmp_path, alter, expected) -> None:
    source, _ = kix_r_run
    ckpt = _altered_copy(source, tmp_path / "other-obs.ckpt", alter)
    before = ckpt.read_bytes()
    result = kix_in_process("eval", "--ckpt", str(ckpt), "--episodes", "1", "--workers", "1")
    assert result.returncode == 1 and expected in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
    if alter is _three_channel_reach:  # nor can another run start from its skills
        out = tmp_path / "t.ckpt"
        transfer = kix_in_process(
            "transfer", "--skills-from", str(ckpt), "--frames", "100", "--envs", "2",
            "--out", str(out),
        )  # fmt: skip
        assert transfer.returncode != 0 and expected in transfer.stderr, transfer.stderr
        assert not out.exists()
    assert ckpt.read_bytes() == before  # nothing was overwritten


def test_eval_reference_path_gives_the_same_result(kix_r_run) -> None:
    """The fast observation path is the default and changes nothing: minigrid's own
    observations with the reference Φ/Ψ give the same episodes, step for step."""
    out, _ = kix_r_run
    # One worker, in this process: the path does not depend on the process pool (whose
    # results equal serial ones: test_parallel_evaluation_equals_serial).
    args = ("eval", "--ckpt", str(out), "--episodes", "4", "--envs", "2", "--workers", "1")
    args = (*args, "--json")
    fast, reference = kix_in_process(*args), kix_in_process(*args, "--reference-obs")
    assert fast.returncode == 0 and reference.returncode == 0, reference.stderr
    assert json.loads(fast.stdout) == json.loads(reference.stdout)


def test_eval_uses_the_fast_path_unless_asked(kix_r_run, monkeypatch) -> None:
    import kix_cli.envs.catalog as catalog
    from kix_cli.envs.fast_view import FastObservationWrapper
    from kix_cli.evaluate import evaluate_checkpoint
    from kix_cli.knowledge import ObjectViewWrapper

    out, _ = kix_r_run
    made = []
    original = catalog.make_task_envs

    def spy(env, count, reference_obs=False):
        envs = original(env, count, reference_obs)
        made.append(type(envs[0]))
        return envs

    monkeypatch.setattr(catalog, "make_task_envs", spy)
    evaluate_checkpoint(out, episodes=1, envs=1)
    evaluate_checkpoint(out, episodes=1, envs=1, reference_obs=True)
    assert made == [FastObservationWrapper, ObjectViewWrapper]


def test_eval_planner_is_a_reference_row(kix_r_run) -> None:
    out, _ = kix_r_run
    result = kix_in_process(
        "eval", "--ckpt", "planner", "--ckpt", str(out), "--env", "1dlhb",
        "--episodes", "3", "--envs", "2", "--top-k", "2", "--workers", "1", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    planner, agent = json.loads(result.stdout)["agents"]
    assert planner["agent"] == "planner" and planner["success_rate"] == 1.0
    assert len(planner["topk_returns"]) == 2 and planner["topk_returns"][0] > 0
    assert agent["agent"] == "kix-r" and agent["episodes"] == 3


def test_eval_plot_draws_return_profiles(tmp_path) -> None:
    png = tmp_path / "profiles.png"
    result = kix_in_process(
        "eval", "--ckpt", "planner", "--env", "1dlhb", "--episodes", "3", "--plot", str(png)
    )
    assert result.returncode == 0, result.stderr
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_eval_task_all_reports_every_task_and_draws_the_bar_chart(tmp_path) -> None:
    png = tmp_path / "tasks.png"
    result = kix_in_process(
        "eval", "--ckpt", "planner", "--task", "all", "--episodes", "2", "--json",
        "--plot", str(png),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    reports = json.loads(result.stdout)["tasks"]
    assert [r["task"] for r in reports] == [0, 1, 2, 3]
    envs = [r["env"] for r in reports]
    assert len(set(envs)) == 4 and all(r["agents"][0]["episodes"] == 2 for r in reports)
    assert png.read_bytes()[:8] == PNG_MAGIC
    single = kix_in_process("eval", "--ckpt", "planner", "--task", "2", "--episodes", "1", "--json")
    assert json.loads(single.stdout)["task"] == 2


@pytest.mark.parametrize(
    "agent_run",
    ["kix_r_run", pytest.param("base", marks=pytest.mark.slow)],  # a pool: ~30 s
)
def test_parallel_evaluation_equals_serial(agent_run, request, tmp_path) -> None:
    from kix_cli.evaluate import evaluate_checkpoint

    if agent_run == "base":
        path = tmp_path / "b.ckpt"
        trained = kix_in_process(
            "train", "--agent", "base", "--frames", "256", "--out", str(path), *TINY
        )
        assert trained.returncode == 0, trained.stderr
    else:
        path, _ = request.getfixturevalue(agent_run)
    serial = evaluate_checkpoint(path, episodes=4, seed=40, envs=3, workers=1)
    seen: list = []  # kix eval's progress: each episode as a worker process finishes it
    parallel = evaluate_checkpoint(
        path, episodes=4, seed=40, envs=2, workers=2, on_episode=seen.append
    )
    assert serial.seeds == parallel.seeds == list(range(40, 44))
    assert serial.returns == parallel.returns and serial.lengths == parallel.lengths
    assert serial.summary() == parallel.summary()
    by_seed = {episode.seed: episode for episode in seen}
    assert sorted(by_seed) == serial.seeds and len(seen) == len(serial.seeds)
    assert [by_seed[s].success for s in serial.seeds] == serial.successes
    assert [by_seed[s].episode_return for s in serial.seeds] == serial.returns
    assert [by_seed[s].length for s in serial.seeds] == serial.lengths


def test_parallel_evaluation_hands_out_more_shares_than_workers() -> None:
    """Each worker gets several seed ranges in turn, so one that drew short episodes
    takes the next range instead of idling; the ranges cover every episode once."""
    from kix_cli.evaluate import SHARES_PER_WORKER, worker_shares

    for episodes, workers in [(400, 2), (7, 2), (3, 4), (1000, 3), (5, 1)]:
        shares = worker_shares(episodes, workers)
        covered = [e for a, b in shares for e in range(a, b)]
        assert covered == list(range(episodes))
        expected = 1 if workers == 1 else min(episodes, workers * SHARES_PER_WORKER)
        assert len(shares) == expected
        sizes = [b - a for a, b in shares]
        assert max(sizes) - min(sizes) <= 1


def test_eval_without_ckpt_uses_the_bundled_checkpoints() -> None:
    result = kix_in_process("eval", "--env", "1dlhb", "--episodes", "2", "--workers", "1", "--json")
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)["agents"]
    names = [Path(row["ckpt"]).name for row in rows]
    assert names == ["base-1dlhb.ckpt", "kix-a-1dlhb.ckpt", "kix-r-1dlhb.ckpt", "planner"]
    assert all(row["episodes"] == 2 for row in rows)


def test_bundled_task0_checkpoint_is_found_for_every_task() -> None:
    from kix_cli.checkpoints import bundled_checkpoints

    for task in ("full", "task1", "task2", "task3"):
        names = [p.name for p in bundled_checkpoints(task)]
        assert names == [
            "base-task0.ckpt",
            "kix-a-task0-learned.ckpt",
            "kix-a-task0.ckpt",
            "kix-r-task0-learned.ckpt",
            "kix-r-task0.ckpt",
        ]


def test_eval_and_render_take_bundled_checkpoints_by_name(tmp_path) -> None:
    """`--ckpt kix-r-1dlhb` names the shipped checkpoint, as `kix ckpt info` does; a
    name that is neither a file nor bundled is one line listing the bundled ones."""
    result = kix_in_process("eval", "--ckpt", "kix-r-1dlhb", "--env", "1dlhb", "--episodes", "1",
                            "--workers", "1", "--json")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert Path(json.loads(result.stdout)["agents"][0]["ckpt"]).name == "kix-r-1dlhb.ckpt"
    strip = tmp_path / "bundled.png"
    result = kix_in_process("render", "--env", "1dlhb", "--ckpt", "kix-r-1dlhb.ckpt",
                            "--max-steps", "4", "--out", str(strip))  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert strip.read_bytes()[:8] == PNG_MAGIC
    missing = kix_in_process("eval", "--ckpt", "kix-r-nowhere", "--env", "1dlhb", "--episodes", "1")
    assert missing.returncode != 0
    lines = missing.stderr.strip().splitlines()
    assert len(lines) == 1 and "kix-r-nowhere" in lines[0] and "kix-r-task0" in lines[0]


def test_eval_uniform_meta_policy_is_the_control_row(kix_r_run) -> None:
    """``--meta-policy uniform`` plays the same checkpoint with uniform decisions: its
    JSON says so, the API gives the same numbers, and a bad name is one line."""
    from kix_cli import api

    out, _ = kix_r_run
    common = ["eval", "--ckpt", str(out), "--episodes", "3", "--envs", "3", "--workers", "1"]
    uniform = kix_in_process(*common, "--meta-policy", "uniform", "--json")
    assert uniform.returncode == 0, uniform.stderr
    (row,) = json.loads(uniform.stdout)["agents"]
    assert row["meta_policy"] == "uniform"
    same = api.evaluate(out, episodes=3, meta_policy="uniform")
    assert same.meta_policy == "uniform"
    assert sorted(same.returns, reverse=True) == pytest.approx(row["topk_returns"])
    assert api.evaluate(out, episodes=1).meta_policy == "trained"
    bad = kix_in_process(*common, "--meta-policy", "random")
    assert bad.returncode == 2 and "--meta-policy" in one_line(bad)


def test_deterministic_evaluation_is_greedy_on_the_cli_and_in_the_api():
    """``kix eval --deterministic`` and ``api.evaluate(deterministic=True)`` play the
    same greedy episodes; sampling (the default) plays others."""
    import json

    from kix_cli import api
    from tests.conftest import kix_in_process

    args = ("eval", "--ckpt", "kix-r-1dlhb", "--env", "1dlhb", "--episodes", "2", "--json")
    greedy = kix_in_process(*args, "--deterministic", "--workers", "1")
    assert greedy.returncode == 0, greedy.stderr
    (row,) = json.loads(greedy.stdout)["agents"]
    result = api.evaluate("kix-r-1dlhb", env="1dlhb", episodes=2, deterministic=True)
    assert row["mean_steps"] == sum(result.lengths) / 2
    assert row["success_rate"] == result.success_rate
    sampled = api.evaluate("kix-r-1dlhb", env="1dlhb", episodes=2)
    assert sampled.lengths != result.lengths


def test_a_deterministic_base_agent_takes_the_most_likely_action():
    import numpy as np

    from kix_cli import api
    from kix_cli.learning.flat import ImageObservation

    agent = api.load_agent("base-1dlhb", deterministic=True)
    env = api.make_env("1dlhb")
    obs = agent.reset(env, seed=3)
    for _ in range(20):
        logits = agent._forward(np.stack([ImageObservation(env).observation(obs)]))[0]
        action = agent.act(obs)
        assert action == int(np.argmax(logits[0]))
        obs, *_ = env.step(action)
