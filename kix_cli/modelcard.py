"""What a checkpoint is, told to people: its header summarised, and a model card.

:func:`checkpoint_summary` reads a checkpoint's header alone (no tensor, no torch) into
the facts ``kix ckpt info`` shows: agent, environment, frames, episodes, wall time,
the training config, each skill with where its weights came from, the success rates
the run measured, and the versions that wrote the file. :func:`write_model_card`
turns a checkpoint into a Hugging Face-style folder (``model.safetensors``,
``config.json``, ``README.md`` and ``replay.gif``) whose numbers come from evaluating
the shipped file itself with :func:`kix_cli.evaluate.evaluate_checkpoint`, the
function ``kix eval`` uses, so a card never states a result the weights did not
produce. The folder appears whole or not at all: it is written beside ``out`` under a
hidden name and renamed into place.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shlex
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from kix_registry.errors import UserError

from kix_cli.checkpoint import read_checkpoint_info
from kix_cli.checkpoints import BUNDLED_DIR, bundled_names, resolve_checkpoint
from kix_cli.frames import frame_summary, skill_finetuning, skill_pretraining
from kix_cli.learning import flags
from kix_cli.provenance import COMMIT, RECORDED

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CARD_FILE = "README.md"
GIF_FILE = "replay.gif"
NOT_RECORDED = "not recorded"
DEFAULT_EPISODES = 100
# What a card's reproduce command calls a source checkpoint that had the card's name.
PARENT = "PARENT.ckpt"
DEFAULT_SEED = 1_000_000
# The replay runs to the end of its episode, at most the environment's own step limit
# (the evaluation's episodes have the same limit, so the GIF can show what they did).
DEFAULT_GIF_STEPS: int | None = None

AGENT_DESCRIPTIONS: dict[str, str] = {
    "kix-r": (
        "KIX-R: a graph-network meta-policy (two GATv2 layers over the type graph "
        "Psi(Phi(view)) built from the agent's own egocentric view) recommends an "
        "(object, interaction) pair; a separate `reach` skill walks to the object, then "
        "the interaction's CNN skill policy carries it out."
    ),
    "kix-a": (
        "KIX-A: a graph-network meta-policy (two GATv2 layers over the type graph "
        "Psi(Phi(view)) built from the agent's own egocentric view) recommends an "
        "(object, interaction) pair; the interaction's CNN skill policy reaches the "
        "object and carries the interaction out (no separate reach skill)."
    ),
    "base": (
        "BASE: a flat PPO agent, the paper's CNN actor-critic on MiniGrid's 7x7 "
        "egocentric image, with no knowledge graph, meta level or skills (the paper's "
        "baseline)."
    ),
}

# The settings ``kix ckpt info`` shows in its table (all of them are in --json), and
# those a BASE run has (the others are the meta level's): the everyday settings' table.
HIGHLIGHTS: tuple[str, ...] = flags.HIGHLIGHTS
_META_ONLY = set(HIGHLIGHTS) - set(flags.BASE_HIGHLIGHTS)

Step = Callable[[str], AbstractContextManager[Any]]


class ModelCardError(UserError, ValueError):
    """A model card that cannot be written as asked (the message is one line)."""


class CardOutputError(ModelCardError):
    """An ``--out`` the card cannot be written to: a bad path, exit code 2."""

    exit_code = 2


# --- the header, summarised ---------------------------------------------------------------


def _finite(value: Any) -> Any:
    """``value`` with NaN and infinities as ``None`` (JSON has neither)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {key: _finite(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _mapping(value: Any) -> Mapping[str, Any]:
    """``value`` if it is a JSON object, else an empty one (old or edited headers)."""
    return value if isinstance(value, Mapping) else {}


def _setting(config: Mapping[str, Any], name: str) -> Any:
    group, _, sub = name.partition(".")
    if sub:
        inner = config.get(group)
        return inner.get(sub) if isinstance(inner, Mapping) else None
    return config.get(name)


def _rate(value: Any) -> float | None:
    """A stored rate or duration, or ``None`` where none was measured (NaN) or it is no
    number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def _int(value: Any) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return 0


def _skill_sources(name: str, counters: Mapping[str, Any], extra: Mapping[str, Any]) -> list[str]:
    """Where a skill's weights came from: ``bundled`` (the installed plugins' weights,
    ``--skills-from bundled``), ``checkpoint`` (another run's, ``--skills-from CKPT``),
    ``trained`` (pretrained on kix scenes in this run), ``fine-tuned`` (during the meta
    stage). Read from the run's counters; empty when they do not say."""
    sources = []
    inherited = {
        **_mapping(counters.get("inherited_trained_on")),
        **_mapping(counters.get("inherited_skill_frames")),
    }
    if name in inherited:
        sources.append("bundled" if extra.get("skills_from") == "bundled" else "checkpoint")
    if _int(_mapping(_mapping(counters.get("stage_frames")).get("skills")).get(name)):
        sources.append("trained")
    if _int(_mapping(counters.get("finetune_frames")).get(name)):
        sources.append("fine-tuned")
    return sources


def _origin_text(sources: list[str], extra: Mapping[str, Any], env: str) -> str:
    from_ = extra.get("skills_from")
    words = {
        "bundled": "bundled plugin weights",
        "checkpoint": f"from {Path(str(from_)).name}" if from_ else "from another run",
        "trained": "pretrained in this run",
        "fine-tuned": f"fine-tuned on {env}",
    }
    return " + ".join(words[s] for s in sources) or "unknown"


def _module_parameters(path: Path, names: list[str]) -> dict[str, int]:
    """Parameters per stored module, from the header's tensor shapes (no tensor read)."""
    from kix_registry.safetensors_header import read_header

    from kix_cli.checkpoint import OPTIM_PREFIX

    counts: dict[str, int] = {}
    modules = sorted(names, key=len, reverse=True)
    for tensor, entry in read_header(path).tensors.items():
        if tensor.startswith(OPTIM_PREFIX) or not isinstance(entry, Mapping):
            continue
        module = next((m for m in modules if tensor.startswith(m + "/")), None)
        if module is None:
            continue
        size = 1
        for dim in entry.get("shape", []):
            size *= int(dim)
        counts[module] = counts.get(module, 0) + size
    return counts


def frame_rows(agent: str, frames: Mapping[str, int]) -> list[tuple[str, int]]:
    """(what, frames) for ``kix ckpt info`` and the card: this run's, then what came
    with adopted networks, then the figure counting every frame once."""
    if agent == "base":
        return [("in this run (BASE, its only stage)", frames["total"])]
    rows = [
        ("in this run", frames["total"]),
        ("meta stage, this run", frames["meta"]),
        ("skill pretraining, this run", frames["pretraining"]),
    ]
    if frames["pretraining_inherited"]:
        rows.append(
            ("skill pretraining behind the adopted skills", frames["pretraining_inherited"])
        )
    if frames["meta_inherited"]:
        rows.append(("meta stage of the adopted meta-policy", frames["meta_inherited"]))
    elif frames["finetuning_inherited"]:
        rows.append(
            ("task frames the adopted skills were fine-tuned on", frames["finetuning_inherited"])
        )
    rows.append(("in all (each counted once; fine-tuning reuses task frames)", frames["in_all"]))
    return rows


def checkpoint_summary(path: str | Path) -> dict[str, Any]:
    """Everything ``kix ckpt info`` shows, from the header alone, as a JSON-able dict.

    ``frames`` has the run's total and its parts, each frame counted once
    (:func:`kix_cli.frames.frame_summary`; ``in_all`` is every frame behind the
    networks, inherited ones included); ``skills`` lists each skill with its
    weights' version, variant, frames (its pretraining and fine-tuning apart too),
    ``sources`` and measured
    ``success`` (on fresh scenes after pretraining; ``None`` when not measured);
    ``versions`` is what the file recorded and ``versions_not_recorded`` the keys an
    older kix did not write. Errors are :class:`~kix_cli.checkpoint.CheckpointError`.
    """
    path = Path(path)
    info = read_checkpoint_info(path)
    config = info["config"]
    counters = info["counters"]
    extra = info["extra"]
    pretrained = skill_pretraining(counters)
    finetuned = skill_finetuning(counters, bool(_mapping(config).get("finetune_skills")))
    rates = _mapping(counters.get("skill_success"))
    skills = []
    for name in sorted(info["skills"]):
        meta = _mapping(info["skills"][name])
        sources = _skill_sources(name, counters, extra)
        skills.append(
            {
                "name": name,
                "version": meta.get("version"),
                "variant": meta.get("variant"),
                "arch": meta.get("arch"),
                "frames": _int(meta.get("frames")),
                "pretraining_frames": pretrained.get(name, 0),
                "finetuning_frames": finetuned.get(name, 0),
                "trained_on": meta.get("trained_on") or None,
                "sources": sources,
                "origin": _origin_text(sources, extra, info["env"]),
                "success": _rate(rates.get(name)),
            }
        )
    versions = info["versions"]
    effective = effective_config(config)
    parameters = _module_parameters(path, list(info["modules"]))
    bundled = path.resolve().parent == BUNDLED_DIR.resolve()
    return _finite(
        {
            "path": str(path),
            "name": path.stem,
            "bundled": bundled,
            "format_version": info["format_version"],
            "agent": info["agent"],
            "description": AGENT_DESCRIPTIONS.get(info["agent"], info["agent"]),
            "env": info["env"],
            "created": info["created"],
            "sha256": info["sha256"],
            "tensors": info["tensors"],
            "frames": frame_summary(counters),
            "episodes": _int(counters.get("episodes")),
            "updates": _int(counters.get("updates")),
            "wall_s": _rate(counters.get("wall_s")),
            "config": config,
            "config_highlights": {
                key: _setting(effective, key)
                for key in HIGHLIGHTS
                if _setting(effective, key) is not None
                and not (info["agent"] == "base" and key in _META_ONLY)
            },
            "settings_beyond_preset": reproduce_settings(config),
            "modules": {
                name: {"arch": spec.get("arch"), "parameters": parameters.get(name, 0)}
                for name, spec in sorted(info["modules"].items())
            },
            "skills": skills,
            "success": {"skills": {s["name"]: s["success"] for s in skills}},
            "versions": versions,
            "versions_not_recorded": [key for key in RECORDED if key not in versions],
            "extra": extra,
            "counters": counters,
        }
    )


def version_rows(versions: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(what, version) for every version kix records, in order, worded for people:
    a key an older kix did not write is ``not recorded``."""
    rows = []
    for key in RECORDED:
        if key not in versions:
            text = NOT_RECORDED
        elif versions[key] is None:
            text = "not a git checkout" if key == COMMIT else "not installed"
        else:
            text = str(versions[key])
        rows.append((key, text))
    for key in sorted(set(versions) - set(RECORDED)):
        rows.append((key, str(versions[key])))
    return rows


# --- how to reproduce ---------------------------------------------------------------------


def effective_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """The config the run behaved by: settings added to kix after it was written take
    the value that reproduces it (:data:`~kix_cli.learning.config.ADDED_FIELDS`). A
    config this kix cannot rebuild is returned as stored."""
    from kix_cli.learning.config import TrainConfig

    try:
        return TrainConfig.from_dict(dict(config)).to_dict()
    except (TypeError, ValueError):
        return dict(config)


def reproduce_settings(config: Mapping[str, Any]) -> dict[str, Any] | None:
    """The dotted settings (``meta_ppo.lr``, ...) where the run differs from its preset,
    beyond agent, env, frames and seed; ``None`` when the stored config is not one this
    kix can rebuild (a newer kix wrote it)."""
    from dataclasses import fields

    from kix_cli.learning.config import TrainConfig, make_config
    from kix_cli.learning.settings import PPO_GROUPS

    try:
        stored = TrainConfig.from_dict(dict(config))
        base = make_config(stored.preset)
    except (TypeError, ValueError):
        return None
    changed: dict[str, Any] = {}
    for f in fields(TrainConfig):
        if f.name in ("agent", "env", "frames", "seed", "preset"):
            continue
        if f.name in PPO_GROUPS:
            mine, theirs = getattr(stored, f.name), getattr(base, f.name)
            for sub in fields(mine):
                if getattr(mine, sub.name) != getattr(theirs, sub.name):
                    changed[f"{f.name}.{sub.name}"] = getattr(mine, sub.name)
        elif getattr(stored, f.name) != getattr(base, f.name):
            changed[f.name] = getattr(stored, f.name)
    return changed


def _setting_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value
    return json.dumps(value)


def reproduce_command(
    summary: Mapping[str, Any], out: str | None = None, parent: str | None = None
) -> list[str] | None:
    """The ``kix train`` argv that rebuilds this run's config exactly (``kix train ...
    --print-config`` prints the checkpoint's own); ``None`` when it cannot be rebuilt.
    Adopted networks are named as the run named them (``--init-from``,
    ``--skills-from``), except a source with the checkpoint's own name (a bundled
    checkpoint warm-started from the one it replaced): that is ``parent``, since the
    file of that name is now this run's own."""
    from kix_cli.envs.catalog import short_name
    from kix_cli.learning.config import TrainConfig

    settings = reproduce_settings(summary["config"])
    if settings is None:
        return None
    config = TrainConfig.from_dict(dict(summary["config"]))  # rebuilds: settings did
    argv = ["kix", "train", "--agent", config.agent, "--env", short_name(config.env)]
    argv += ["--frames", str(config.frames), "--seed", str(config.seed), "--preset", config.preset]
    for key, value in settings.items():
        argv += ["--set", f"{key}={_setting_text(value)}"]
    init_from = summary["extra"].get("init_from")
    skills_from = summary["extra"].get("skills_from")
    own = {summary["name"], summary["path"]}
    if parent is not None:
        init_from = parent if init_from and Path(str(init_from)).stem in own else init_from
        skills_from = parent if skills_from and Path(str(skills_from)).stem in own else skills_from
    if init_from:  # it brought the skills too
        argv += ["--init-from", str(init_from)]
    elif skills_from:
        argv += ["--skills-from", str(skills_from)]
    if out:
        argv += ["--out", out]
    return argv


# --- what to evaluate ---------------------------------------------------------------------


def card_targets(env: str, tasks: str | None = None) -> list[tuple[int | None, str]]:
    """(task number or None, gymnasium ID) for each environment a card evaluates.

    ``tasks`` is a comma-separated list of task numbers 0-3, ``all``, or environment
    names; by default the checkpoint's own environment, and for an ObstructedMaze-Full
    (Task 0) checkpoint Tasks 0-3, the paper's test of what transfers.
    """
    from kix_cli.envs.catalog import ENVS, resolve_env, task_spec

    task_of = {spec.id: spec.task for spec in ENVS}
    if tasks is None:
        if task_of.get(env) is not None:
            return [(t, task_spec(t).id) for t in range(4)]
        return [(None, env)]
    chosen: list[tuple[int | None, str]] = []
    for item in (part.strip() for part in tasks.split(",")):
        if not item:
            continue
        if item.lower() == "all":
            found = [(t, task_spec(t).id) for t in range(4)]
        elif item.isdigit():
            found = [(int(item), task_spec(int(item)).id)]
        else:
            env_id = resolve_env(item)
            found = [(task_of.get(env_id), env_id)]
        chosen += [target for target in found if target not in chosen]
    if not chosen:
        raise ModelCardError(f"--tasks {tasks!r} names no task; give e.g. 0,1 or all or 1dlhb")
    return chosen


def _label(task: int | None, env: str) -> str:
    from kix_cli.envs.catalog import short_name

    return f"Task {task}" if task is not None else short_name(env)


# --- the card -----------------------------------------------------------------------------


def _yaml(value: str) -> str:
    """A YAML scalar: JSON's double-quoted strings are valid YAML."""
    return json.dumps(value)


def _percent(value: Any) -> str:
    return "–" if value is None else f"{value:.1%}"


def _episodes(count: int) -> str:
    return f"{count} episode" + ("" if count == 1 else "s")


def _rounded(value: Any) -> Any:
    return None if value is None else round(float(value), 4)


def _front_matter(summary: Mapping[str, Any], evaluations: list[dict[str, Any]]) -> list[str]:
    lines = [
        "---",
        "library_name: kix",
        "pipeline_tag: reinforcement-learning",
        "tags:",
        "- reinforcement-learning",
        "- minigrid",
        f"- {_yaml(summary['env'])}",
        f"- {_yaml(summary['agent'])}",
    ]
    if evaluations:
        lines += ["model-index:", f"- name: {_yaml(summary['name'])}", "  results:"]
        for row in evaluations:
            lines += [
                "  - task:",
                "      type: reinforcement-learning",
                "      name: reinforcement-learning",
                "    dataset:",
                f"      name: {_yaml(row['label'])}",
                f"      type: {_yaml(row['env'])}",
                "    metrics:",
                "    - type: success_rate",
                f"      value: {json.dumps(_rounded(row['success_rate']))}",
                f"      name: {_yaml('success rate over ' + _episodes(row['episodes']))}",
                "    - type: mean_reward",
                f"      value: {json.dumps(_rounded(row['mean_return']))}",
                "      name: mean return",
            ]
    return [*lines, "---", ""]


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    def cell(text: str) -> str:
        return str(text).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    return [*lines, ""]


def card_markdown(
    summary: Mapping[str, Any],
    evaluations: list[dict[str, Any]],
    *,
    episodes: int,
    seed: int,
    gif: str | None,
    gif_note: str,
) -> str:
    """The model card's text (``README.md``): front matter, the agent, its training,
    the evaluation table (or why there is none), the replay and how to reproduce it."""
    from kix_cli.envs.catalog import short_name

    name, env = summary["name"], summary["env"]
    frames = summary["frames"]
    lines = _front_matter(summary, evaluations)
    lines += [f"# {name}", ""]
    lines += [
        f"A {summary['agent'].upper()} agent for `{env}` (MiniGrid ObstructedMaze), trained "
        "with kix, an open implementation of KIX (Knowledge-Interaction-eXecution), the "
        "knowledge-centric metacognitive learning framework of Kumar and Schrater.",
        "",
        "## Agent",
        "",
        summary["description"],
        "",
    ]
    lines += _table(
        ["module", "architecture", "parameters"],
        [[m, str(s["arch"]), f"{s['parameters']:,}"] for m, s in summary["modules"].items()],
    )
    lines += ["## Training", ""]
    wall = summary.get("wall_s")
    rows = [["environment", f"`{env}`"]]
    rows += [
        [f"frames: {what}", f"{count:,}"] for what, count in frame_rows(summary["agent"], frames)
    ]
    rows += [
        ["task episodes", f"{summary['episodes']:,}"],
        ["PPO updates", f"{summary['updates']:,}"],
        ["wall time", "not recorded" if wall is None else f"{float(wall) / 3600:.2f} h"],
        ["checkpoint written", summary["created"]],
        ["sha256 (tensors)", f"`{summary['sha256']}`"],
    ]
    if summary["extra"].get("init_from"):
        rows.append(["started from (every network)", f"`{summary['extra']['init_from']}`"])
    elif summary["extra"].get("skills_from"):
        rows.append(["skills from", f"`{summary['extra']['skills_from']}`"])
    lines += _table(["", ""], rows)
    if summary["skills"]:
        lines += ["### Skills", ""]
        lines += _table(
            ["skill", "version", "variant", "weights from", "frames", "success after pretraining"],
            [
                [
                    s["name"],
                    str(s["version"]),
                    str(s["variant"]),
                    s["origin"],
                    f"{s['frames']:,}",
                    _percent(s["success"]) if s["success"] is not None else "not measured",
                ]
                for s in summary["skills"]
            ],
        )
        lines += [
            "Skill success is the rate measured on fresh generated scenes when the skill was "
            "pretrained (stored in the checkpoint); adopted skills carry their source's.",
            "",
        ]
    lines += ["### Config", ""]
    lines += _table(
        ["setting", "value"],
        [[key, f"`{json.dumps(value)}`"] for key, value in summary["config_highlights"].items()],
    )
    lines += [f"Every setting is in `{CONFIG_FILE}`.", ""]

    lines += ["## Evaluation", ""]
    if evaluations:
        lines += [
            f"{_episodes(episodes)} per environment, episode *i* reset with seed {seed} + *i* "
            f"(seeds {seed}..{seed + episodes - 1}), actions sampled from the policies as in "
            "training; the interval is the 95% Wilson score interval. Measured by "
            f"`kix ckpt card` on the `{MODEL_FILE}` in this folder.",
            "",
        ]
        lines += _table(
            ["task", "environment", "episodes", "success", "95% CI", "mean return", "mean steps"],
            [
                [
                    row["label"],
                    f"`{row['env']}`",
                    str(row["episodes"]),
                    _percent(row["success_rate"]),
                    f"{_percent(row['success_ci95'][0])} – {_percent(row['success_ci95'][1])}",
                    "–" if row["mean_return"] is None else f"{row['mean_return']:.3f}",
                    "–" if row["mean_steps"] is None else f"{row['mean_steps']:.1f}",
                ]
                for row in evaluations
            ],
        )
    else:
        lines += ["Not evaluated: the card was written with `--episodes 0`.", ""]

    lines += ["## Replay", ""]
    if gif:
        lines += [f"![one episode of {name}]({gif})", "", gif_note, ""]
    else:
        lines += [gif_note, ""]

    lines += ["## How to reproduce", ""]
    command = reproduce_command(summary, out=f"runs/{name}.ckpt", parent=PARENT)
    if command is None:
        lines += [
            f"The stored config is not one this kix can rebuild; it is in `{CONFIG_FILE}`.",
            "",
        ]
    else:
        lines += ["Train (the run's config, rebuilt from the checkpoint):", "", "```sh"]
        lines += [_shell(command), "```", ""]
        done = frames["base"] if summary["agent"] == "base" else frames["meta"]
        asked = _int(effective_config(summary["config"]).get("frames"))
        if 0 < done < asked:
            lines += [
                f"The checkpoint was written at {done:,} of the {asked:,} frames its config "
                f"asks for (the run stopped or was saved early); `--frames {done}` stops there.",
                "",
            ]
        if PARENT in command:
            flag = command[command.index(PARENT) - 1]
            lines += [
                f"`{PARENT}` is the checkpoint this run started from ({flag}): an earlier "
                f"`{name}`, which this file replaced. Its own training is counted in the "
                "frames above; `--skills-from bundled` in its place trains from the "
                "installed skills alone.",
                "",
            ]
        elif "--skills-from" in command and summary["extra"]["skills_from"] != "bundled":
            lines += [
                "`--skills-from` names the checkpoint the run adopted its skills from, as it "
                "was given then.",
                "",
            ]
    lines += ["Evaluate this file:", "", "```sh"]
    for row in evaluations or [{"task": None, "env": env}]:
        where = f"--task {row['task']}" if row["task"] is not None else f"--env {short_name(env)}"
        lines.append(
            f"kix eval --ckpt {MODEL_FILE} {where} --episodes {episodes or DEFAULT_EPISODES} "
            f"--seed {seed}"
        )
    lines += ["```", ""]

    lines += ["## Versions", "", "What wrote the checkpoint:", ""]
    lines += _table(["", "version"], [[k, v] for k, v in version_rows(summary["versions"])])
    return "\n".join(lines)


def _shell(argv: list[str]) -> str:
    """One shell command, broken with a backslash before an option once a line passes 60
    characters (a card reads better than one 300-character line)."""
    parts = [shlex.quote(a) for a in argv]
    lines, current = [], parts[0]
    for part in parts[1:]:
        if part.startswith("--") and len(current) > 60:
            lines.append(current + " \\")
            current = "  " + part
        else:
            current += " " + part
    return "\n".join([*lines, current])


def card_config(summary: Mapping[str, Any]) -> dict[str, Any]:
    """``config.json``: the training config and the header's agent, env, frames,
    skills and versions, for tools that read a model folder without kix."""
    keep = (
        "agent",
        "env",
        "format_version",
        "created",
        "sha256",
        "frames",
        "episodes",
        "updates",
        "wall_s",
        "config",
        "modules",
        "skills",
        "success",
        "versions",
        "versions_not_recorded",
        "extra",
    )
    return {
        "library_name": "kix",
        "model_file": MODEL_FILE,
        "source": summary["name"],
        **{key: summary[key] for key in keep},
    }


# --- writing the folder -------------------------------------------------------------------


def check_card_output(out: Path, force: bool) -> None:
    """Refuse an ``out`` that is a file, or a non-empty folder without ``force``, before
    minutes of evaluation; its nearest existing parent must be a writable folder."""
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise CardOutputError(f"--out {out} exists and is not a folder; choose another path")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise CardOutputError(f"--out {out} is not empty; pass --force to replace it")
    for above in out.resolve().parents:
        if above.exists():
            if not above.is_dir():
                raise CardOutputError(f"--out {out}: {above} is a file, not a folder")
            _check_writable(out, above)
            break
    if out.is_dir():  # an empty folder is replaced: it must be writable like its parent
        _check_writable(out, out)


def _check_writable(out: Path, folder: Path) -> None:
    """A file can be made in ``folder`` (:func:`kix_cli.runlock.unwritable_reason`)."""
    from kix_cli.runlock import unwritable_reason

    reason = unwritable_reason(folder)
    if reason is not None:
        raise CardOutputError(
            f"--out {out}: cannot write in {folder} ({reason}); choose another path"
        )


@contextlib.contextmanager
def _staging(out: Path) -> Iterator[Path]:
    """A hidden folder beside ``out`` (:func:`kix_cli.staging.staging_folder`: stale
    ones of killed runs are removed first), removed unless it was renamed into place;
    the parent folders it needed are removed too when nothing was published."""
    from kix_cli.staging import missing_folders, remove_folders, staging_folder

    created = missing_folders(out.parent)
    out.parent.mkdir(parents=True, exist_ok=True)
    published = False
    try:
        with staging_folder(out.parent, f".{out.name}.", ".tmp") as staging:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(staging, 0o777 & ~umask)  # mkdtemp's folder is private
            yield staging
            published = not staging.exists()
    finally:
        if not published:
            remove_folders(created)  # deepest first; only those this call made, if empty


def _publish(staging: Path, out: Path, force: bool) -> None:
    """Rename the finished folder to ``out``. With ``force`` a non-empty ``out`` is first
    renamed aside, and removed only once the new folder is in place (put back if not)."""
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise ModelCardError(f"--out {out} was written meanwhile; pass --force to replace it")
        old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".old"))
        os.replace(out, old / out.name)
        try:
            os.replace(staging, out)
        except BaseException:
            os.replace(old / out.name, out)  # put the old folder back
            raise
        finally:
            shutil.rmtree(old, ignore_errors=True)
        return
    os.replace(staging, out)  # onto a missing or empty folder


def _evaluate(
    path: Path,
    targets: list[tuple[int | None, str]],
    episodes: int,
    seed: int,
    workers: int,
    step: Step,
) -> list[dict[str, Any]]:
    from kix_cli.evaluate import evaluate_checkpoint

    rows = []
    for task, env in targets:
        label = _label(task, env)
        with step(f"evaluating on {label} for {episodes} episodes"):
            result = evaluate_checkpoint(path, env, episodes, seed, workers=workers)
        summary = _finite(result.summary(top_k=1))
        rows.append(
            {
                "task": task,
                "label": label,
                "env": env,
                "episodes": summary["episodes"],
                "seed": seed,
                "success_rate": summary["success_rate"],
                "success_ci95": summary["success_ci95"],
                "mean_return": summary["mean_return"],
                "mean_steps": summary["mean_steps"],
            }
        )
    return rows


def _replay(
    path: Path, agent: str, env: str, seed: int, max_steps: int | None, dest: Path, step: Step
) -> tuple[str | None, str]:
    """Write the replay GIF with ``kix render``'s code: (file name or None, caption)."""
    from kix_cli.envs.catalog import short_name
    from kix_cli.render import replay_kix, write_gif

    if agent not in ("kix-r", "kix-a"):
        return (
            None,
            "No replay: `kix render` draws the meta level's recommendations, which BASE has not.",
        )
    with step(f"replaying seed {seed} on {short_name(env)}"):
        replay = replay_kix(path, env, seed, max_steps)
        write_gif(replay, dest)
    if replay.success:
        outcome = f"reached the goal in {replay.steps} steps"
    elif max_steps is not None and replay.steps >= max_steps:
        outcome = f"had not reached the goal when the replay stopped, at {replay.steps} steps"
    else:
        outcome = f"did not reach the goal ({replay.steps} steps)"
    note = (
        f"One episode on `{env}`, reset seed {seed}: the agent {outcome}. Each frame "
        "frames the recommended object and names the "
        f"interaction and the acting skill. Made with `kix render --env {short_name(env)} "
        f"--ckpt {MODEL_FILE} --seed {seed}"
        + (f" --max-steps {max_steps}" if max_steps is not None else "")
        + f" --out {GIF_FILE}`."
    )
    return GIF_FILE, note


def _renamed(error: UserError, hidden: str, shown: str) -> UserError:
    """``error`` with the staged copy's path replaced by the file the user named (same
    class, so the exit code and the caller's handling stay)."""
    text = str(error).replace(hidden, shown)
    if text == str(error):
        return error
    try:
        return type(error)(text)
    except TypeError:  # a class that takes more than a message
        return ModelCardError(text)


def write_model_card(
    ckpt: str | Path,
    out: str | Path,
    *,
    episodes: int = DEFAULT_EPISODES,
    seed: int = DEFAULT_SEED,
    tasks: str | None = None,
    gif: bool = True,
    max_steps: int | None = DEFAULT_GIF_STEPS,
    workers: int = 1,
    force: bool = False,
    step: Step | None = None,
) -> dict[str, Any]:
    """Write the model card folder of ``ckpt`` to ``out``; returns what it holds.

    The checkpoint is copied byte for byte to ``model.safetensors``, which is loaded
    back (checksums verified) and is the file evaluated and replayed, so the card
    describes exactly what it ships. ``episodes=0`` skips evaluation, ``gif=False``
    the replay. Everything is written into a hidden folder beside ``out`` and renamed
    to ``out`` at the end; any failure removes it and leaves ``out`` as it was.
    Errors are one-line :class:`~kix_registry.errors.UserError` subclasses
    (checkpoint, agent, environment or this module's).
    """
    from kix_cli.checkpoint import load_checkpoint

    step = step or (lambda text: contextlib.nullcontext())
    source = resolve_checkpoint(ckpt)
    out = Path(out)
    summary = checkpoint_summary(source)  # a bad file fails here, before anything is made
    targets = card_targets(summary["env"], tasks) if episodes > 0 else []
    from kix_cli.envs.catalog import make_minigrid

    for _, env_id in targets:  # one line now, not an internal error mid-evaluation
        make_minigrid(env_id, "--tasks").close()
    check_card_output(out, force)
    with _staging(out) as staging:
        model = staging / MODEL_FILE
        shutil.copyfile(source, model)
        gif_name, gif_note = None, "No replay: the card was written with `--no-gif`."
        try:
            with step(f"verifying {source}"):
                load_checkpoint(model, map_optimizers=False)  # checksums of what is shipped
            if read_checkpoint_info(model)["sha256"] != summary["sha256"]:
                raise ModelCardError(f"checkpoint {source} changed while it was copied; try again")
            evaluations = _evaluate(model, targets, episodes, seed, workers, step)
            if gif:
                replay_env = targets[0][1] if targets else summary["env"]
                gif_name, gif_note = _replay(
                    model, summary["agent"], replay_env, seed, max_steps, staging / GIF_FILE, step
                )
        except UserError as error:  # name the user's file, not the hidden copy
            raise _renamed(error, str(model), str(source)) from None
        config = {**card_config(summary), "evaluation": evaluations}
        (staging / CONFIG_FILE).write_text(
            json.dumps(config, indent=2, allow_nan=False) + "\n", encoding="utf-8"
        )
        text = card_markdown(
            summary, evaluations, episodes=episodes, seed=seed, gif=gif_name, gif_note=gif_note
        )
        (staging / CARD_FILE).write_text(text, encoding="utf-8")
        _publish(staging, out, force)
    files = sorted(p.name for p in out.iterdir())
    return {"out": str(out), "ckpt": str(source), "files": files, "evaluation": evaluations}


__all__ = [
    "CardOutputError",
    "ModelCardError",
    "bundled_names",
    "card_config",
    "card_markdown",
    "card_targets",
    "check_card_output",
    "checkpoint_summary",
    "reproduce_command",
    "reproduce_settings",
    "resolve_checkpoint",
    "version_rows",
    "write_model_card",
]
