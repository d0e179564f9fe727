"""Frames counted once: pretraining, fine-tuning and meta frames kept apart."""

from __future__ import annotations

import json

from kix_cli.checkpoints import BUNDLED_DIR
from kix_cli.frames import frame_summary, inherited_finetuning, inherited_pretraining
from kix_cli.modelcard import checkpoint_summary
from kix_cli.training import bundled_skills_checkpoint
from tests.conftest import kix_in_process

# A run warm-started (--init-from) from one that fine-tuned the bundled skills for its
# whole meta stage of 1,000 frames; its counters as checkpoints before the split wrote
# them: each adopted skill's pretraining and its source's fine-tuning in one figure.
LEGACY = {
    "frames": 500,
    "stage_frames": {"skills": {}, "meta": 500, "base": 0},
    "inherited_meta_frames": 1000,
    "inherited_skill_frames": {"reach": 1300, "open": 1020},
    "inherited_trained_on": {"reach": "kix scenes + KIX/x-v0", "open": "kix scenes + KIX/x-v0"},
    "finetune_frames": {"reach": 500, "open": 500},
}


def test_legacy_counters_are_taken_apart():
    assert inherited_pretraining(LEGACY) == {"reach": 300, "open": 20}
    assert inherited_finetuning(LEGACY) == {"reach": 1000, "open": 1000}
    summary = frame_summary(LEGACY)
    # Fine-tuning reused the adopted meta stage's frames: counted once, not per skill.
    assert summary["in_all"] == 500 + 320 + 1000
    assert summary["pretraining_inherited"] == 320


def test_skills_pretrained_on_scenes_only_keep_their_frames():
    counters = {
        "frames": 700,
        "stage_frames": {"skills": {"drop": 200}, "meta": 500, "base": 0},
        "inherited_skill_frames": {"reach": 300},
        "inherited_trained_on": {"reach": "kix scenes"},
    }
    assert inherited_pretraining(counters) == {"reach": 300}
    assert frame_summary(counters)["in_all"] == 700 + 300


def test_bundled_task0_checkpoint_counts_the_bundled_pretraining_once():
    """kix-r-task0 adopted the bundled skills (their weights files record their
    pretraining) and then fine-tuned them; its card used to add every fine-tuning
    frame to each of six skills (28.9M)."""
    info = checkpoint_summary(BUNDLED_DIR / "kix-r-task0.ckpt")
    bundled = bundled_skills_checkpoint("kix-r")
    pretraining = sum(meta["frames"] for meta in bundled.skills.values())
    frames = info["frames"]
    assert frames["pretraining_inherited"] == pretraining
    assert frames["in_all"] == frames["total"] + pretraining + frames["meta_inherited"]
    for skill in info["skills"]:  # each skill: its pretraining plus every meta frame
        assert skill["pretraining_frames"] == bundled.skills[skill["name"]]["frames"]
        assert skill["frames"] == skill["pretraining_frames"] + skill["finetuning_frames"]
        assert skill["finetuning_frames"] == frames["total"] + frames["meta_inherited"]


def test_ckpt_info_shows_the_total_once():
    text = kix_in_process("ckpt", "info", "kix-r-task0").stdout
    info = checkpoint_summary(BUNDLED_DIR / "kix-r-task0.ckpt")
    assert f"{info['frames']['in_all']:,} in all" in text
    assert f"{sum(s['frames'] for s in info['skills']):,}" not in text
    card = json.loads(kix_in_process("ckpt", "info", "kix-r-task0", "--json").stdout)
    assert card["frames"] == info["frames"]


def test_a_swapped_skill_brings_its_own_frames_only_into_a_transfer_source():
    """``kix transfer --skill NAME=PATH``: the source's figures about the old weights
    no longer apply; ``kix skills import`` into a run keeps them (its pretraining is
    done, and a resumed run must not pretrain the skill again)."""
    from kix_cli.checkpoint import checkpoint_with_skill, load_checkpoint

    ckpt = load_checkpoint(BUNDLED_DIR / "kix-r-1dlhb.ckpt", map_optimizers=False)
    state, meta = ckpt.skill_state("open"), dict(ckpt.skills["open"])
    kept = checkpoint_with_skill(ckpt, "open", state, meta)
    assert kept.counters == ckpt.counters
    source = checkpoint_with_skill(ckpt, "open", state, meta, source_only=True)
    assert "open" not in inherited_pretraining(source.counters)
    assert "open" not in source.counters["skill_success"]
    assert "drop" in inherited_pretraining(source.counters)
    assert "open" in ckpt.counters["skill_success"]  # the original is untouched
