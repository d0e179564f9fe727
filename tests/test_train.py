"""`kix train` end to end at test size: every agent, checkpoints, resume, refusals."""

from __future__ import annotations

import csv
import json
import math
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from kix_cli.checkpoint import load_checkpoint

TINY = ["--envs", "2", "--skill-eval-episodes", "4", "--save-every", "600"]


def kix(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "kix_cli", *args], capture_output=True, text=True, timeout=600
    )


def _metrics(path: Path) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    with path.open() as handle:
        for row in csv.DictReader(handle):
            out.setdefault(row["metric"], []).append(float(row["value"]))
    return out


@pytest.fixture(scope="module")
def kix_r_run(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("kixr") / "r.ckpt"
    result = kix(
        "train", "--agent", "kix-r", "--env", "1dlhb", "--frames", "600",
        "--pretrain-frames", "256", "--out", str(out), "--json", *TINY,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return out, json.loads(result.stdout)


def test_kix_r_runs_both_stages_and_saves_everything(kix_r_run) -> None:
    out, summary = kix_r_run
    assert set(summary) == {
        "ckpt", "agent", "env", "frames", "episodes", "success_rate", "mean_return", "wall_s"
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
    assert (
        ckpt.counters["frames"]
        == summary["frames"]
        == sum(stage["skills"].values()) + stage["meta"]
    )
    assert set(ckpt.counters["skill_success"]) == skills
    assert {"meta", "skill:reach", "skill:drop"} <= set(ckpt.optimizers)
    assert ckpt.config["agent"] == "kix-r" and ckpt.config["reference_obs"] is False


def test_losses_and_counters_move(kix_r_run) -> None:
    out, _ = kix_r_run
    metrics = _metrics(out.with_suffix(".csv"))
    for key in ("meta/losses/policy_loss", "meta/losses/value_loss", "losses/policy_loss"):
        assert metrics[key] and all(math.isfinite(v) for v in metrics[key])
    assert max(metrics["meta/losses/approx_kl"]) > 0  # the meta-policy did change
    assert max(metrics["losses/approx_kl"]) > 0  # and so did the skills
    assert metrics["charts/fps"][-1] > 0


def test_resume_continues_without_repeating_pretraining(kix_r_run, tmp_path) -> None:
    out, summary = kix_r_run
    copy = tmp_path / "r.ckpt"
    copy.write_bytes(out.read_bytes())
    before = load_checkpoint(copy)
    target = before.counters["stage_frames"]["meta"] + 500
    result = kix("train", "--resume", str(copy), "--frames", str(target), "--json")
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


def test_base_runs_and_is_reproducible(tmp_path) -> None:
    runs = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.ckpt"
        result = kix(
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
    result = kix(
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
        result = kix("train", "--resume", str(path))
        assert result.returncode != 0, kind
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and "cannot resume" in lines[0], (kind, result.stderr)
        assert (path.read_bytes() if path.exists() else None) == before, kind


def test_existing_output_is_not_overwritten(kix_r_run) -> None:
    good, _ = kix_r_run
    before = good.read_bytes()
    result = kix("train", "--agent", "base", "--out", str(good))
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
    result = kix("train", *args, "--out", str(tmp_path / "x.ckpt"))
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_fast_observations_are_the_default() -> None:
    from kix_cli.envs.fast_view import FastObservationWrapper
    from kix_cli.knowledge import ObjectViewWrapper
    from kix_cli.learning.config import make_config
    from kix_cli.train import make_task_envs

    (fast,) = make_task_envs(make_config(), 1)
    (reference,) = make_task_envs(make_config(reference_obs=True), 1)
    assert isinstance(fast, FastObservationWrapper)
    assert isinstance(reference, ObjectViewWrapper)


def test_skills_from_reuses_skills_without_pretraining(kix_r_run, tmp_path) -> None:
    source, _ = kix_r_run
    out = tmp_path / "full.ckpt"
    result = kix(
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
    result = kix(
        "train", "--agent", "kix-a", "--skills-from", str(source),
        "--out", str(tmp_path / "a.ckpt"), *TINY,
    )  # fmt: skip
    assert result.returncode == 1
    assert "holds kix-r skills" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_eval_reports_fixed_seed_episodes_reproducibly(kix_r_run) -> None:
    out, _ = kix_r_run
    args = ("eval", "--ckpt", str(out), "--episodes", "5", "--envs", "2", "--seed", "7", "--json")
    first, second = kix(*args), kix(*args)
    assert first.returncode == 0, first.stderr
    (report,) = json.loads(first.stdout)["agents"]
    assert report["episodes"] == 5 and report["agent"] == "kix-r"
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
    missing = kix("eval", "--ckpt", str(tmp_path / "none.ckpt"))
    assert missing.returncode == 1 and "no such file" in missing.stderr
    bad = kix("eval", "--ckpt", str(tmp_path / "none.ckpt"), "--task", "5")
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
    result = kix("eval", "--ckpt", str(ckpt), "--episodes", "1", "--workers", "1")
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
    result = kix("eval", "--ckpt", str(ckpt), "--episodes", "1", "--workers", "1")
    assert result.returncode == 1 and expected in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
    if alter is _three_channel_reach:  # nor can another run start from its skills
        out = tmp_path / "t.ckpt"
        transfer = kix(
            "transfer", "--skills-from", str(ckpt), "--frames", "100", "--envs", "2",
            "--out", str(out),
        )  # fmt: skip
        assert transfer.returncode != 0 and expected in transfer.stderr, transfer.stderr
        assert not out.exists()
    assert ckpt.read_bytes() == before  # nothing was overwritten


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
    result = kix(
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


def test_eval_reference_path_gives_the_same_result(kix_r_run) -> None:
    """The fast observation path is the default and changes nothing: minigrid's own
    observations with the reference Φ/Ψ give the same episodes, step for step."""
    out, _ = kix_r_run
    args = ("eval", "--ckpt", str(out), "--episodes", "4", "--envs", "2", "--json")
    fast, reference = kix(*args), kix(*args, "--reference-obs")
    assert fast.returncode == 0 and reference.returncode == 0, reference.stderr
    assert json.loads(fast.stdout) == json.loads(reference.stdout)


def test_eval_uses_the_fast_path_unless_asked(kix_r_run, monkeypatch) -> None:
    import kix_cli.train as train
    from kix_cli.envs.fast_view import FastObservationWrapper
    from kix_cli.evaluate import evaluate_checkpoint
    from kix_cli.knowledge import ObjectViewWrapper

    out, _ = kix_r_run
    made = []
    original = train.make_task_envs

    def spy(config, count):
        envs = original(config, count)
        made.append(type(envs[0]))
        return envs

    monkeypatch.setattr(train, "make_task_envs", spy)
    evaluate_checkpoint(out, episodes=1, envs=1)
    evaluate_checkpoint(out, episodes=1, envs=1, reference_obs=True)
    assert made == [FastObservationWrapper, ObjectViewWrapper]


def test_eval_planner_is_a_reference_row(kix_r_run) -> None:
    out, _ = kix_r_run
    result = kix(
        "eval", "--ckpt", "planner", "--ckpt", str(out), "--env", "1dlhb",
        "--episodes", "3", "--envs", "2", "--top-k", "2", "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    planner, agent = json.loads(result.stdout)["agents"]
    assert planner["agent"] == "planner" and planner["success_rate"] == 1.0
    assert len(planner["topk_returns"]) == 2 and planner["topk_returns"][0] > 0
    assert agent["agent"] == "kix-r" and agent["episodes"] == 3


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_plot_draws_the_training_curves(kix_r_run, tmp_path) -> None:
    out, _ = kix_r_run
    png = tmp_path / "curves.png"
    result = kix("plot", str(out), "--out", str(png))
    assert result.returncode == 0, result.stderr
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_meta_stage_logs_failed_interactions_and_in_situ_skill_success(kix_r_run) -> None:
    from kix_cli.plots import read_metrics

    out, _ = kix_r_run
    metrics = {m for stage, m in read_metrics(out.with_suffix(".csv")) if stage == "meta"}
    for prefix in ("interaction_failed/", "failed_steps/", "interaction_steps/"):
        assert any(m.startswith(f"charts/{prefix}") for m in metrics), prefix
    assert any(m.startswith("charts/skill_success/") for m in metrics)


def test_plot_refuses_a_file_that_is_not_kix_metrics(tmp_path) -> None:
    bad = tmp_path / "other.csv"
    bad.write_text("a,b\n1,2\n")
    result = kix("plot", str(bad))
    assert result.returncode == 1 and "not a kix metrics CSV" in result.stderr
    missing = kix("plot", str(tmp_path / "none.ckpt"))
    assert missing.returncode == 1 and "no such metrics file" in missing.stderr


def test_eval_plot_draws_return_profiles(tmp_path) -> None:
    png = tmp_path / "profiles.png"
    result = kix(
        "eval", "--ckpt", "planner", "--env", "1dlhb", "--episodes", "3", "--plot", str(png)
    )
    assert result.returncode == 0, result.stderr
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_eval_task_all_reports_every_task_and_draws_the_bar_chart(tmp_path) -> None:
    png = tmp_path / "tasks.png"
    result = kix(
        "eval", "--ckpt", "planner", "--task", "all", "--episodes", "2", "--json",
        "--plot", str(png),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    reports = json.loads(result.stdout)["tasks"]
    assert [r["task"] for r in reports] == [0, 1, 2, 3]
    envs = [r["env"] for r in reports]
    assert len(set(envs)) == 4 and all(r["agents"][0]["episodes"] == 2 for r in reports)
    assert png.read_bytes()[:8] == PNG_MAGIC
    single = kix("eval", "--ckpt", "planner", "--task", "2", "--episodes", "1", "--json")
    assert json.loads(single.stdout)["task"] == 2


def test_transfer_trains_a_new_meta_policy_over_frozen_skills(kix_r_run, tmp_path) -> None:
    source, _ = kix_r_run
    out = tmp_path / "t.ckpt"
    result = kix(
        "transfer", "--skills-from", str(source), "--env", "full", "--frames", "200",
        "--envs", "2", "--episodes", "2", "--out", str(out), "--json",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["env"] == "KIX/ObstructedMaze-Full-Task0-v0" and report["eval"]["episodes"] == 2
    before, after = load_checkpoint(source), load_checkpoint(out)
    assert after.extra["skills_from"] == str(source)
    for name in before.skill_names():  # the skills are bit-identical to the source
        for key, tensor in before.skill_state(name).items():
            assert torch.equal(tensor, after.skill_state(name)[key])
    assert after.counters["stage_frames"]["skills"] == {}


def test_transfer_swaps_in_one_exported_skill(kix_r_run, tmp_path) -> None:
    from kix_registry.weights import load_weights

    source, _ = kix_r_run
    exported = tmp_path / "exported"
    assert kix("skills", "export", str(source), "--out", str(exported)).returncode == 0
    swap = exported / "open.kix-r.safetensors"
    out = tmp_path / "swapped.ckpt"
    result = kix(
        "transfer", "--skills-from", "bundled", "--skill", f"open={swap}", "--frames", "100",
        "--envs", "2", "--episodes", "0", "--out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    after = load_checkpoint(out)
    for key, tensor in load_weights(swap).module.state_dict().items():
        assert torch.equal(tensor, after.skill_state("open")[key])
    bad = kix("transfer", "--skills-from", "bundled", "--skill", "open", "--out", str(out))
    assert bad.returncode == 2 and "NAME=PATH" in bad.stderr


def test_render_writes_an_annotated_gif_and_strip(kix_r_run, tmp_path) -> None:
    from PIL import Image

    out, _ = kix_r_run
    gif = tmp_path / "episode.gif"
    result = kix("render", "--env", "1dlhb", "--ckpt", str(out), "--max-steps", "12",
                 "--out", str(gif))  # fmt: skip
    assert result.returncode == 0, result.stderr
    with Image.open(gif) as image:
        assert image.n_frames >= 3  # start, some steps, the ending caption
    strip = tmp_path / "planner.png"
    result = kix("render", "--task", "1", "--ckpt", "planner", "--out", str(strip))
    assert result.returncode == 0 and "reached the goal" in result.stderr
    assert strip.read_bytes()[:8] == PNG_MAGIC


def test_render_refuses_bad_requests(tmp_path) -> None:
    both = kix("render", "--task", "1", "--env", "1dlhb", "--out", str(tmp_path / "a.gif"))
    assert both.returncode == 2 and "exactly one" in both.stderr
    suffix = kix("render", "--task", "1", "--out", str(tmp_path / "a.mp3"))
    assert suffix.returncode == 2 and ".gif or .png" in suffix.stderr
    assert not list(tmp_path.iterdir())  # nothing was written


@pytest.mark.parametrize("agent_run", ["kix_r_run", "base"])
def test_parallel_evaluation_equals_serial(agent_run, request, tmp_path) -> None:
    from kix_cli.evaluate import evaluate_checkpoint

    if agent_run == "base":
        path = tmp_path / "b.ckpt"
        trained = kix("train", "--agent", "base", "--frames", "256", "--out", str(path), *TINY)
        assert trained.returncode == 0, trained.stderr
    else:
        path, _ = request.getfixturevalue(agent_run)
    serial = evaluate_checkpoint(path, episodes=6, seed=40, envs=3, workers=1)
    parallel = evaluate_checkpoint(path, episodes=6, seed=40, envs=2, workers=2)
    assert serial.seeds == parallel.seeds == list(range(40, 46))
    assert serial.returns == parallel.returns and serial.lengths == parallel.lengths
    assert serial.summary() == parallel.summary()


def test_eval_without_ckpt_uses_the_bundled_checkpoints() -> None:
    result = kix("eval", "--env", "1dlhb", "--episodes", "2", "--workers", "1", "--json")
    assert result.returncode == 0, result.stderr
    rows = json.loads(result.stdout)["agents"]
    names = [Path(row["ckpt"]).name for row in rows]
    assert names == ["base-1dlhb.ckpt", "kix-a-1dlhb.ckpt", "kix-r-1dlhb.ckpt", "planner"]
    assert all(row["episodes"] == 2 for row in rows)


def test_bundled_task0_checkpoint_is_found_for_every_task() -> None:
    from kix_cli.eval_cli import bundled_checkpoints

    for task in ("full", "task1", "task2", "task3"):
        names = [p.name for p in bundled_checkpoints(task)]
        assert names == ["base-task0.ckpt", "kix-a-task0.ckpt", "kix-r-task0.ckpt"]


def test_explore_option_and_relation_features_can_be_turned_off(tmp_path) -> None:
    out = tmp_path / "plain.ckpt"
    result = kix(
        "train", "--agent", "kix-r", "--env", "1dlhb", "--skills-from", "bundled",
        "--frames", "300", "--no-explore-option", "--no-relation-features", "--out", str(out),
        *TINY,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    config = load_checkpoint(out).module_specs["meta"]["config"]
    assert "explore" not in config["interactions"] and not config["relation_features"]
    paper = kix(
        "train", "--agent", "kix-r", "--env", "1dlhb", "--skills-from", "bundled",
        "--frames", "100", "--preset", "paper", "--out", str(tmp_path / "paper.ckpt"), *TINY,
    )  # fmt: skip
    assert paper.returncode == 0, paper.stderr
    config = load_checkpoint(tmp_path / "paper.ckpt").module_specs["meta"]["config"]
    assert "explore" not in config["interactions"] and not config["relation_features"]
    evaluated = kix("eval", "--ckpt", str(out), "--episodes", "2", "--workers", "1", "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    assert json.loads(evaluated.stdout)["agents"][0]["episodes"] == 2
