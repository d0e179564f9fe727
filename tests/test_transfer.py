"""`kix transfer`: a new meta-policy over frozen skills, whole or with one swapped in."""

from __future__ import annotations

import json

import torch

from kix_cli.checkpoint import load_checkpoint
from tests.conftest import kix_in_process, one_line


def test_transfer_trains_a_new_meta_policy_over_frozen_skills(kix_r_run, tmp_path) -> None:
    source, _ = kix_r_run
    out = tmp_path / "t.ckpt"
    result = kix_in_process(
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
    assert kix_in_process("skills", "export", str(source), "--out", str(exported)).returncode == 0
    swap = exported / "open.kix-r.safetensors"
    out = tmp_path / "swapped.ckpt"
    result = kix_in_process(
        "transfer", "--skills-from", "bundled", "--skill", f"open={swap}", "--frames", "100",
        "--envs", "2", "--episodes", "0", "--out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    after = load_checkpoint(out)
    for key, tensor in load_weights(swap).module.state_dict().items():
        assert torch.equal(tensor, after.skill_state("open")[key])
    bad = kix_in_process(
        "transfer", "--skills-from", "bundled", "--skill", "open", "--out", str(out)
    )
    assert bad.returncode == 2 and "NAME=PATH" in bad.stderr


def test_transfer_takes_a_bundled_checkpoint_by_name(tmp_path) -> None:
    """`--skills-from kix-r-task0` is the shipped Task 0 checkpoint, as in the README."""
    from kix_cli.checkpoints import BUNDLED_DIR

    out = tmp_path / "named.ckpt"
    result = kix_in_process(
        "transfer", "--skills-from", "kix-r-task0", "--env", "1dlhb", "--frames", "100",
        "--envs", "2", "--episodes", "0", "--out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    source, after = load_checkpoint(BUNDLED_DIR / "kix-r-task0.ckpt"), load_checkpoint(out)
    for name in source.skill_names():
        for key, tensor in source.skill_state(name).items():
            assert torch.equal(tensor, after.skill_state(name)[key])
    # Frames once: the skills' pretraining and the source's meta stage they were
    # fine-tuned on, not every fine-tuning frame again for each of the six skills.
    info = json.loads(kix_in_process("ckpt", "info", str(out), "--json").stdout)["frames"]
    source_info = json.loads(kix_in_process("ckpt", "info", "kix-r-task0", "--json").stdout)[
        "frames"
    ]
    assert info["pretraining_inherited"] == source_info["pretraining_inherited"]
    assert info["finetuning_inherited"] == source_info["total"] + source_info["meta_inherited"]
    assert info["in_all"] == info["total"] + source_info["in_all"]


def test_transfer_takes_set_but_not_for_what_it_sets_itself(tmp_path) -> None:
    """``--set`` reaches the new meta-policy's config (here a setting the preset turns
    on, turned off); a setting transfer decides, or one of its own flags, is refused
    in one line and nothing is written."""
    out = tmp_path / "set.ckpt"
    result = kix_in_process(
        "transfer", "--skills-from", "bundled", "--env", "1dlhb", "--frames", "100",
        "--envs", "2", "--episodes", "0", "--set", "colour_relation=false",
        "--out", str(out),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    after = load_checkpoint(out)
    assert after.config["colour_relation"] is False
    assert after.config["feasibility_head"] is True  # the rest is the preset's
    refusals = (("env=full", "--env"), ("seed=1", "--seed"), ("stage=meta", "meta stage"))
    for setting, hint in refusals:
        key = setting.split("=")[0]
        refused = kix_in_process(
            "transfer", "--skills-from", "bundled", "--set", setting,
            "--out", str(tmp_path / f"{key}.ckpt"),
        )  # fmt: skip
        assert refused.returncode == 2, refused.stderr
        assert hint in one_line(refused)
        assert not (tmp_path / f"{key}.ckpt").exists()
