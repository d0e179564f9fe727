"""Where a checkpoint's environment frames went, each frame counted once.

A KIX run spends frames in two places: skill pretraining on kix scenes (each skill
its own scenes, so these add up across skills) and the meta stage on the task. With
``finetune_skills`` the skills also learn from the meta stage's frames: that is the
same frames used twice, not more frames, so fine-tuning never adds to a total. A run
that adopts skills (``--skills-from``) or a whole agent (``--init-from``) inherits the
frames behind them, which its counters record apart from its own.

Checkpoints written before the split kept one per-skill figure for adopted skills,
``inherited_skill_frames``: pretraining plus whatever fine-tuning the source did.
:func:`inherited_pretraining` takes those apart (the source fine-tuned for its whole
meta stage, which ``inherited_meta_frames`` records under ``--init-from``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def _mapping(value: Any) -> Mapping[str, Any]:
    return value if isinstance(value, Mapping) else {}


def _int(value: Any) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return 0


def _fine_tuned(origin: Any) -> bool:
    """An origin such as ``kix scenes (from bundled) + KIX/...-v0`` names a task."""
    parts = [part.strip() for part in str(origin or "").split(" + ")]
    return any(part and not part.startswith("kix scenes") for part in parts)


def inherited_pretraining(counters: Mapping[str, Any]) -> dict[str, int]:
    """Scene frames of pretraining behind each adopted skill."""
    if "inherited_pretrain_frames" in counters:
        return {k: _int(v) for k, v in _mapping(counters["inherited_pretrain_frames"]).items()}
    totals = _mapping(counters.get("inherited_skill_frames"))
    origins = _mapping(counters.get("inherited_trained_on"))
    meta = _int(counters.get("inherited_meta_frames"))
    return {
        name: max(0, _int(frames) - (meta if _fine_tuned(origins.get(name)) else 0))
        for name, frames in totals.items()
    }


def inherited_finetuning(counters: Mapping[str, Any]) -> dict[str, int]:
    """Task frames each adopted skill was fine-tuned on in its source run."""
    if "inherited_finetune_frames" in counters:
        return {k: _int(v) for k, v in _mapping(counters["inherited_finetune_frames"]).items()}
    pretraining = inherited_pretraining(counters)
    totals = _mapping(counters.get("inherited_skill_frames"))
    return {name: max(0, _int(totals[name]) - pretraining[name]) for name in totals}


def skill_pretraining(counters: Mapping[str, Any]) -> dict[str, int]:
    """Scene frames of pretraining behind each skill of a run, adopted and its own."""
    own = _mapping(_mapping(counters.get("stage_frames")).get("skills"))
    out = dict(inherited_pretraining(counters))
    for name, frames in own.items():
        out[name] = out.get(name, 0) + _int(frames)
    return out


def skill_finetuning(counters: Mapping[str, Any], finetuned_here: bool) -> dict[str, int]:
    """Task frames behind each skill's fine-tuning, its source's and this run's."""
    out = dict(inherited_finetuning(counters))
    if finetuned_here:
        for name, frames in _mapping(counters.get("finetune_frames")).items():
            out[name] = out.get(name, 0) + _int(frames)
    return out


def frame_summary(counters: Mapping[str, Any]) -> dict[str, int]:
    """A run's frames by where they went, and ``in_all``: every environment frame
    behind the checkpoint's networks, counted once.

    ``total``, ``meta``, ``base`` and ``pretraining`` are this run's own;
    ``pretraining_inherited`` the pretraining behind adopted skills;
    ``meta_inherited`` the meta stage of an adopted meta-policy (``--init-from``);
    ``finetuning_inherited`` the task frames adopted skills were fine-tuned on in
    their source, frames of ``meta_inherited`` when the meta-policy came along, so
    ``in_all`` counts the larger of the two (fine-tuning adds no frames of its own).
    """
    stage = _mapping(counters.get("stage_frames"))
    pretraining = sum(_int(v) for v in _mapping(stage.get("skills")).values())
    inherited = sum(inherited_pretraining(counters).values())
    finetuned = max(inherited_finetuning(counters).values(), default=0)
    meta_inherited = _int(counters.get("inherited_meta_frames"))
    total = _int(counters.get("frames"))
    return {
        "total": total,
        "meta": _int(stage.get("meta")),
        "base": _int(stage.get("base")),
        "pretraining": pretraining,
        "pretraining_inherited": inherited,
        "meta_inherited": meta_inherited,
        "finetuning_inherited": finetuned,
        "in_all": total + inherited + max(meta_inherited, finetuned),
    }
