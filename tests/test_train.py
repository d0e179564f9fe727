"""`kix train` end to end at test size: every agent, checkpoints, resume, refusals."""

from __future__ import annotations

import json
import math
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from kix_cli.checkpoint import load_checkpoint
from tests.conftest import TINY, kix_in_process, metrics, one_line


def test_kix_r_runs_both_stages_and_saves_everything(kix_r_run) -> None:
    out, summary = kix_r_run
    assert set(summary) == {
        "ckpt", "agent", "env", "frames", "pretrain_frames", "episodes", "success_rate",
        "mean_return", "wall_s",
    }  # fmt: skip
    assert summary["agent"] == "kix-r" and summary["env"] == "KIX/ObstructedMaze-1Dlhb-v0"
    ckpt = load_checkpoint(out)
    skills = {"reach", "open", "open-with-key", "reveal", "pickup", "drop"}
    assert set(ckpt.skill_names()) == skills
    assert "meta" in ckpt.modules
    assert ckpt.module_specs["meta"]["config"]["interactions"] == [
        "open", "open-with-key", "reveal", "pickup", "drop", "explore"
    ]  # fmt: skip
    stage = ckpt.counters["stage_frames"]
    assert all(stage["skills"][name] >= 256 for name in skills)
    assert stage["meta"] >= 600
    # --json's frames is what --frames bounds, the meta stage; pretraining is apart.
    assert summary["frames"] == stage["meta"] >= 600
    assert summary["pretrain_frames"] == sum(stage["skills"].values())
    assert ckpt.counters["frames"] == summary["frames"] + summary["pretrain_frames"]
    assert set(ckpt.counters["skill_success"]) == skills
    assert {"meta", "skill:reach", "skill:drop"} <= set(ckpt.optimizers)
    assert ckpt.config["agent"] == "kix-r" and ckpt.config["reference_obs"] is False


def test_losses_and_counters_move(kix_r_run) -> None:
    out, _ = kix_r_run
    logged = metrics(out.with_suffix(".csv"))
    for key in ("meta/losses/policy_loss", "meta/losses/value_loss", "losses/policy_loss"):
        assert logged[key] and all(math.isfinite(v) for v in logged[key])
    assert max(logged["meta/losses/approx_kl"]) > 0  # the meta-policy did change
    assert max(logged["losses/approx_kl"]) > 0  # and so did the skills
    assert logged["charts/SPS"][-1] > 0 and logged["charts/learning_rate"][-1] > 0
    assert "charts/episodic_return" in logged and "charts/mean_return" not in logged


def test_resume_continues_without_repeating_pretraining(kix_r_run, tmp_path) -> None:
    out, summary = kix_r_run
    copy = tmp_path / "r.ckpt"
    copy.write_bytes(out.read_bytes())
    before = load_checkpoint(copy)
    target = before.counters["stage_frames"]["meta"] + 500
    result = kix_in_process("train", "--resume", str(copy), "--frames", str(target), "--json")
    assert result.returncode == 0, result.stderr
    after = load_checkpoint(copy)
    assert after.counters["stage_frames"]["skills"] == before.counters["stage_frames"]["skills"]
    assert after.counters["stage_frames"]["meta"] >= target
    assert json.loads(result.stdout)["frames"] > summary["frames"]
    # The skills are frozen in the meta stage: bit-identical across the resumed run.
    for name in before.skill_names():
        for key, tensor in before.skill_state(name).items():
            assert torch.equal(tensor, after.skill_state(name)[key])
    changed = any(
        not torch.equal(t, after.modules["meta"][k]) for k, t in before.modules["meta"].items()
    )
    assert changed
    # The statistics windows went on from the saved ones instead of restarting empty.
    saved, resumed = before.extra["stats"], after.extra["stats"]
    assert saved["stage"] == resumed["stage"] == "meta"
    assert saved["decisions"] and saved["skill_outcomes"]
    for kind in ("decisions", "skill_outcomes"):
        for name, values in saved[kind].items():
            assert _continues(values, resumed[kind][name], saved["window"]), (kind, name)
    assert resumed["skill_outcomes"] != saved["skill_outcomes"]  # and recorded the new ones


def _continues(saved: list, resumed: list, window: int) -> bool:
    """``resumed`` is ``saved`` with newer entries after it, the oldest past ``window`` dropped."""
    added = len(resumed) - len(saved)
    if len(resumed) < window:
        return added >= 0 and resumed[: len(saved)] == saved
    return any(resumed[: len(saved) - d] == saved[d:] for d in range(len(saved)))


def test_a_malformed_statistics_window_is_refused_naming_it() -> None:
    from kix_cli.learning.stats import RunStats

    stats = RunStats(window=3)
    for i in range(5):
        stats.add_episode(float(i), i % 2 == 0, 10 + i)
        stats.add_decision("open", i % 2 == 1, i)
    state = stats.to_dict()
    restored = RunStats(window=3)
    restored.load_dict(state)
    assert restored.summary() == stats.summary()
    assert list(restored.returns) == [2.0, 3.0, 4.0]
    with pytest.raises(ValueError, match="malformed statistics window"):
        restored.load_dict({**state, "lengths": ["ten"]})
    assert restored.summary() == stats.summary()  # left as it was


def test_base_runs_and_is_reproducible(tmp_path) -> None:
    runs = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.ckpt"
        result = kix_in_process(
            "train", "--agent", "base", "--env", "1dlhb", "--frames", "512", "--seed", "3",
            "--out", str(out), "--json", *TINY,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        runs.append(load_checkpoint(out))
    a, b = runs
    assert set(a.modules) == {"base"} and a.counters["frames"] == 512
    for key, tensor in a.modules["base"].items():
        assert torch.equal(tensor, b.modules["base"][key]), key


def test_kix_a_has_no_reach_skill(tmp_path) -> None:
    out = tmp_path / "a.ckpt"
    result = kix_in_process(
        "train", "--agent", "kix-a", "--frames", "300", "--pretrain-frames", "256",
        "--no-mask-preconditions", "--interaction-cost", "0", "--meta-discount", "decision",
        "--out", str(out), *TINY,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    ckpt = load_checkpoint(out)
    assert ckpt.config["mask_preconditions"] is False and ckpt.config["interaction_cost"] == 0
    assert ckpt.config["meta_discount"] == "decision"
    assert "reach" not in ckpt.skill_names() and len(ckpt.skill_names()) == 5
    assert all(meta["variant"] == "kix-a" for meta in ckpt.skills.values())


def _bad_files(tmp_path: Path, good: Path) -> dict[str, Path]:
    files = {
        "missing": tmp_path / "missing.ckpt",
        "truncated": tmp_path / "truncated.ckpt",
        "pickle": tmp_path / "pickle.ckpt",
        "random": tmp_path / "random.ckpt",
    }
    data = good.read_bytes()
    files["truncated"].write_bytes(data[: len(data) // 2])
    files["pickle"].write_bytes(pickle.dumps({"weights": [1, 2, 3]}))
    files["random"].write_bytes(b"not a checkpoint at all" * 10)
    return files


def test_resume_refuses_bad_files_with_one_line(kix_r_run, tmp_path) -> None:
    good, _ = kix_r_run
    for kind, path in _bad_files(tmp_path, good).items():
        before = path.read_bytes() if path.exists() else None
        result = kix_in_process("train", "--resume", str(path))
        assert result.returncode != 0, kind
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "cannot resume" in lines[0], (kind, result.stderr)
        assert (path.read_bytes() if path.exists() else None) == before, kind


def test_existing_output_is_not_overwritten(kix_r_run) -> None:
    good, _ = kix_r_run
    before = good.read_bytes()
    result = kix_in_process("train", "--agent", "base", "--out", str(good))
    assert result.returncode == 2 and "--resume" in result.stderr
    assert good.read_bytes() == before


@pytest.mark.parametrize(
    "args, message",
    [
        (["--agent", "kix-z"], "--agent must be one of"),
        (["--stage", "half"], "--stage must be one of"),
        (["--preset", "fastest"], "--preset must be one of"),
        (["--env", "nowhere"], "nowhere"),
    ],
)
def test_bad_flags_are_one_line_usage_errors(args, message, tmp_path) -> None:
    result = kix_in_process("train", *args, "--out", str(tmp_path / "x.ckpt"))
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_fast_observations_are_the_default() -> None:
    from kix_cli.envs.catalog import make_task_envs
    from kix_cli.envs.fast_view import FastObservationWrapper
    from kix_cli.knowledge import ObjectViewWrapper
    from kix_cli.learning.config import make_config

    (fast,) = make_task_envs(make_config().env, 1)
    (reference,) = make_task_envs(make_config().env, 1, reference_obs=True)
    assert isinstance(fast, FastObservationWrapper)
    assert isinstance(reference, ObjectViewWrapper)


def test_skills_from_reuses_skills_without_pretraining(kix_r_run, tmp_path) -> None:
    source, _ = kix_r_run
    out = tmp_path / "full.ckpt"
    result = kix_in_process(
        "train", "--agent", "kix-r", "--env", "full", "--frames", "200",
        "--skills-from", str(source), "--out", str(out), *TINY,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    before, after = load_checkpoint(source), load_checkpoint(out)
    assert after.extra["skills_from"] == str(source)
    assert after.counters["stage_frames"]["skills"] == {}
    for name in before.skill_names():
        assert after.skills[name]["frames"] == before.skills[name]["frames"]
        for key, tensor in before.skill_state(name).items():
            assert torch.equal(tensor, after.skill_state(name)[key])


def test_skills_from_refuses_another_variant(kix_r_run, tmp_path) -> None:
    source, _ = kix_r_run
    result = kix_in_process(
        "train", "--agent", "kix-a", "--skills-from", str(source),
        "--out", str(tmp_path / "a.ckpt"), *TINY,
    )  # fmt: skip
    assert result.returncode == 1
    assert "holds kix-r skills" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_init_from_starts_from_every_network_under_new_settings(kix_r_run, tmp_path) -> None:
    """A warm start: the meta-policy and the skills are the source's, the new run's
    settings (another explore mode) apply, and the source's frames stay on record."""
    source, _ = kix_r_run
    out = tmp_path / "warm.ckpt"
    result = kix_in_process(
        "train", "--agent", "kix-r", "--env", "1dlhb", "--frames", "64", "--init-from",
        str(source), "--explore-mode", "revisit", "--out", str(out), *TINY,
        # Learning rate 0: the networks after training are those it started from.
        "--set", "meta_ppo.lr=0", "--set", "skill_ppo.lr=0", "--finetune-skills",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    before, after = load_checkpoint(source), load_checkpoint(out)
    assert after.extra["init_from"] == str(source)
    assert after.config["explore_mode"] == "revisit"
    assert after.counters["stage_frames"]["skills"] == {}
    assert after.counters["stage_frames"]["meta"] >= 64
    assert after.counters["inherited_meta_frames"] == before.counters["stage_frames"]["meta"] > 0
    for key, tensor in before.modules["meta"].items():
        assert torch.equal(tensor, after.modules["meta"][key])
    info = json.loads(kix_in_process("ckpt", "info", str(out), "--json").stdout)
    assert info["frames"]["meta_inherited"] == before.counters["stage_frames"]["meta"]
    for name in before.skill_names():
        for key, tensor in before.skill_state(name).items():
            assert torch.equal(tensor, after.skill_state(name)[key])


def test_init_from_refuses_a_meta_policy_of_other_features(kix_r_run, tmp_path) -> None:
    source, _ = kix_r_run
    result = kix_in_process(
        "train", "--agent", "kix-r", "--frames", "64", "--init-from", str(source),
        "--no-history-features", "--out", str(tmp_path / "w.ckpt"), *TINY,
    )  # fmt: skip
    assert result.returncode == 1
    assert "meta-policy in" in result.stderr and "does not match" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "w.ckpt").exists()


def test_ctrl_c_saves_a_resumable_checkpoint(tmp_path) -> None:
    import signal
    import time

    out = tmp_path / "interrupted.ckpt"
    # A shell running the suite in the background ignores SIGINT, and children inherit
    # that (Python then installs no KeyboardInterrupt handler); a terminal's Ctrl-C
    # reaches a foreground run with SIGINT at its default, as here.
    process = subprocess.Popen(
        [sys.executable, "-m", "kix_cli", "train", "--agent", "base", "--frames", "100000000",
         "--out", str(out), *TINY],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    csv_path = out.with_suffix(".csv")
    deadline = time.monotonic() + 120
    while not csv_path.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert csv_path.exists(), "training never logged"
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "--resume" in stderr
    ckpt = load_checkpoint(out)
    assert ckpt.counters["frames"] > 0 and "base" in ckpt.optimizers


@pytest.mark.parametrize("agent", ["kix-r", "kix-a"])
def test_skills_from_bundled_starts_from_the_shipped_weights(tmp_path, agent) -> None:
    from kix_registry.manager import discover
    from kix_registry.weights import load_weights

    out = tmp_path / "b.ckpt"
    result = kix_in_process(
        "train", "--agent", agent, "--frames", "100", "--skills-from", "bundled",
        "--out", str(out), *TINY,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    ckpt = load_checkpoint(out)
    assert ckpt.counters["stage_frames"]["skills"] == {}  # nothing was pretrained
    registry = discover()
    for name in ckpt.skill_names():
        shipped = load_weights(registry.get(name).skill.weights(agent).path).module
        for key, tensor in shipped.state_dict().items():
            assert torch.equal(tensor, ckpt.skill_state(name)[key]), (name, key)


def test_meta_stage_logs_failed_interactions_and_in_situ_skill_success(kix_r_run) -> None:
    from kix_cli.plots import read_metrics

    out, _ = kix_r_run
    metrics = {m for stage, m in read_metrics(out.with_suffix(".csv")) if stage == "meta"}
    for prefix in ("interaction_failed/", "failed_steps/", "interaction_steps/"):
        assert any(m.startswith(f"charts/{prefix}") for m in metrics), prefix
    assert any(m.startswith("charts/skill_success/") for m in metrics)


def test_explore_option_and_relation_features_can_be_turned_off(tmp_path) -> None:
    bundled = ["train", "--agent", "kix-r", "--env", "1dlhb", "--skills-from", "bundled"]
    for name, flags in (
        ("plain", ["--frames", "300", "--no-explore-option", "--no-relation-features"]),
        ("paper", ["--frames", "100", "--preset", "paper"]),
    ):
        trained = kix_in_process(*bundled, *flags, "--out", str(tmp_path / f"{name}.ckpt"), *TINY)
        assert trained.returncode == 0, trained.stderr
        config = load_checkpoint(tmp_path / f"{name}.ckpt").module_specs["meta"]["config"]
        assert "explore" not in config["interactions"] and not config["relation_features"], name
    out = tmp_path / "plain.ckpt"
    evaluated = kix_in_process(
        "eval", "--ckpt", str(out), "--episodes", "2", "--workers", "1", "--json"
    )
    assert evaluated.returncode == 0, evaluated.stderr
    assert json.loads(evaluated.stdout)["agents"][0]["episodes"] == 2


def test_print_config_round_trips_and_set_reaches_the_checkpoint(tmp_path) -> None:
    """--print-config writes TOML that --config reads back; --set and typed flags win
    over the file; the run's checkpoint holds exactly the settings chosen."""
    from kix_cli.learning.config import TrainConfig

    printed = kix_in_process(
        "train", "--env", "full", "--set", "meta_ppo.lr=1e-4", "--print-config"
    )
    assert printed.returncode == 0 and not printed.stderr.strip(), printed.stderr
    assert 'env = "KIX/ObstructedMaze-Full-Task0-v0"' in printed.stdout
    edited = printed.stdout.replace("\nenvs = 16\n", "\nenvs = 3\n")
    edited = edited.replace('agent = "kix-r"', 'agent = "base"')
    config_file = tmp_path / "run.toml"
    config_file.write_text(edited)
    from kix_cli.learning.config import make_config
    from kix_cli.learning.settings import apply_settings, read_config_file, to_toml

    read_back = apply_settings(make_config(), read_config_file(config_file))
    assert to_toml(read_back) == edited  # nothing lost on the way back
    out = tmp_path / "b.ckpt"
    result = kix_in_process(
        "train", "--config", str(config_file), "--envs", "2", "--frames", "256",
        "--set", "skill_ppo.epochs=1", "--set", "exp_size=64", "--out", str(out),
        "--save-every", "600",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    config = TrainConfig.from_dict(load_checkpoint(out).config)
    assert config.agent == "base" and config.env == "KIX/ObstructedMaze-Full-Task0-v0"
    assert config.envs == 2  # the typed flag beats the file's 3
    assert config.meta_ppo.lr == 1e-4 and config.skill_ppo.epochs == 1 and config.exp_size == 64


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("metappo.lr=1", "unknown setting 'metappo.lr': did you mean meta_ppo.lr"),
        ("envs=x", "envs takes an integer, got 'x'"),
        ("explore_mode=walk", "explore_mode must be one of step, frontier"),
        ("fail_fast=3", "fail_fast takes true or false, got 3"),
        ("envs", "--set takes KEY=VALUE"),
    ],
)
def test_bad_settings_are_refused_with_the_fix(assignment, message) -> None:
    from kix_cli.learning.settings import SettingsError, parse_assignment

    with pytest.raises(SettingsError) as refused:
        parse_assignment(assignment)
    assert message in str(refused.value)
    assert refused.value.exit_code == 2


def test_bad_settings_are_one_line_usage_errors(tmp_path) -> None:
    result = kix_in_process("train", "--set", "metappo.lr=1", "--out", str(tmp_path / "x.ckpt"))
    assert result.returncode == 2
    assert "unknown setting 'metappo.lr': did you mean meta_ppo.lr" in one_line(result)
    missing = kix_in_process("train", "--config", "no-such.toml", "--out", str(tmp_path / "x.ckpt"))
    assert missing.returncode == 2 and "--config no-such.toml: no such file" in one_line(missing)
    assert not list(tmp_path.iterdir())


def test_resume_refuses_settings_that_contradict_the_run(kix_r_run, tmp_path) -> None:
    out, _ = kix_r_run
    before = out.read_bytes()
    result = kix_in_process(
        "train", "--resume", str(out), "--set", "meta_ppo.lr=1", "--out", str(tmp_path / "r.ckpt")
    )
    assert result.returncode == 2
    assert "meta_ppo.lr=1.0 (checkpoint: " in one_line(result)
    printed = kix_in_process(
        "train", "--resume", str(out), "--set", "frames=9999", "--print-config"
    )
    assert printed.returncode == 0 and "\nframes = 9999\n" in printed.stdout  # may change
    assert out.read_bytes() == before
