"""`kix ckpt info` and `kix ckpt card`: the header shown, versions recorded, the model
card folder written whole (or not at all), and one line for every bad input."""

from __future__ import annotations

import json
import pickle
import platform
import re
import shlex
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors.torch import save

from kix_cli.checkpoint import load_checkpoint, read_checkpoint_info, save_checkpoint
from kix_cli.checkpoints import BUNDLED_DIR
from kix_cli.evaluate import evaluate_checkpoint
from kix_cli.learning.config import TrainConfig
from kix_cli.learning.settings import to_toml
from kix_cli.modelcard import card_targets, checkpoint_summary, resolve_checkpoint
from kix_cli.provenance import COMMIT, RECORDED, runtime_versions, source_commit, source_root
from tests.conftest import kix_in_process, one_line

BUNDLED = "kix-r-1dlhb"  # the smallest maze: a 2-episode evaluation takes seconds
BUNDLED_PATH = BUNDLED_DIR / f"{BUNDLED}.ckpt"
CARD_FILES = ["README.md", "config.json", "model.safetensors", "replay.gif"]
FAST = ("--episodes", "2", "--workers", "1")


def _front_matter(text: str) -> str:
    assert text.startswith("---\n"), text[:40]
    return text.split("---\n", 2)[1]


def _git_head() -> str | None:
    try:
        done = subprocess.run(
            ["git", "-C", str(source_root()), "rev-parse", "HEAD"], capture_output=True, text=True
        )
    except OSError:
        return None
    return done.stdout.strip() if done.returncode == 0 else None


# --- versions ------------------------------------------------------------------------------


def test_a_written_checkpoint_records_python_libraries_and_commit(tmp_path) -> None:
    ckpt = load_checkpoint(BUNDLED_PATH, map_optimizers=False)
    save_checkpoint(tmp_path / "fresh.ckpt", ckpt)
    versions = read_checkpoint_info(tmp_path / "fresh.ckpt")["versions"]
    assert set(RECORDED) <= set(versions)
    assert versions["python"] == platform.python_version()
    import numpy

    assert versions["numpy"] == numpy.__version__
    assert versions["torch"].split("+")[0] == torch.__version__.split("+")[0]
    for dist in ("gymnasium", "minigrid", "torch-geometric", "kix-cli", "kix-skills"):
        assert versions[dist], dist
    head = _git_head()
    if head is None:  # not a git checkout, or no git
        assert versions[COMMIT] is None
    else:
        assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?", versions[COMMIT]), versions[COMMIT]
        assert versions[COMMIT].startswith(head)
    # Recording versions changes nothing else: the copy loads as the original does.
    again = load_checkpoint(tmp_path / "fresh.ckpt", map_optimizers=False)
    assert again.config == ckpt.config and again.counters == ckpt.counters


def test_the_commit_is_none_without_git_or_outside_a_checkout(monkeypatch, tmp_path) -> None:
    import kix_cli.provenance as provenance

    try:
        source_commit.cache_clear()
        monkeypatch.setenv("PATH", str(tmp_path))  # no git to be found
        assert source_commit() is None
        source_commit.cache_clear()
        monkeypatch.setattr(provenance, "source_root", lambda: tmp_path)  # no .git there
        assert source_commit() is None
        assert runtime_versions()[COMMIT] is None
    finally:
        monkeypatch.undo()
        source_commit.cache_clear()


def test_bundled_checkpoints_still_load_and_say_what_they_did_not_record() -> None:
    summary = checkpoint_summary(BUNDLED_PATH)
    assert {"python", "numpy", COMMIT} <= set(summary["versions_not_recorded"])
    assert summary["versions"] == read_checkpoint_info(BUNDLED_PATH)["versions"]
    assert load_checkpoint(BUNDLED_PATH).agent == "kix-r"


# --- info ----------------------------------------------------------------------------------


def test_info_shows_agent_env_frames_skills_and_versions() -> None:
    result = kix_in_process("ckpt", "info", BUNDLED)
    assert result.returncode == 0, result.stderr
    info = read_checkpoint_info(BUNDLED_PATH)
    text = result.stdout
    assert "kix-r" in text and info["env"] in text
    assert f"{info['counters']['frames']:,} in this run" in text
    assert f"{info['counters']['episodes']:,} task episodes" in text
    for name in info["skills"]:
        assert name in text
    assert "95.5%" in text  # drop's success on fresh scenes, stored by the run
    assert re.search(r"python\s+│\s+not recorded", text), text
    assert re.search(r"torch\s+│\s+2\.", text)


def test_info_json_round_trips_the_header() -> None:
    result = kix_in_process("ckpt", "info", str(BUNDLED_PATH), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report == json.loads(json.dumps(checkpoint_summary(BUNDLED_PATH)))
    info = read_checkpoint_info(BUNDLED_PATH)
    assert (report["agent"], report["env"]) == (info["agent"], info["env"])
    assert report["frames"]["total"] == info["counters"]["frames"]
    assert report["frames"]["meta"] == info["counters"]["stage_frames"]["meta"]
    assert report["config"] == info["config"] and report["bundled"] is True
    skills = {s["name"]: s for s in report["skills"]}
    assert skills["reach"]["sources"] == ["checkpoint"]
    assert skills["reach"]["frames"] == info["skills"]["reach"]["frames"]
    assert skills["drop"]["success"] == pytest.approx(0.955)


def test_info_of_a_fresh_run_records_versions_and_its_own_pretraining(kix_r_run) -> None:
    out, _ = kix_r_run
    result = kix_in_process("ckpt", "info", str(out), "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["versions_not_recorded"] == []
    assert report["versions"]["python"] == platform.python_version()
    assert report["frames"]["pretraining"] > 0 and report["frames"]["meta"] > 0
    assert all("trained" in s["sources"] for s in report["skills"])
    text = kix_in_process(
        "ckpt", "info", str(out), env={"COLUMNS": "200"}
    ).stdout  # no wrapped cells
    assert "pretrained in this run" in text
    assert "not recorded" not in text


# --- card ----------------------------------------------------------------------------------


def test_card_writes_weights_config_readme_and_gif(tmp_path) -> None:
    out = tmp_path / "card"
    result = kix_in_process("ckpt", "card", BUNDLED, "--out", str(out), *FAST)
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == CARD_FILES
    assert sorted(p.name for p in tmp_path.iterdir()) == ["card"]  # no staging left

    # The weights: the checkpoint itself, loaded back by kix's own loader.
    model = out / "model.safetensors"
    assert model.read_bytes() == BUNDLED_PATH.read_bytes()
    original, copy = load_checkpoint(BUNDLED_PATH), load_checkpoint(model)
    assert copy.modules.keys() == original.modules.keys()
    for name, state in original.modules.items():
        for param, tensor in state.items():
            assert torch.equal(copy.modules[name][param], tensor), f"{name}/{param}"

    # The evaluation is the one `kix eval` makes: same function, same seeds.
    config = json.loads((out / "config.json").read_text())
    assert config["agent"] == "kix-r" and config["env"] == original.env
    assert config["config"] == original.config
    (row,) = config["evaluation"]
    expected = evaluate_checkpoint(BUNDLED_PATH, None, 2, 1_000_000, envs=2)
    assert row["episodes"] == 2 and row["env"] == original.env
    assert row["success_rate"] == expected.success_rate
    assert row["mean_return"] == pytest.approx(sum(expected.returns) / 2)

    card = (out / "README.md").read_text()
    front = _front_matter(card)
    assert "library_name: kix" in front
    for tag in ("reinforcement-learning", "minigrid", original.env):
        assert re.search(rf"^- \"?{re.escape(tag)}\"?$", front, re.M), tag
    yaml = pytest.importorskip("yaml")
    meta = yaml.safe_load(front)
    assert meta["library_name"] == "kix" and original.env in meta["tags"]
    metrics = meta["model-index"][0]["results"][0]["metrics"]
    assert metrics[0]["value"] == pytest.approx(expected.success_rate)
    low, high = expected.wilson_interval()
    assert f"{expected.success_rate:.1%} | {low:.1%} – {high:.1%}" in card
    assert "](replay.gif)" in card and "not recorded" in card
    assert (out / "replay.gif").read_bytes()[:6] == b"GIF89a"


def test_the_card_reproduce_command_rebuilds_the_config(tmp_path) -> None:
    out = tmp_path / "card"
    result = kix_in_process(
        "ckpt", "card", BUNDLED, "--out", str(out), "--episodes", "0", "--no-gif"
    )
    assert result.returncode == 0, result.stderr
    card = (out / "README.md").read_text()
    block = card.split("```sh\n", 1)[1].split("```", 1)[0]
    argv = shlex.split(block.replace("\\\n", " "))
    assert argv[:2] == ["kix", "train"]
    printed = kix_in_process(*argv[1:], "--print-config")
    assert printed.returncode == 0, printed.stderr
    stored = read_checkpoint_info(BUNDLED_PATH)["config"]
    assert printed.stdout == to_toml(TrainConfig.from_dict(stored))


def test_card_without_evaluation_or_gif_says_so(tmp_path) -> None:
    out = tmp_path / "card"
    result = kix_in_process("ckpt", "card", "base-1dlhb", "--out", str(out), "--episodes", "0")
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "README.md",
        "config.json",
        "model.safetensors",
    ]
    card = (out / "README.md").read_text()
    assert "Not evaluated" in card and "model-index" not in _front_matter(card)
    assert "No replay" in card  # BASE has no recommendations to draw
    assert json.loads((out / "config.json").read_text())["evaluation"] == []


def test_card_refuses_a_non_empty_out_unless_forced(tmp_path) -> None:
    out = tmp_path / "card"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    args = ("ckpt", "card", BUNDLED, "--out", str(out), "--episodes", "0", "--no-gif")
    refused = kix_in_process(*args)
    assert refused.returncode != 0 and "not empty" in one_line(refused)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    forced = kix_in_process(*args, "--force")
    assert forced.returncode == 0, forced.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "README.md",
        "config.json",
        "model.safetensors",
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["card"]


def test_ckpt_default_tasks_are_the_four_tasks_for_full_maze_checkpoints() -> None:
    full = read_checkpoint_info(BUNDLED_DIR / "kix-r-task0.ckpt")["env"]
    assert [task for task, _ in card_targets(full)] == [0, 1, 2, 3]
    assert card_targets("KIX/ObstructedMaze-1Dlhb-v0") == [(None, "KIX/ObstructedMaze-1Dlhb-v0")]
    assert [task for task, _ in card_targets(full, "2,0,2")] == [2, 0]
    assert resolve_checkpoint("kix-r-task0.ckpt") == BUNDLED_DIR / "kix-r-task0.ckpt"


# --- bad inputs ----------------------------------------------------------------------------


def _bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    data = BUNDLED_PATH.read_bytes()
    files = {
        "missing": (tmp_path / "none.ckpt", "no such file"),
        "noise": (tmp_path / "noise.ckpt", "not a safetensors file"),
        "truncated": (tmp_path / "half.ckpt", "truncated"),
        "pickle": (tmp_path / "run.pt", "pickle files are never loaded"),
        "foreign": (tmp_path / "other.safetensors", "not a kix run checkpoint"),
    }
    files["noise"][0].write_bytes(bytes(range(7, 256)) * 40)
    files["truncated"][0].write_bytes(data[: len(data) // 2])
    files["pickle"][0].write_bytes(pickle.dumps({"w": [1.0]}))
    files["foreign"][0].write_bytes(save({"w": torch.zeros(2)}, metadata={"format": "pt"}))
    return files


def _main(*args: str) -> tuple[int, str]:
    """``kix ARGS`` in this process (no interpreter start per bad file): (code, line)."""
    result = kix_in_process(*args)
    assert result.stdout == ""
    return result.returncode, one_line(result)


def test_bad_checkpoints_are_one_line_and_write_nothing(tmp_path) -> None:
    for kind, (path, expected) in _bad_files(tmp_path).items():
        before = sorted(p.name for p in tmp_path.iterdir())
        code, line = _main("ckpt", "info", str(path))
        assert code != 0 and expected in line, (kind, line)
        out = tmp_path / f"card-{kind}"
        code, line = _main("ckpt", "card", str(path), "--out", str(out), *FAST)
        assert code != 0 and expected in line, (kind, line)
        assert sorted(p.name for p in tmp_path.iterdir()) == before, kind
    code, line = _main("ckpt", "info", "kix-z-nowhere")
    assert code != 0 and "bundled: base-1dlhb" in line
    # As a user sees it, from a fresh process: one line, exit code 2 (a bad path).
    missing = kix_in_process(
        "ckpt", "card", str(tmp_path / "none.ckpt"), "--out", str(tmp_path / "c")
    )
    assert missing.returncode == 2 and "no such file" in one_line(missing)
    assert not (tmp_path / "c").exists()


def test_damaged_tensors_fail_the_card_and_leave_no_folder(tmp_path) -> None:
    data = bytearray(BUNDLED_PATH.read_bytes())
    length = int.from_bytes(data[:8], "little")
    data[8 + length + 5] ^= 0xFF  # the header is intact: only the checksum can tell
    damaged = tmp_path / "damaged.ckpt"
    damaged.write_bytes(bytes(data))
    assert (
        kix_in_process("ckpt", "info", str(damaged)).returncode == 0
    )  # info reads the header alone
    out = tmp_path / "cards" / "damaged"
    result = kix_in_process("ckpt", "card", str(damaged), "--out", str(out), *FAST)
    line = one_line(result)
    assert result.returncode != 0 and "does not match the recorded" in line
    assert str(damaged) in line and ".tmp" not in line  # the user's file, not the copy
    assert sorted(p.name for p in tmp_path.iterdir()) == ["damaged.ckpt"]  # staging went too


def test_an_agent_that_cannot_run_here_fails_the_card_naming_the_file(tmp_path) -> None:
    ckpt = load_checkpoint(BUNDLED_PATH)
    ckpt.modules["skill/fly"] = ckpt.modules.pop("skill/open")
    ckpt.module_specs["skill/fly"] = ckpt.module_specs.pop("skill/open")
    ckpt.skills["fly"] = {**ckpt.skills.pop("open"), "skill": "fly"}
    path = tmp_path / "fly.ckpt"
    save_checkpoint(path, ckpt)
    code, line = _main("ckpt", "card", str(path), "--out", str(tmp_path / "c"), *FAST)
    assert code == 1 and "uses skill 'fly', which is not installed" in line
    assert str(path) in line and ".tmp" not in line and "--episodes 0 --no-gif" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fly.ckpt"]


def test_card_of_a_warm_started_checkpoint_names_no_circular_source(tmp_path) -> None:
    """kix-r-task0 was warm-started from an earlier kix-r-task0: its card must not say
    to rebuild it from itself, and its config.json is a config kix train reads."""
    out = tmp_path / "card"
    result = kix_in_process(
        "ckpt", "card", "kix-r-task0", "--out", str(out), "--episodes", "0", "--no-gif"
    )
    assert result.returncode == 0, result.stderr
    card = (out / "README.md").read_text()
    block = card.split("```sh\n", 1)[1].split("```", 1)[0]
    argv = shlex.split(block.replace("\\\n", " "))
    assert argv[argv.index("--init-from") + 1] == "PARENT.ckpt"
    assert "kix-r-task0" not in block.replace("runs/kix-r-task0.ckpt", "")
    assert "`--skills-from` names" not in card  # the command has no --skills-from
    stored = read_checkpoint_info(BUNDLED_DIR / "kix-r-task0.ckpt")["config"]
    printed = kix_in_process("train", "--config", str(out / "config.json"), "--print-config")
    assert printed.returncode == 0, printed.stderr
    assert printed.stdout == to_toml(TrainConfig.from_dict(stored))
    frames = checkpoint_summary(BUNDLED_DIR / "kix-r-task0.ckpt")["frames"]
    row = "| frames: in all (each counted once; fine-tuning reuses task frames) |"
    assert f"{row} {frames['in_all']:,} |" in card


def test_card_replay_runs_to_the_end_of_its_episode(tmp_path, monkeypatch) -> None:
    """By default the replay stops where the episode ends, as the evaluation's do, not
    at a fixed 300 steps short of the environment's limit."""
    import kix_cli.modelcard as modelcard
    import kix_cli.render as render

    limits = []
    real = render.replay_kix

    def spy(path, env, seed, max_steps=None):
        limits.append(max_steps)
        return real(path, env, seed, max_steps)

    monkeypatch.setattr(render, "replay_kix", spy)
    written = modelcard.write_model_card(BUNDLED, tmp_path / "card", episodes=0)
    assert limits == [None] and "replay.gif" in written["files"]
    card = (tmp_path / "card" / "README.md").read_text()
    assert "when the replay stopped" not in card and "--max-steps" not in card
