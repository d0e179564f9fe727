"""``kix_cli.api``: the examples in docs/api.md run as written, ``evaluate`` gives what
``kix eval --json`` gives, acting step by step plays the episode ``run_episode`` plays,
``train`` writes a loadable checkpoint, and refusals are kix's one-line errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest
from kix_registry.errors import UserError

from kix_cli import api
from kix_cli.agent import AgentError
from kix_cli.checkpoint import CheckpointError, CheckpointNotFoundError, load_checkpoint
from kix_cli.learning.settings import SettingsError

DOCS = Path(__file__).resolve().parent.parent / "docs" / "api.md"
SEED = 1_000_000  # kix eval's default first seed
ONE_DLHB = "KIX/ObstructedMaze-1Dlhb-v0"


def _kix(*args: str) -> dict | list:
    """``kix ARGS --json`` run in this process: its JSON output."""
    from typer.testing import CliRunner

    from kix_cli.cli import build_app

    result = CliRunner().invoke(build_app(), [*args, "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOCS.read_text(encoding="utf-8"), re.S)


def test_the_docs_example_runs_as_written() -> None:
    example, by_action = _python_blocks()[:2]
    assert len(example.strip().splitlines()) == 5  # the five-line example
    namespace: dict = {}
    exec(compile(example, str(DOCS), "exec"), namespace)
    exec(compile(by_action, str(DOCS), "exec"), namespace)  # continues the first
    assert namespace["done"] and (namespace["term"] or namespace["trunc"])
    assert namespace["agent"].seed == 0


def test_the_docs_training_example_writes_a_loadable_checkpoint(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"api": api}
    exec(compile(_python_blocks()[2], str(DOCS), "exec"), namespace)
    ckpt = namespace["ckpt"]
    assert ckpt == Path("runs/tiny.ckpt") and ckpt.is_file()
    assert ckpt.with_suffix(".csv").is_file()
    stored = load_checkpoint(ckpt, map_optimizers=False)
    assert stored.agent == "kix-r" and stored.env == ONE_DLHB
    assert stored.config["frames"] == 600 and stored.config["envs"] == 2
    assert stored.counters["stage_frames"]["meta"] >= 600  # both stages ran
    assert set(stored.counters["skill_success"]) == set(stored.skill_names())
    agent = api.load_agent(tmp_path / ckpt)
    assert agent.agent == "kix-r" and agent.trained_on == ONE_DLHB
    with pytest.raises(FileExistsError):  # a finished run is never overwritten
        api.train(agent="kix-r", env="1dlhb", out=ckpt)


def test_training_settings_are_checked_as_kix_train_set_checks_them() -> None:
    with pytest.raises(SettingsError, match="did you mean meta_ppo.lr"):
        api.make_train_config({"metappo.lr": 1e-4})
    with pytest.raises(SettingsError, match="frames takes an integer"):
        api.make_train_config(frames="many")
    config = api.make_train_config(
        {"preset": "paper", "meta_ppo": {"lr": 2e-5}}, frames=1000, env="1dlhb"
    )
    assert config.preset == "paper" and config.meta_ppo.lr == 2e-5
    assert config.meta_ppo.entropy_coef == 1e-4  # the rest of the paper's preset
    assert config.frames == 1000 and config.env == ONE_DLHB
    assert api.make_train_config(config, seed=3).seed == 3


@pytest.fixture(scope="module")
def kix_r_eval() -> api.EvalResult:
    return api.evaluate("kix-r-1dlhb", episodes=3, seed=SEED)


@pytest.mark.parametrize("name", ["kix-r-1dlhb", "base-1dlhb"])
def test_evaluate_gives_what_kix_eval_json_gives(name, kix_r_eval) -> None:
    result = kix_r_eval if name == "kix-r-1dlhb" else api.evaluate(name, episodes=3, seed=SEED)
    path = api.resolve_checkpoint(name)
    args = ("--ckpt", str(path), "--episodes", "3", "--seed", str(SEED), "--workers", "1")
    (report,) = _kix("eval", *args)["agents"]
    assert result.ckpt == report["ckpt"] == str(path)
    for key in ("agent", "env", "episodes", "success_rate", "mean_return"):
        assert getattr(result, key) == report[key], key
    assert list(result.success_ci95) == report["success_ci95"]
    assert sorted(result.returns, reverse=True) == report["topk_returns"]
    assert sum(result.lengths) / 3 == pytest.approx(report["mean_steps"])
    assert json.loads(json.dumps(result.to_dict()))["returns"] == list(result.returns)


def test_run_episode_plays_the_episodes_evaluate_plays(kix_r_eval) -> None:
    agent = api.load_agent("kix-r-1dlhb")
    played = [agent.run_episode(api.make_env("1dlhb"), seed=SEED + i) for i in range(3)]
    assert tuple(p.episode_return for p in played) == kix_r_eval.returns
    assert tuple(p.success for p in played) == kix_r_eval.successes
    assert tuple(p.length for p in played) == kix_r_eval.lengths


@pytest.mark.parametrize("name", ["kix-r-1dlhb", "kix-a-1dlhb", "base-1dlhb"])
def test_acting_step_by_step_plays_the_episode_run_episode_plays(name) -> None:
    agent = api.load_agent(name)
    raw = gym.make(ONE_DLHB)  # without kix's observations: run_episode wraps it
    whole = agent.run_episode(raw, seed=SEED)
    assert raw.unwrapped.step_count == whole.length  # left in its final state
    env = api.make_env("1dlhb")
    obs = agent.reset(env, seed=SEED)
    actions, total = [], 0.0
    while True:
        actions.append(agent.act(obs))
        obs, reward, terminated, truncated, _ = env.step(actions[-1])
        total += reward
        if terminated or truncated:
            break
    assert tuple(actions) == whole.actions and len(actions) == whole.length
    assert total == pytest.approx(whole.episode_return)
    assert bool(terminated and reward > 0) == whole.success
    assert (whole.interactions is None) == (name == "base-1dlhb")


def test_acting_needs_a_bound_env_with_kix_observations() -> None:
    agent = api.load_agent("kix-r-1dlhb")
    with pytest.raises(AgentError, match="call agent.reset"):
        agent.act({})
    raw = gym.make(ONE_DLHB)
    with pytest.raises(api.EnvObservationError, match="wrap_env") as refused:
        agent.reset(raw)
    assert isinstance(refused.value, UserError)
    obs = agent.reset(api.wrap_env(raw), seed=1)
    assert {"image", "object_ids", "carried_id"} <= set(obs)
    assert agent.act(obs) in range(7)
    with pytest.raises(api.EnvObservationError, match="not a MiniGrid environment"):
        agent.run_episode(gym.make("CartPole-v1"))


def test_a_bad_checkpoint_is_a_one_line_kix_error(tmp_path) -> None:
    with pytest.raises(CheckpointNotFoundError, match="nor a bundled checkpoint"):
        api.load_agent("kix-r-nowhere")
    with pytest.raises(CheckpointNotFoundError):
        api.evaluate(tmp_path / "none.ckpt", episodes=1)
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError) as refused:
        api.load_agent(junk)
    assert isinstance(refused.value, UserError) and "\n" not in str(refused.value)


def test_skills_are_what_kix_skills_list_shows() -> None:
    infos = api.skills()
    listed = _kix("skills", "list")
    assert [s.name for s in infos] == [row["name"] for row in listed]
    for info, row in zip(infos, listed):
        assert (info.version, info.distribution) == (row["version"], row["distribution"])
        assert list(info.applies_to) == row["applies_to"]
        if "kix-r" in info.variants:
            weights = info.weights["kix-r"]
            assert {"source": weights.source, "trained_on": weights.trained_on,
                    "frames": weights.frames} == row["weights"]  # fmt: skip
    reach = next(s for s in infos if s.name == "reach")
    assert reach.variants == ("kix-r",) and set(reach.weights) == {"kix-r"}
    json.dumps([s.to_dict() for s in infos])  # plain values


def test_the_api_does_not_import_the_command_line() -> None:
    code = (
        "import sys, kix_cli.api as api; api.skills(); api.resolve_checkpoint('base-1dlhb'); "
        "print(sorted(m for m in sys.modules if m.startswith('kix_cli.cli')))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_train_without_ray_refuses_ray_collectors_before_writing(tmp_path, monkeypatch) -> None:
    """`rollout_workers=2` collects in Ray actors: without Ray, train says so in one
    line up front, as `kix train` does, before even creating the output folder."""
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    out = tmp_path / "runs" / "workers.ckpt"
    with pytest.raises(UserError) as refused:
        api.train(agent="base", env="1dlhb", frames=64, rollout_workers=2, out=out)
    message = str(refused.value)
    assert "\n" not in message and "--rollout-workers 2" in message and "pip install" in message
    assert not list(tmp_path.iterdir())


def _tensors(path: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(path))


def test_train_resumes_a_run_as_kix_train_resume_does(tmp_path) -> None:
    """`train(resume=CKPT, frames=N)` continues the run in CKPT under its own settings
    (only the length changes), bit for bit as `kix train --resume CKPT --frames N`."""
    from kix_cli.training import RunRequestError
    from tests.conftest import kix_in_process

    out = tmp_path / "base.ckpt"
    api.train(agent="base", env="1dlhb", frames=256, envs=2, seed=3, out=out, save_every=600)
    first = load_checkpoint(out, map_optimizers=False)
    twin = tmp_path / "twin.ckpt"
    twin.write_bytes(out.read_bytes())
    twin.with_suffix(".csv").write_bytes(out.with_suffix(".csv").read_bytes())

    assert api.train(resume=out, frames=512, save_every=600) == out
    resumed = load_checkpoint(out, map_optimizers=False)
    assert first.counters["stage_frames"]["base"] < 512 <= resumed.counters["stage_frames"]["base"]
    assert resumed.counters["frames"] > first.counters["frames"]
    assert resumed.counters["updates"] > first.counters["updates"]
    assert resumed.config == {**first.config, "frames": 512}  # seed, envs, env carried
    done = kix_in_process("train", "--resume", str(twin), "--frames", "512")
    assert done.returncode == 0, done.stderr
    mine, theirs = _tensors(out), _tensors(twin)
    assert mine.keys() == theirs.keys()
    assert all(bool((mine[k] == theirs[k]).all()) for k in mine)

    with pytest.raises(RunRequestError, match=r"contradict it: seed=4 \(checkpoint: 3\)"):
        api.train(resume=out, frames=1024, seed=4)
    with pytest.raises(RunRequestError, match="already has 512 frames; frames 512 asks"):
        api.train(resume=out, frames=512)
    with pytest.raises(FileExistsError, match="exists; --resume"):  # never over another run
        api.train(resume=out, frames=1024, out=twin)
    assert load_checkpoint(out, map_optimizers=False).counters == resumed.counters


def test_train_refuses_what_kix_train_refuses_in_its_words(tmp_path) -> None:
    """The rules of starting a run are kix train's, one line each, before any file."""
    runs = tmp_path / "runs"
    with pytest.raises(ValueError, match=r"^--out must end in \.ckpt, got "):
        api.train(agent="base", env="1dlhb", frames=64, out=runs / "base.pt")
    with pytest.raises(ValueError, match=r"^--skills-from needs a KIX agent \(kix-r or kix-a\)$"):
        api.train(agent="base", env="1dlhb", skills_from="bundled", out=runs / "base.ckpt")
    bundled = api.resolve_checkpoint("kix-r-1dlhb")
    with pytest.raises(ValueError, match="^--init-from starts a new run; it cannot be combined"):
        api.train(resume=bundled, init_from=bundled, out=runs / "kix.ckpt")
    with pytest.raises(UserError, match="contradict it: envs=3"):
        api.train(resume=bundled, envs=3, out=runs / "kix.ckpt")
    assert not tmp_path.exists() or not list(tmp_path.iterdir())
