"""Every training setting by name: ``--set key=value``, ``--config run.toml``, and the
effective config written back as TOML.

The names are :class:`~kix_cli.learning.config.TrainConfig`'s fields, and
``meta_ppo.<field>`` / ``skill_ppo.<field>`` for the two PPO learners
(:class:`~kix_cli.learning.ppo.PPOConfig`). Their help is the docstring under each
field, read from the source, so a setting is documented in one place. Values are
checked against the field's type; a bad name or value is one line naming the fix.

Why ``--set`` and a TOML file rather than one flag per field: the config has about
fifty settings, ``kix train --help`` stays readable with the everyday flags, a run's
settings can be kept in a file beside its results, and a checkpoint's config prints
as a file that starts the next run.
"""

from __future__ import annotations

import ast
import inspect
import json
import textwrap
import typing
from dataclasses import fields, replace
from functools import cache
from pathlib import Path
from typing import Any

import tomllib
from kix_registry.errors import UserError

from kix_cli.learning.choices import CHOICES as CHOICES  # settings that take one of a few names
from kix_cli.learning.choices import current_preset_name, renamed_hint
from kix_cli.learning.config import AgentConfig, TrainConfig
from kix_cli.learning.ppo_config import PPOConfig
from kix_cli.learning.ranges import Range, declared_range

PPO_GROUPS = ("meta_ppo", "skill_ppo")


class SettingsError(UserError, ValueError):
    """A setting that names no field, or a value of the wrong type (one line)."""

    exit_code = 2  # bad input


@cache
def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each field of dataclass ``cls`` (and of the
    dataclasses it extends: TrainConfig's acting fields are AgentConfig's), by field
    name."""
    docs: dict[str, str] = {}
    for owner in reversed(cls.__mro__):
        if owner is not object and "__dataclass_fields__" in vars(owner):
            docs.update(_own_field_docs(owner))
    return docs


def _own_field_docs(cls: type) -> dict[str, str]:
    """The field docstrings in the body of ``cls`` itself."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, after in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def setting_names() -> list[str]:
    """Every setting's name, in the config's order (PPO groups dotted)."""
    names = []
    for f in fields(TrainConfig):
        if f.name in PPO_GROUPS:
            names.extend(f"{f.name}.{p.name}" for p in fields(PPOConfig))
        else:
            names.append(f.name)
    return names


def _field(name: str) -> tuple[type, Any]:
    """(dataclass, field) that ``name`` sets; unknown names are a SettingsError."""
    group, _, sub = name.partition(".")
    owner: type = TrainConfig
    wanted = name
    if sub:
        if group not in PPO_GROUPS:
            raise SettingsError(f"unknown setting {name!r}: {_hint(name)}")
        owner, wanted = PPOConfig, sub
    elif name in PPO_GROUPS:
        raise SettingsError(f"{name} is a group: set {name}.<field> (e.g. {name}.lr=3e-4)")
    for f in fields(owner):
        if f.name == wanted:
            return owner, f
    raise SettingsError(f"unknown setting {name!r}: {_hint(name)}")


def _hint(name: str) -> str:
    import difflib

    close = difflib.get_close_matches(name, setting_names(), n=3, cutoff=0.6)
    if close:
        return "did you mean " + " or ".join(close) + "?"
    return "see `kix train --print-config` for every setting"


@cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _declared(owner: type, f: Any) -> tuple[str, Range | None]:
    """The type name of field ``f`` (``int``, ``float``, ``bool``, ``str``,
    ``list[str]``) and the
    :class:`~kix_cli.learning.ranges.Range` its annotation declares, if any."""
    hint, valid = declared_range(_hints(owner)[f.name])
    if typing.get_origin(hint) is list:  # list[str]: its name with the item type
        (item,) = typing.get_args(hint)
        return f"list[{item.__name__}]", valid
    return getattr(hint, "__name__", str(hint)), valid


def setting_range(name: str) -> Range | None:
    """The valid range declared for setting ``name`` (None: any value of its type)."""
    owner, f = _field(name)
    return _declared(owner, f)[1]


def coerce(name: str, value: Any) -> Any:
    """``value`` as the type of setting ``name`` (text from ``--set`` is parsed as JSON
    when it can be: ``3e-4``, ``true``, ``8``), inside its declared range; a mismatch
    is a SettingsError."""
    owner, f = _field(name)
    kind, valid = _declared(owner, f)
    if isinstance(value, str) and kind != "str":
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            raise SettingsError(f"{name} takes {_article(kind)}, got {value!r}") from None
    ok = {
        "bool": lambda v: isinstance(v, bool),
        "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
        "float": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
        "str": lambda v: isinstance(v, str),
        "list[str]": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
    }.get(kind)
    if ok is None or not ok(value):
        raise SettingsError(f"{name} takes {_article(kind)}, got {value!r}")
    if name in CHOICES and value not in CHOICES[name]:
        known = ", ".join(CHOICES[name])
        raise SettingsError(
            f"{name} must be one of {known}, got {value!r}{renamed_hint(name, value)}"
        )
    value = float(value) if kind == "float" else value
    problem = valid.problem(value) if valid is not None else None
    if problem:
        raise SettingsError(f"{name} {problem}, got {value!r}")
    return value


def check_config(config: TrainConfig) -> TrainConfig:
    """Every setting of ``config`` inside its declared range, however it was set (flags,
    ``--set``, ``--config``, the API), and the settings consistent with each other;
    else a one-line SettingsError. Returns ``config``."""
    values = config.to_dict()
    for name in setting_names():
        group, _, sub = name.partition(".")
        coerce(name, values[group][sub] if sub else values[name])
    _check_curriculum(config)
    if config.rollout_workers > config.envs:
        raise SettingsError(
            f"rollout_workers ({config.rollout_workers}) must be at most envs "
            f"({config.envs}): each collector steps at least one environment"
        )
    return config


def _check_curriculum(config: TrainConfig) -> None:
    """``curriculum``'s items are ``ENV:FRAMES`` and leave frames for ``env``; the
    environments' names are resolved when the run is built."""
    if not config.curriculum:
        return
    planned = 0
    for item in config.curriculum:
        name, sep, frames = item.rpartition(":")
        if not sep or not name.strip() or not frames.isdigit() or int(frames) < 1:
            raise SettingsError(
                f"curriculum takes ENV:FRAMES items (say 1dlhb:1000000), got {item!r}"
            )
        planned += int(frames)
    if config.agent == "base":
        raise SettingsError("curriculum is for the meta stage: base has none")
    if planned >= config.frames:
        raise SettingsError(
            f"curriculum's {planned:,} frames leave none of frames ({config.frames:,}) "
            "for env: raise frames or shorten the curriculum"
        )
    if config.rollout_workers > 1 or config.overlap_rollouts:
        raise SettingsError(
            "curriculum runs in one process: drop rollout_workers and overlap_rollouts"
        )


def _article(kind: str) -> str:
    return {
        "int": "an integer",
        "float": "a number",
        "bool": "true or false",
        "list[str]": "a list of names",
    }.get(kind, "text")


def parse_assignment(text: str) -> tuple[str, Any]:
    """``key=value`` from ``--set``, checked and typed."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise SettingsError(f"--set takes KEY=VALUE, got {text!r}")
    key = key.strip()
    return key, coerce(key, raw.strip())


def read_config_file(path: Path) -> dict[str, Any]:
    """The settings of a TOML file: top-level keys, and ``[meta_ppo]``/``[skill_ppo]``
    tables (or dotted keys), flattened to dotted names and checked. A ``.json`` file
    (a model card's ``config.json``, a checkpoint's config) is read the same way. A
    file that names a preset by its former name (``default``) means what it meant."""
    is_json = Path(path).suffix.lower() == ".json"
    try:
        text = Path(path).read_text(encoding="utf-8")
        data = json.loads(text) if is_json else tomllib.loads(text)
    except FileNotFoundError:
        raise SettingsError(f"--config {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise SettingsError(f"--config {path}: cannot read it ({error})") from None
    except tomllib.TOMLDecodeError as error:
        raise SettingsError(f"--config {path}: not valid TOML ({error})") from None
    except json.JSONDecodeError as error:
        raise SettingsError(f"--config {path}: not valid JSON ({error})") from None
    if is_json and isinstance(data, dict) and isinstance(data.get("config"), dict):
        data = data["config"]  # a model card's config.json: the run's config within
    if not isinstance(data, dict):
        raise SettingsError(f"--config {path}: expected an object of settings")
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if key in PPO_GROUPS and isinstance(value, dict):
            for sub, inner in value.items():
                flat[f"{key}.{sub}"] = inner
        else:
            flat[key] = value
    if "preset" in flat:  # a file written before a preset was renamed means that one
        flat["preset"] = current_preset_name(flat["preset"])
    try:
        return {key: coerce(key, value) for key, value in flat.items()}
    except SettingsError as error:
        raise SettingsError(f"--config {path}: {error}") from None


def apply_settings(config: TrainConfig, settings: dict[str, Any]) -> TrainConfig:
    """A copy of ``config`` with the (checked) dotted ``settings`` applied."""
    top = {k: coerce(k, v) for k, v in settings.items() if "." not in k}
    config = replace(config, **top)
    for group in PPO_GROUPS:
        sub = {
            k.split(".", 1)[1]: coerce(k, v)
            for k, v in settings.items()
            if k.startswith(group + ".")
        }
        if sub:
            config = replace(config, **{group: replace(getattr(config, group), **sub)})
    return config


def differences(config: TrainConfig, settings: dict[str, Any]) -> list[str]:
    """``key=value (checkpoint: old)`` for each setting that changes ``config``."""
    out = []
    for key, value in settings.items():
        group, _, sub = key.partition(".")
        current = getattr(getattr(config, group), sub) if sub else getattr(config, key)
        if coerce(key, value) != current:
            out.append(f"{key}={value!r} (checkpoint: {current!r})")
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(value)  # a TOML basic string is a JSON string


def to_toml(config: TrainConfig) -> str:
    """The config as a TOML file that ``--config`` reads back, each setting under its
    help as a comment."""

    def block(cls: type, values: dict[str, Any], skip: frozenset[str] = frozenset()) -> list[str]:
        lines = []
        docs = field_docs(cls)
        for f in fields(cls):
            if f.name in PPO_GROUPS or f.name in skip:
                continue
            if f.name in docs:
                lines += textwrap.wrap(
                    docs[f.name], 86, initial_indent="# ", subsequent_indent="# "
                )
            lines.append(f"{f.name} = {_toml_value(values[f.name])}")
        return lines

    data = config.to_dict()
    lines = ["# kix train --config: every setting of a run (kix train --print-config)", ""]
    acting = frozenset(f.name for f in fields(AgentConfig))
    lines += ["# --- how the agent acts (what evaluation uses too) ---", ""]
    lines += block(AgentConfig, data)
    lines += ["", "# --- how the run learns ---", ""]
    lines += block(TrainConfig, data, skip=acting)
    for group in PPO_GROUPS:
        lines += ["", f"[{group}]"] + block(PPOConfig, data[group])
    return "\n".join(lines) + "\n"


__all__ = [
    "SettingsError",
    "apply_settings",
    "check_config",
    "coerce",
    "differences",
    "field_docs",
    "parse_assignment",
    "read_config_file",
    "setting_names",
    "setting_range",
    "to_toml",
]
