"""The run checkpoint: one safetensors file holding every network and optimizer of a run.

A ``*.ckpt`` file is a safetensors file, so loading it runs no code: nothing is ever
pickled, and ``torch.load`` is never called. Tensors are namespaced by module:

====================================  ===============================================
``meta/<param>``                      the meta-policy's ``state_dict``
``base/<param>``                      the BASE agent's ``state_dict``
``skill/<name>/<param>``              each interaction skill's policy ``state_dict``
``<module>/<param>``                  any other module the caller stores
``optim/<opt>/<index>/<key>``         optimizer tensor state (Adam's ``exp_avg``, ...)
``optim/<opt>/groups/<i>/<key>``      a tensor-valued optimizer hyper-parameter
====================================  ===============================================

Metadata values are strings (safetensors allows nothing else); structured ones are JSON:

==========================  =========================================================
``kix.format_version``      :data:`FORMAT_VERSION`; other versions are refused
``kix.kind``                ``checkpoint``; tells it apart from a skill weights file
``kix.agent``               ``kix-r``, ``kix-a`` or ``base``
``kix.env``                 the environment id it was trained on
``kix.config``              JSON: the full training config
``kix.counters``            JSON: frames, episodes, updates, per-stage frames, ...
``kix.modules``             JSON: per module, its architecture and config
``kix.skills``              JSON: per skill, its weights metadata (see below)
``kix.optimizers``          JSON: per optimizer, its non-tensor state
``kix.extra``               JSON: anything else, e.g. ``{"skills_from": ...}``
``kix.created``             ISO-8601 UTC time the file was written
``kix.sha256``              sha256 over all tensors (:func:`~kix_registry.weights.tensor_sha256`)
``kix.tensor_sha256``       JSON: per-tensor sha256, so a mismatch names its tensor
``kix.versions``            JSON: python's and the libraries' versions and kix's git
                            commit when the file was written
                            (:func:`~kix_cli.provenance.runtime_versions`; older files
                            have fewer keys)
==========================  =========================================================

A skill's metadata is what :func:`~kix_registry.weights.save_weights` needs to write it
as a standalone weights file: ``skill``, ``version``, ``variant``, ``arch``, ``config``,
``obs_spec``, ``trained_on``, ``frames``, ``created`` and ``sha256`` (of the skill's own
tensors, equal to the ``kix.sha256`` of the exported weights file).

Writes are atomic (temporary file in the same folder, fsync, ``os.replace``). Every
error is a :class:`CheckpointError` whose message is one line naming the file, what is
wrong and how to fix it. torch is imported only when tensors are read or written, so
:func:`read_checkpoint_info` works on the header alone.
"""

from __future__ import annotations

import copy
import datetime as _dt
import json
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kix_registry.errors import UserError
from kix_registry.safetensors_header import HeaderError, Reason, read_header
from kix_registry.skill import weights_filename
from kix_registry.weights import (
    PREFIX,
    WeightsMetadata,
    atomic_write_bytes,
    tensor_sha256,
)

from kix_cli.provenance import runtime_versions

if TYPE_CHECKING:
    import torch
    from kix_registry.policy import Builder

FORMAT_VERSION = "1"
KIND = "checkpoint"
AGENTS = ("kix-r", "kix-a", "base")
SKILL_PREFIX = "skill/"
OPTIM_PREFIX = "optim/"
_JSON_KEYS = ("config", "counters", "modules", "skills", "optimizers", "extra")
_REQUIRED = ("agent", "env", *_JSON_KEYS, "created", "sha256")
_SKILL_REQUIRED = ("version", "variant", "arch", "config")


class CheckpointError(UserError, ValueError):
    """Any problem with a run checkpoint; the message is one line."""


class CheckpointNotFoundError(CheckpointError):
    """The checkpoint file does not exist (or is a folder): a bad path, exit code 2."""

    exit_code = 2


class CorruptCheckpointError(CheckpointError):
    """Not a readable safetensors file, or its kix metadata is missing or malformed."""


class TruncatedCheckpointError(CorruptCheckpointError):
    """The file is shorter than its own header says (an interrupted copy)."""


class PickleCheckpointError(CheckpointError):
    """A pickle or ``torch.save`` file; these are never loaded."""


class NotACheckpointError(CheckpointError):
    """A valid safetensors file that is not a run checkpoint (e.g. skill weights)."""


class CheckpointVersionError(CheckpointError):
    """Written in a checkpoint format this version of kix cannot read."""


class CheckpointChecksumError(CheckpointError):
    """The tensor data do not match the recorded sha256."""


@dataclass
class Checkpoint:
    """Everything a run needs to resume, evaluate or hand its skills to another run.

    ``modules`` maps ``"meta"``, ``"base"``, ``"skill/<name>"`` (or any other name) to a
    ``state_dict``; ``module_specs`` has the same keys, each ``{"arch": ..., "config":
    {...}}`` as the caller passes it. ``skills`` maps each skill name to its metadata
    (see the module docstring); every ``skill/<name>`` module has an entry and vice
    versa. ``optimizers`` maps a name to ``optimizer.state_dict()``. ``created`` is set
    by :func:`load_checkpoint`; :func:`save_checkpoint` always writes the current time.
    """

    agent: str
    env: str
    config: dict[str, Any] = field(default_factory=dict)
    counters: dict[str, Any] = field(default_factory=dict)
    modules: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)
    module_specs: dict[str, dict[str, Any]] = field(default_factory=dict)
    skills: dict[str, dict[str, Any]] = field(default_factory=dict)
    optimizers: dict[str, dict[str, Any]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    created: str = ""

    def skill_names(self) -> list[str]:
        """The skills stored, sorted."""
        return sorted(self.skills)

    def skill_state(self, name: str) -> dict[str, torch.Tensor]:
        """One skill's ``state_dict``; a missing skill names the ones there are."""
        module = SKILL_PREFIX + name
        if module not in self.modules:
            have = ", ".join(self.skill_names()) or "none"
            raise CheckpointError(f"checkpoint has no skill {name!r} (skills: {have})")
        return self.modules[module]

    def observation_mismatch(self) -> str | None:
        """Why this checkpoint's networks cannot read the observations kix feeds them
        (a skill's stored ``obs_spec`` or input width, BASE's image shape, the
        meta-policy's node or edge features), or ``None`` when they can."""
        from kix_registry.policy import DEFAULT_ARCH, ArchitectureError, PolicySpec

        from kix_cli.knowledge.graphs import RELATIONS, TYPE_FEATURES

        def built_spec(spec: Mapping[str, Any]) -> dict[str, Any]:
            try:
                policy = PolicySpec(spec.get("arch", DEFAULT_ARCH), spec.get("config", {}))
                return policy.obs_spec()
            except ArchitectureError:
                return {}  # building it fails later, with its own message

        fed = PolicySpec().obs_spec()
        for name in self.skill_names():
            spec = self.module_specs.get(SKILL_PREFIX + name) or self.skills[name]
            for stored in (self.skills[name].get("obs_spec") or {}, built_spec(spec)):
                for key in ("shape", "channels"):
                    if key in stored and stored[key] != fed[key]:
                        return (
                            f"skill {name!r} was trained on observations with {key} "
                            f"{stored[key]}; kix feeds {fed[key]}"
                        )
        if "base" in self.module_specs:
            spec = self.module_specs["base"]
            shape = built_spec(spec).get("shape")
            image = [3, *fed["shape"][1:]]  # MiniGrid's image, without the target channel
            if shape is not None and shape != image:
                return f"the BASE policy reads images of shape {shape}; kix feeds {image}"
        meta = (self.module_specs.get("meta") or {}).get("config", {})
        edges = len(RELATIONS) + int(bool(meta.get("colour_relation", False)))
        for key, fed_width in (("node_features", TYPE_FEATURES), ("edge_features", edges)):
            if key in meta and meta[key] != fed_width:
                return (
                    f"the meta-policy reads {meta[key]} {key.replace('_', ' ')}; "
                    f"kix's type graphs have {fed_width}"
                )
        return None


# --- skill metadata ---------------------------------------------------------------------


def skill_metadata(metadata: WeightsMetadata) -> dict[str, Any]:
    """A weights file's metadata in the form a checkpoint stores per skill."""
    return {
        "skill": metadata.skill,
        "version": metadata.skill_version,
        "variant": metadata.variant,
        "arch": metadata.arch,
        "config": dict(metadata.config),
        "obs_spec": dict(metadata.obs_spec),
        "trained_on": metadata.trained_on,
        "frames": int(metadata.frames),
        "created": metadata.created,
        "sha256": metadata.sha256,
    }


def _normalise_skill(name: str, meta: Any, where: str) -> dict[str, Any]:
    """Accept a :class:`WeightsMetadata`, its ``to_strings()`` form or a plain dict."""
    if isinstance(meta, WeightsMetadata):
        meta = skill_metadata(meta)
    if not isinstance(meta, Mapping):
        raise CheckpointError(f"{where}: metadata of skill {name!r} is not a dict")
    meta = dict(meta)
    if any(key.startswith(PREFIX) for key in meta):  # WeightsMetadata.to_strings()
        try:
            meta = skill_metadata(WeightsMetadata.from_strings(meta, f"skill {name!r}"))
        except ValueError as error:
            raise CheckpointError(f"{where}: {error}") from None
    if meta.get("skill", name) != name:
        raise CheckpointError(f"{where}: skill {name!r} has metadata of skill {meta['skill']!r}")
    missing = [key for key in _SKILL_REQUIRED if key not in meta]
    if missing:
        raise CheckpointError(
            f"{where}: metadata of skill {name!r} lacks {missing[0]!r}; "
            f"give {', '.join(_SKILL_REQUIRED)}"
        )
    if not isinstance(meta["config"], Mapping):
        raise CheckpointError(f"{where}: config of skill {name!r} is not a dict")
    try:
        frames = int(meta.get("frames", 0))
    except (TypeError, ValueError):
        raise CheckpointError(f"{where}: frames of skill {name!r} is not an integer") from None
    return {
        **meta,
        "skill": name,
        "version": str(meta["version"]),
        "variant": str(meta["variant"]),
        "arch": str(meta["arch"]),
        "config": dict(meta["config"]),
        "obs_spec": dict(meta.get("obs_spec") or {}),
        "trained_on": str(meta.get("trained_on") or ""),
        "frames": frames,
        "created": str(meta.get("created") or ""),
    }


# --- optimizer state <-> tensors + JSON ---------------------------------------------------


def _encode(value: Any, name: str, tensors: dict[str, Any], where: str) -> Any:
    """JSON for ``value``; tensors go to ``tensors[name]`` and leave a reference."""
    import torch

    if isinstance(value, torch.Tensor):
        tensors[name] = value
        return {"$tensor": name}
    if isinstance(value, tuple):
        return {"$tuple": [_encode(v, f"{name}/{i}", tensors, where) for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, f"{name}/{i}", tensors, where) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        if not all(isinstance(key, str) for key in value):
            raise CheckpointError(f"{where}: {name} has non-string keys; cannot store it")
        return {key: _encode(v, f"{name}/{key}", tensors, where) for key, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise CheckpointError(f"{where}: {name} is a {type(value).__name__}, not storable")


def _decode(value: Any, tensors: Mapping[str, Any]) -> Any:
    if isinstance(value, list):
        return [_decode(v, tensors) for v in value]
    if isinstance(value, dict):
        if set(value) == {"$tensor"}:
            return tensors[value["$tensor"]]
        if set(value) == {"$tuple"}:
            return tuple(_decode(v, tensors) for v in value["$tuple"])
        return {key: _decode(v, tensors) for key, v in value.items()}
    return value


def _encode_optimizer(
    name: str, state_dict: Mapping[str, Any], tensors: dict[str, Any], where: str
) -> dict[str, Any]:
    """Split ``optimizer.state_dict()`` into ``optim/<name>/...`` tensors and JSON."""
    base = OPTIM_PREFIX + name
    unknown = sorted(set(state_dict) - {"state", "param_groups"})
    if unknown or "param_groups" not in state_dict:
        raise CheckpointError(
            f"{where}: optimizer {name!r} is not a torch optimizer state_dict "
            f"({'unexpected key ' + repr(unknown[0]) if unknown else 'no param_groups'})"
        )
    state = {}
    for index, entry in dict(state_dict.get("state", {})).items():
        if not isinstance(index, int) or not isinstance(entry, Mapping):
            raise CheckpointError(f"{where}: optimizer {name!r} state key {index!r} is not an int")
        state[str(index)] = _encode(entry, f"{base}/{index}", tensors, where)
    groups = [
        _encode(group, f"{base}/groups/{i}", tensors, where)
        for i, group in enumerate(state_dict["param_groups"])
    ]
    return {"state": state, "param_groups": groups}


def _decode_optimizer(encoded: Mapping[str, Any], tensors: Mapping[str, Any]) -> dict[str, Any]:
    """What ``optimizer.load_state_dict()`` accepts."""
    return {
        "state": {int(index): _decode(entry, tensors) for index, entry in encoded["state"].items()},
        "param_groups": _decode(encoded["param_groups"], tensors),
    }


def _tensor_refs(value: Any) -> list[str]:
    if isinstance(value, list):
        return [name for v in value for name in _tensor_refs(v)]
    if isinstance(value, dict):
        if set(value) == {"$tensor"}:
            return [value["$tensor"]]
        return [name for v in value.values() for name in _tensor_refs(v)]
    return []


# --- saving -------------------------------------------------------------------------------


def _check_module_name(name: Any, where: str) -> None:
    if (
        not isinstance(name, str)
        or not name
        or name.startswith("/")
        or name.endswith("/")
        or "//" in name
        or name == "optim"
        or name.startswith(OPTIM_PREFIX)
    ):
        raise CheckpointError(f"{where}: bad module name {name!r}; use e.g. meta, skill/open")


def _json(value: Any, what: str, where: str) -> str:
    try:
        return json.dumps(value, sort_keys=True)
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{where}: {what} is not JSON ({error})") from None


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> None:
    """Write ``ckpt`` to ``path`` atomically: readers see the old file or the new one.

    Everything is checked and serialised in memory first, so a bad checkpoint never
    replaces a good file; the parent folder is created if needed.
    """
    import torch
    from safetensors.torch import save

    path = Path(path)
    where = f"checkpoint {path}"
    if ckpt.agent not in AGENTS:
        raise CheckpointError(
            f"{where}: agent must be one of {', '.join(AGENTS)}, not {ckpt.agent!r}"
        )
    tensors: dict[str, Any] = {}
    for module, state in ckpt.modules.items():
        _check_module_name(module, where)
        for param, tensor in state.items():
            if not isinstance(tensor, torch.Tensor):
                raise CheckpointError(
                    f"{where}: {module}/{param} is a {type(tensor).__name__}, not a tensor"
                )
            tensors[f"{module}/{param}"] = tensor
    stray = sorted(set(ckpt.module_specs) - set(ckpt.modules))
    if stray:
        raise CheckpointError(f"{where}: module_specs names {stray[0]!r}, which has no state")
    skill_modules = {
        m.removeprefix(SKILL_PREFIX) for m in ckpt.modules if m.startswith(SKILL_PREFIX)
    }
    for name in sorted(skill_modules ^ set(ckpt.skills)):
        has = "weights but no metadata" if name in skill_modules else "metadata but no weights"
        raise CheckpointError(f"{where}: skill {name!r} has {has}; give both")
    skills = {}
    for name, meta in ckpt.skills.items():
        if "/" in name or not name:
            raise CheckpointError(f"{where}: bad skill name {name!r}")
        skills[name] = _normalise_skill(name, meta, where)
        skills[name]["sha256"] = tensor_sha256(ckpt.modules[SKILL_PREFIX + name])[0]
    optimizers = {}
    for name, state_dict in ckpt.optimizers.items():
        if not isinstance(name, str) or not name or "/" in name:
            raise CheckpointError(f"{where}: bad optimizer name {name!r}")
        optimizers[name] = _encode_optimizer(name, state_dict, tensors, where)

    # Fresh, contiguous CPU storage per tensor: safetensors refuses shared storage.
    tensors = {n: t.detach().to("cpu").contiguous().clone() for n, t in tensors.items()}
    overall, per_tensor = tensor_sha256(tensors)
    versions = runtime_versions()  # None for what is missing; never raises
    values = {
        "format_version": FORMAT_VERSION,
        "kind": KIND,
        "agent": ckpt.agent,
        "env": str(ckpt.env),
        "config": _json(ckpt.config, "config", where),
        "counters": _json(ckpt.counters, "counters", where),
        "modules": _json(
            {m: ckpt.module_specs.get(m, {}) for m in ckpt.modules}, "module_specs", where
        ),
        "skills": _json(skills, "skills", where),
        "optimizers": _json(optimizers, "optimizer state", where),
        "extra": _json(ckpt.extra, "extra", where),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "sha256": overall,
        "tensor_sha256": json.dumps(per_tensor, sort_keys=True),
        "versions": json.dumps(versions, sort_keys=True),
    }
    data = save(tensors, metadata={PREFIX + key: value for key, value in values.items()})
    atomic_write_bytes(path, data)


# --- reading ------------------------------------------------------------------------------


_TRUNCATED = "the file is truncated, copy it again"
_NOT_SAFETENSORS = "not a safetensors file; give a .ckpt written by kix"
# Per reason, the error class and its wording: "{message}" is the reader's own, the
# other fields are its facts.
_HEADER_ERRORS: dict[Reason, tuple[type[CheckpointError], str]] = {
    "missing": (CheckpointNotFoundError, "no such file; check the path"),
    "not_file": (CheckpointNotFoundError, "not a file; give the .ckpt file itself"),
    "empty": (CorruptCheckpointError, "empty file; re-save it or use another checkpoint"),
    "unreadable": (CheckpointError, "{message}"),
    "pickle": (
        PickleCheckpointError,
        "{pickled}; pickle files are never loaded; re-save as a kix checkpoint",
    ),
    "short": (TruncatedCheckpointError, "{message}; copy it again"),
    "too_long": (CorruptCheckpointError, _NOT_SAFETENSORS),
    "bad_start": (CorruptCheckpointError, _NOT_SAFETENSORS),
    "header_cut": (TruncatedCheckpointError, "{message}; " + _TRUNCATED),
    "not_json": (
        CorruptCheckpointError,
        "header is not JSON, not a safetensors file; give a .ckpt written by kix",
    ),
    "bad_metadata": (CorruptCheckpointError, "{message}"),
    "bad_offsets": (CorruptCheckpointError, "{message}; re-save the checkpoint"),
    # A start after the end is a damaged header, not a cut file (weights say the same).
    "bad_range": (CorruptCheckpointError, "{message}; re-save the checkpoint"),
    "past_end": (TruncatedCheckpointError, "{message}; " + _TRUNCATED),
    "bad_tensor": (CorruptCheckpointError, "{message}; re-save the checkpoint"),
}


def _checkpoint_error(error: HeaderError, where: str) -> CheckpointError:
    kind, wording = _HEADER_ERRORS[error.reason]
    return kind(f"{where}: " + wording.format(message=error, **error.facts))


def _read_header(path: Path) -> tuple[dict[str, str], dict[str, Any]]:
    """Check the file's structure and kind: (kix metadata, tensor entries). No torch."""
    where = f"checkpoint {path}"
    try:
        header = read_header(path)
    except HeaderError as error:
        raise _checkpoint_error(error, where) from None
    meta = header.metadata

    # The kind comes before the tensors: a skill weights file is named as one even when
    # it is also truncated.
    kind = meta.get(PREFIX + "kind")
    if kind != KIND:
        if kind is None and PREFIX + "skill" in meta:
            variant = meta.get(PREFIX + "variant", "?")
            raise NotACheckpointError(
                f"{where}: a skill weights file (skill {meta[PREFIX + 'skill']!r}, {variant}), "
                "not a run checkpoint; put it into one with `kix skills import`"
            )
        what = f"kix.kind is {kind!r}" if kind else "it has no kix checkpoint metadata"
        raise NotACheckpointError(
            f"{where}: a safetensors file but not a kix run checkpoint ({what}); "
            "give a .ckpt written by kix"
        )
    version = meta.get(PREFIX + "format_version")
    if version != FORMAT_VERSION:
        raise CheckpointVersionError(
            f"{where}: checkpoint format version {version!r}, this kix reads {FORMAT_VERSION!r}; "
            "use the kix version that wrote it"
        )
    missing = [PREFIX + key for key in _REQUIRED if PREFIX + key not in meta]
    if missing:
        raise CorruptCheckpointError(
            f"{where}: metadata lacks {missing[0]}; re-save the checkpoint"
        )
    if meta[PREFIX + "agent"] not in AGENTS:  # saving refuses these too
        raise CorruptCheckpointError(
            f"{where}: kix.agent is {meta[PREFIX + 'agent']!r}, not one of {', '.join(AGENTS)}; "
            "the metadata was edited, use another copy"
        )

    try:
        header.check_tensors()
    except HeaderError as error:
        raise _checkpoint_error(error, where) from None
    return meta, header.tensors


def _parse(meta: Mapping[str, str], where: str) -> dict[str, Any]:
    """The JSON metadata values, each checked to be an object."""
    parsed: dict[str, Any] = {}
    for key in (*_JSON_KEYS, "tensor_sha256", "versions"):
        try:
            value = json.loads(meta.get(PREFIX + key, "{}"))
        except ValueError:
            value = None
        if not isinstance(value, dict):
            raise CorruptCheckpointError(
                f"{where}: {PREFIX}{key} is not a JSON object; re-save the checkpoint"
            )
        parsed[key] = value
    return parsed


def _check_specs(specs: Mapping[str, Any], where: str) -> None:
    for name, spec in specs.items():
        if not isinstance(spec, dict) or not isinstance(spec.get("config", {}), dict):
            raise CorruptCheckpointError(
                f"{where}: kix.modules entry {name!r} is not an object with a config object; "
                "use another copy"
            )
        _check_module_name(name, where)


def read_checkpoint_info(path: str | Path) -> dict[str, Any]:
    """The checkpoint's metadata from its header alone: no tensor is read, torch not needed.

    Keys: ``path``, ``format_version``, ``agent``, ``env``, ``created``, ``config``,
    ``counters``, ``modules`` (specs), ``skills``, ``optimizers`` (names), ``extra``,
    ``versions``, ``sha256`` and ``tensors`` (how many).
    """
    path = Path(path)
    meta, header = _read_header(path)
    parsed = _parse(meta, f"checkpoint {path}")
    _check_specs(parsed["modules"], f"checkpoint {path}")
    return {
        "path": str(path),
        "format_version": meta[PREFIX + "format_version"],
        "agent": meta[PREFIX + "agent"],
        "env": meta[PREFIX + "env"],
        "created": meta[PREFIX + "created"],
        "config": parsed["config"],
        "counters": parsed["counters"],
        "modules": parsed["modules"],
        "skills": parsed["skills"],
        "optimizers": sorted(parsed["optimizers"]),
        "extra": parsed["extra"],
        "versions": parsed["versions"],
        "sha256": meta[PREFIX + "sha256"],
        "tensors": len(header),
    }


def _module_of(tensor: str, modules: list[str]) -> str | None:
    """The longest stored module name that ``tensor`` lies under."""
    best = None
    for module in modules:
        if tensor.startswith(module + "/") and (best is None or len(module) > len(best)):
            best = module
    return best


# What malformed metadata of the right JSON type raises while a checkpoint is assembled
# (a list where a dict belongs, a string where a number does).
_MALFORMED = (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError)


def _malformed(path: Path, error: Exception) -> CorruptCheckpointError:
    text = str(error).strip().splitlines()
    detail = f"{type(error).__name__}: {text[0]}" if text else type(error).__name__
    return CorruptCheckpointError(
        f"checkpoint {path}: its kix metadata is malformed ({detail}); use another copy"
    )


def load_checkpoint(path: str | Path, *, map_optimizers: bool = True) -> Checkpoint:
    """Read and verify a checkpoint (checksums included) into a :class:`Checkpoint`.

    ``map_optimizers=False`` leaves the ``optim/`` tensors unread and ``optimizers``
    empty, for evaluation and skill export; the tensors read are still verified.
    Whatever is wrong with the file, the error is a :class:`CheckpointError`.
    """
    path = Path(path)
    try:
        return _load_checkpoint(path, map_optimizers)
    except CheckpointError:
        raise
    except _MALFORMED as error:
        raise _malformed(path, error) from None


def _load_checkpoint(path: Path, map_optimizers: bool) -> Checkpoint:
    from safetensors import SafetensorError, safe_open

    where = f"checkpoint {path}"
    meta, header = _read_header(path)
    parsed = _parse(meta, where)
    _check_specs(parsed["modules"], where)
    module_names = list(parsed["modules"])
    wanted = [n for n in header if map_optimizers or not n.startswith(OPTIM_PREFIX)]
    try:
        with safe_open(str(path), framework="pt") as handle:
            tensors = {name: handle.get_tensor(name) for name in wanted}
    except SafetensorError as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CorruptCheckpointError(f"{where}: {message}; re-save the checkpoint") from None

    overall, per_tensor = tensor_sha256(tensors)
    recorded = parsed["tensor_sha256"]
    bad = sorted(n for n in per_tensor if recorded.get(n) != per_tensor[n])
    bad += sorted(set(recorded) - set(header))  # a tensor removed from the file
    if bad or (len(wanted) == len(header) and overall != meta[PREFIX + "sha256"]):
        which = f"tensor {bad[0]!r}" if bad else "the tensor set"
        raise CheckpointChecksumError(
            f"{where}: {which} does not match the recorded kix.sha256; "
            "the file is damaged, use another copy"
        )

    modules: dict[str, dict[str, Any]] = {name: {} for name in module_names}
    optim_tensors = {}
    for name, tensor in tensors.items():
        if name.startswith(OPTIM_PREFIX):
            optim_tensors[name] = tensor
            continue
        module = _module_of(name, module_names)
        if module is None:
            raise CorruptCheckpointError(
                f"{where}: tensor {name!r} belongs to no module in kix.modules; re-save it"
            )
        modules[module][name[len(module) + 1 :]] = tensor

    optimizers = {}
    if map_optimizers:
        for name, encoded in parsed["optimizers"].items():
            refs = _tensor_refs(encoded)
            lost = [ref for ref in refs if ref not in optim_tensors]
            if lost or not isinstance(encoded, dict) or "state" not in encoded:
                raise CorruptCheckpointError(
                    f"{where}: optimizer {name!r} state is incomplete"
                    + (f" (no tensor {lost[0]!r})" if lost else "")
                    + "; re-save the checkpoint"
                )
            optimizers[name] = _decode_optimizer(encoded, optim_tensors)

    skills = {}
    for name, skill in parsed["skills"].items():
        skills[name] = _normalise_skill(name, skill, where)
    return Checkpoint(
        agent=meta[PREFIX + "agent"],
        env=meta[PREFIX + "env"],
        config=parsed["config"],
        counters=parsed["counters"],
        modules=modules,
        module_specs={m: dict(spec) for m, spec in parsed["modules"].items()},
        skills=skills,
        optimizers=optimizers,
        extra=parsed["extra"],
        created=meta[PREFIX + "created"],
    )


# --- skills in and out --------------------------------------------------------------------


def skill_weights_file_from_checkpoint(
    ckpt: Checkpoint,
    name: str,
    out_path: str | Path,
    *,
    architectures: Mapping[str, Builder] | None = None,
) -> Path:
    """Write one skill as a standalone weights file, its metadata carried over.

    ``out_path`` is a folder (the file is then ``<name>.<variant>.safetensors``, the
    name skill weights are looked up by) or the file itself. The weights are loaded
    into the network their metadata describes (``strict=True``) before anything is
    written, so a mismatched skill never reaches the output. Returns the file written.
    """
    from kix_registry.policy import ArchitectureError, PolicySpec
    from kix_registry.weights import save_weights, state_mismatch

    state = ckpt.skill_state(name)
    meta = _normalise_skill(name, ckpt.skills.get(name), "checkpoint")
    spec = PolicySpec(meta["arch"], meta["config"])
    try:
        module = spec.build(architectures)
        mismatch = state_mismatch(module.state_dict(), state)
        if mismatch:  # name the tensor and both shapes, not torch's first line
            raise CheckpointError(
                f"skill {name!r} in the checkpoint does not fit {meta['arch']}: {mismatch}"
            )
        module.load_state_dict(state, strict=True)
    except (ArchitectureError, RuntimeError) as error:
        first = str(error).strip().splitlines()[0]
        raise CheckpointError(
            f"skill {name!r} in the checkpoint does not fit {meta['arch']}: {first}"
        ) from None
    out_path = Path(out_path)
    if out_path.is_dir():
        out_path = out_path / weights_filename(name, meta["variant"])
    save_weights(
        out_path,
        state,
        skill=name,
        skill_version=meta["version"],
        variant=meta["variant"],
        spec=spec,
        trained_on=meta["trained_on"],
        frames=meta["frames"],
        created=meta["created"] or None,
    )
    return out_path


def _first_difference(a: Mapping[str, Any], b: Mapping[str, Any]) -> str:
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            return f"{key}: {a.get(key)!r} vs {b.get(key)!r}"
    return "none"


def checkpoint_with_skill(
    ckpt: Checkpoint,
    name: str,
    state_dict: Mapping[str, torch.Tensor],
    skill_meta: Mapping[str, Any] | WeightsMetadata,
    add: bool = False,
    source_only: bool = False,
) -> Checkpoint:
    """A copy of ``ckpt`` with skill ``name`` replaced (import and transfer use this).

    The new weights must be a drop-in replacement: a skill the checkpoint already has
    (its meta-policy's interaction set is fixed), the same variant, architecture and
    config, and the same tensor names, shapes and dtypes. Anything else raises
    :class:`CheckpointError`; ``ckpt`` itself is never changed. With ``add`` a skill
    the checkpoint lacks may come in too (``kix transfer`` adds a plugin's skill on
    top of another run's), checked only for its variant here: the run that adopts it
    checks its tensors against the installed skill's network. ``source_only``: the
    copy is only a source of skills for another run (``kix transfer``), so the
    counters' figures about the skill's old weights are dropped and its frames are
    the new file's (a checkpoint that is resumed keeps them: they say its pretraining
    is done).
    """
    if add and name not in ckpt.skills:
        new = _normalise_skill(name, skill_meta, "weights")
        if new["variant"] != ckpt.agent:
            raise CheckpointError(
                f"skill {name!r}: {new['variant']} weights, the checkpoint is {ckpt.agent}; "
                f"give {weights_filename(name, ckpt.agent)} instead"
            )
        return _with_skill(ckpt, name, state_dict, new, source_only)
    old_state = ckpt.skill_state(name)
    old = _normalise_skill(name, ckpt.skills.get(name), "checkpoint")
    new = _normalise_skill(name, skill_meta, "weights")
    if new["variant"] != old["variant"]:
        raise CheckpointError(
            f"skill {name!r}: {new['variant']} weights, the checkpoint uses {old['variant']}; "
            f"import {weights_filename(name, old['variant'])} instead"
        )
    if new["arch"] != old["arch"]:
        raise CheckpointError(
            f"skill {name!r}: architecture {new['arch']!r}, the checkpoint uses {old['arch']!r}"
        )
    if new["config"] != old["config"]:
        raise CheckpointError(
            f"skill {name!r}: {new['arch']} config differs from the checkpoint's "
            f"({_first_difference(new['config'], old['config'])})"
        )
    extra_names = sorted(set(state_dict) - set(old_state))
    missing = sorted(set(old_state) - set(state_dict))
    if extra_names or missing:
        what = f"unexpected tensor {extra_names[0]!r}" if extra_names else f"no {missing[0]!r}"
        raise CheckpointError(f"skill {name!r}: {what} for {old['arch']}")
    for param, tensor in state_dict.items():
        expected = old_state[param]
        if tuple(tensor.shape) != tuple(expected.shape) or tensor.dtype != expected.dtype:
            raise CheckpointError(
                f"skill {name!r}: tensor {param!r} is {list(tensor.shape)} {tensor.dtype}, "
                f"the checkpoint has {list(expected.shape)} {expected.dtype}"
            )
    return _with_skill(ckpt, name, state_dict, new, source_only)


# The counters' per-skill figures (kix_cli.training.run.RunCounters) about a skill's
# weights; they no longer apply once other weights replace them.
_SKILL_COUNTERS = (
    "skill_success",
    "inherited_skill_frames",
    "inherited_pretrain_frames",
    "inherited_finetune_frames",
    "inherited_trained_on",
    "finetune_frames",
)


def _with_skill(
    ckpt: Checkpoint,
    name: str,
    state_dict: Mapping[str, torch.Tensor],
    new: dict[str, Any],
    forget_counters: bool,
) -> Checkpoint:
    modules = dict(ckpt.modules)
    modules[SKILL_PREFIX + name] = {p: t.detach().clone() for p, t in state_dict.items()}
    module_specs = dict(ckpt.module_specs)
    module_specs[SKILL_PREFIX + name] = {
        **module_specs.get(SKILL_PREFIX + name, {}),
        "arch": new["arch"],
        "config": new["config"],
    }
    skills = dict(ckpt.skills)
    skills[name] = new
    counters = copy.deepcopy(dict(ckpt.counters))
    for key in _SKILL_COUNTERS if forget_counters else ():
        if isinstance(counters.get(key), dict):
            counters[key].pop(name, None)
    if forget_counters and isinstance(counters.get("stage_frames", {}).get("skills"), dict):
        counters["stage_frames"]["skills"].pop(name, None)
    return replace(
        ckpt, modules=modules, module_specs=module_specs, skills=skills, counters=counters
    )
