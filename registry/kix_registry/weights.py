"""The skill weights file: one safetensors file per skill and agent variant.

All metadata values are strings (safetensors allows nothing else), under namespaced
keys; structured values are JSON strings:

==========================  =========================================================
``kix.format_version``      :data:`FORMAT_VERSION`; other versions are refused
``kix.skill``               the skill name, e.g. ``open``
``kix.skill_version``       the skill's version when the weights were saved
``kix.variant``             ``kix-a`` or ``kix-r``
``kix.arch``                architecture name, e.g. ``kix-cnn``
``kix.config``              JSON: the completed architecture config
``kix.obs_spec``            JSON: the observation the network expects
``kix.trained_on``          what it was trained on (env ids), free text
``kix.frames``              training frames, a decimal integer
``kix.created``             ISO-8601 UTC creation time
``kix.sha256``              sha256 over all tensors (see :func:`tensor_sha256`)
``kix.tensor_sha256``       JSON: per-tensor sha256, so a mismatch names its tensor
``kix.versions``            JSON: library versions that wrote the file
==========================  =========================================================

Reading validates the file structure itself (:mod:`kix_registry.safetensors_header`)
before handing it to safetensors, so a truncated file and a corrupt one give different
errors. Loading reads the metadata
first, builds the network from it, then loads the tensors with ``strict=True``. Writes
are atomic (temporary file in the same folder, fsync, ``os.replace``). Nothing is ever
pickled or passed to ``torch.load``.
"""

from __future__ import annotations

import datetime as _dt
import glob
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, BinaryIO

from kix_registry.errors import UserError
from kix_registry.policy import ArchitectureError, Builder, PolicySpec
from kix_registry.safetensors_header import HeaderError, read_header

try:
    import fcntl
except ImportError:  # Windows: writes stay atomic, stale temporaries stay
    fcntl = None  # type: ignore[assignment]

FORMAT_VERSION = "1"
PREFIX = "kix."
_REQUIRED = (
    "format_version",
    "skill",
    "skill_version",
    "variant",
    "arch",
    "config",
    "obs_spec",
    "trained_on",
    "frames",
    "created",
    "sha256",
)


class WeightsError(UserError, ValueError):
    """Any problem with a skill weights file; the message is one line."""


class WeightsNotFoundError(WeightsError):
    """The weights file does not exist: a bad path, exit code 2."""

    exit_code = 2


class CorruptWeightsError(WeightsError):
    """Not a readable safetensors file, or its kix metadata is missing or malformed."""


class TruncatedWeightsError(WeightsError):
    """The file is shorter than its own header says."""


class FormatVersionError(WeightsError):
    """Written in a kix weights format this version cannot read."""


class SkillMismatchError(WeightsError):
    """The file holds weights for another skill or agent variant."""


class ChecksumError(WeightsError):
    """The tensor data do not match the recorded sha256."""


class TensorMismatchError(WeightsError):
    """A tensor is missing, unexpected or of the wrong dtype for the network."""


class ShapeMismatchError(TensorMismatchError):
    """A tensor's shape differs from what the network built from the metadata expects."""


@dataclass(frozen=True)
class WeightsMetadata:
    """The kix metadata of one weights file."""

    skill: str
    skill_version: str
    variant: str
    arch: str
    config: dict[str, Any]
    obs_spec: dict[str, Any]
    trained_on: str = ""
    frames: int = 0
    created: str = ""
    sha256: str = ""
    tensor_sha256: dict[str, str] = field(default_factory=dict)
    versions: dict[str, str] = field(default_factory=dict)
    format_version: str = FORMAT_VERSION

    @property
    def spec(self) -> PolicySpec:
        return PolicySpec(self.arch, self.config)

    def to_strings(self) -> dict[str, str]:
        """The safetensors ``__metadata__`` mapping."""
        values = {
            "format_version": self.format_version,
            "skill": self.skill,
            "skill_version": self.skill_version,
            "variant": self.variant,
            "arch": self.arch,
            "config": json.dumps(self.config, sort_keys=True),
            "obs_spec": json.dumps(self.obs_spec, sort_keys=True),
            "trained_on": self.trained_on,
            "frames": str(int(self.frames)),
            "created": self.created,
            "sha256": self.sha256,
            "tensor_sha256": json.dumps(self.tensor_sha256, sort_keys=True),
            "versions": json.dumps(self.versions, sort_keys=True),
        }
        return {PREFIX + key: value for key, value in values.items()}

    @classmethod
    def from_strings(cls, raw: Mapping[str, str] | None, where: str) -> WeightsMetadata:
        """Parse ``__metadata__``; ``where`` labels error messages."""
        raw = dict(raw or {})
        # The version comes first: another format may well lack keys this one requires.
        version = raw.get(PREFIX + "format_version")
        if version is not None and version != FORMAT_VERSION:
            raise FormatVersionError(
                f"{where}: weights format version {version!r}, this kix reads {FORMAT_VERSION!r}"
            )
        missing = [PREFIX + key for key in _REQUIRED if PREFIX + key not in raw]
        if missing:
            raise CorruptWeightsError(f"{where}: not a kix weights file (missing {missing[0]})")

        def parsed(key: str, kind: type) -> Any:
            try:
                value = json.loads(raw.get(PREFIX + key, "{}"))
            except ValueError:
                value = None
            if not isinstance(value, kind):
                raise CorruptWeightsError(f"{where}: {PREFIX}{key} is not a JSON {kind.__name__}")
            return value

        try:
            frames = int(raw[PREFIX + "frames"])
        except ValueError:
            raise CorruptWeightsError(f"{where}: {PREFIX}frames is not an integer") from None
        return cls(
            skill=raw[PREFIX + "skill"],
            skill_version=raw[PREFIX + "skill_version"],
            variant=raw[PREFIX + "variant"],
            arch=raw[PREFIX + "arch"],
            config=parsed("config", dict),
            obs_spec=parsed("obs_spec", dict),
            trained_on=raw[PREFIX + "trained_on"],
            frames=frames,
            created=raw[PREFIX + "created"],
            sha256=raw[PREFIX + "sha256"],
            tensor_sha256=parsed("tensor_sha256", dict),
            versions=parsed("versions", dict),
            format_version=version,
        )


@dataclass(frozen=True)
class LoadedWeights:
    """A network rebuilt from a weights file, and that file's metadata."""

    module: Any
    metadata: WeightsMetadata
    path: Path


def _label(path: Path, skill: str | None = None, variant: str | None = None) -> str:
    who = f"skill {skill!r}" + (f" ({variant})" if variant else "") if skill else "weights"
    return f"{who} [{path}]"


def _tensor_bytes(tensor: Any) -> bytes:
    flat = tensor.detach().cpu().contiguous().reshape(-1)
    import torch

    return flat.view(dtype=torch.uint8).numpy().tobytes()


def tensor_sha256(tensors: Mapping[str, Any]) -> tuple[str, dict[str, str]]:
    """(overall, per-tensor) sha256 of torch tensors, independent of dict order.

    Overall: sha256 over, for each name in sorted order, ``name``, dtype, shape and the
    raw little-endian bytes, separated by NUL bytes. Per tensor: sha256 of its bytes.
    """
    overall = hashlib.sha256()
    per_tensor: dict[str, str] = {}
    for name in sorted(tensors):
        tensor = tensors[name]
        data = _tensor_bytes(tensor)
        per_tensor[name] = hashlib.sha256(data).hexdigest()
        for part in (
            name,
            str(tensor.dtype).removeprefix("torch."),
            json.dumps(list(tensor.shape)),
        ):
            overall.update(part.encode() + b"\0")
        overall.update(data)
    return overall.hexdigest(), per_tensor


def library_versions() -> dict[str, str]:
    """Versions of the libraries that write weights files."""
    from importlib.metadata import PackageNotFoundError, version

    versions = {}
    for dist in ("kix-registry", "torch", "safetensors"):
        try:
            versions[dist] = version(dist)
        except PackageNotFoundError:
            continue
    return versions


def _try_lock(fd: int) -> bool:
    """Take an exclusive lock on ``fd`` without waiting; False when someone holds it."""
    if fcntl is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Delete the temporary files that crashed writes of ``path`` left behind.

    Every writer holds an exclusive ``flock`` on its temporary file until the rename,
    so a temporary nobody holds belongs to a dead process. Another process's write in
    progress is never touched. Returns what was removed.
    """
    path = Path(path)
    removed: list[Path] = []
    if fcntl is None:  # no way to tell a live write from a dead one
        return removed
    try:
        candidates = list(path.parent.glob(f".{glob.escape(path.name)}.*.tmp"))
    except OSError:
        return removed
    return remove_unheld(candidates, Path.unlink)


def remove_unheld(
    candidates: list[Path], remove: Callable[[Path], Any], flags: int = os.O_RDONLY
) -> list[Path]:
    """``remove`` each of ``candidates`` that no process holds an ``flock`` on (each
    opened with ``flags``, locked without waiting, and removed only while the name is
    still what was locked); returns what was removed. Where ``fcntl`` does not exist,
    everything counts as unheld: callers check first."""
    removed: list[Path] = []
    for candidate in candidates:
        try:
            fd = os.open(candidate, flags)
        except OSError:
            continue  # renamed or removed meanwhile
        try:
            if not _try_lock(fd):
                continue  # a live process holds it
            # The name may have been renamed into place since it was opened.
            if os.stat(candidate).st_ino == os.fstat(fd).st_ino:
                remove(candidate)
                removed.append(candidate)
        except OSError:
            continue
        finally:
            os.close(fd)
    return removed


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """Write a file so that readers see the old one or the new one, never half of it.

    ``write`` fills an open binary file; it goes to a uniquely named temporary file in
    the same folder (so concurrent writers of one target never share a temporary),
    which is fsynced and renamed over ``path``. The writer holds an ``flock`` on its
    temporary until the rename, which lets :func:`remove_stale_temporaries` (called
    first) delete those of crashed writes. Any failure removes the temporary and
    leaves ``path`` as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    while True:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)  # waits only for a cleaner mid-check
            if os.fstat(fd).st_nlink == 0:  # a cleaner took it for stale: start again
                os.close(fd)
                continue
        break
    try:
        # mkstemp makes the file private (0600); give it the permissions an ordinary
        # new file would have, so shared weights and checkpoints stay readable.
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(os.dup(fd), "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    finally:
        os.close(fd)  # releases the lock, after the rename
    try:  # persist the rename itself; not possible on every platform
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
    return path


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never half."""
    atomic_write(path, lambda handle: handle.write(data))


def state_mismatch(expected: Mapping[str, Any], found: Mapping[str, Any]) -> str | None:
    """The first way ``found`` (tensors) cannot be loaded into a network whose
    ``state_dict()`` is ``expected``: a missing or unexpected tensor, or one of another
    shape or dtype, named with what was expected and what was found. None if it fits.
    """
    for name, tensor in expected.items():
        if name not in found:
            return f"tensor {name!r} is missing (expected shape {list(tensor.shape)})"
        other = found[name]
        if tuple(other.shape) != tuple(tensor.shape):
            return f"tensor {name!r} has shape {list(other.shape)}, expected {list(tensor.shape)}"
        if other.dtype != tensor.dtype:
            return f"tensor {name!r} is {other.dtype}, expected {tensor.dtype}"
    unexpected = sorted(set(found) - set(expected))
    if unexpected:
        return f"unexpected tensor {unexpected[0]!r}"
    return None


def write_weights(
    path: str | Path, tensors: Mapping[str, Any], metadata: WeightsMetadata
) -> WeightsMetadata:
    """Write ``tensors`` with ``metadata`` (checksums recomputed); returns what was written."""
    from safetensors.torch import save

    tensors = {name: t.detach().cpu().contiguous() for name, t in tensors.items()}
    overall, per_tensor = tensor_sha256(tensors)
    metadata = replace(metadata, sha256=overall, tensor_sha256=per_tensor)
    atomic_write_bytes(Path(path), save(tensors, metadata=metadata.to_strings()))
    return metadata


def save_weights(
    path: str | Path,
    module_or_state: Any,
    *,
    skill: str,
    skill_version: str,
    variant: str,
    spec: PolicySpec | None = None,
    trained_on: str = "",
    frames: int = 0,
    created: str | None = None,
) -> WeightsMetadata:
    """Save a skill network (or its ``state_dict``) with complete kix metadata."""
    spec = spec or PolicySpec()
    state = (
        module_or_state.state_dict() if hasattr(module_or_state, "state_dict") else module_or_state
    )
    metadata = WeightsMetadata(
        skill=skill,
        skill_version=skill_version,
        variant=variant,
        arch=spec.arch,
        config=spec.resolved_config(),
        obs_spec=spec.obs_spec(),
        trained_on=trained_on,
        frames=int(frames),
        created=created or _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        versions=library_versions(),
    )
    return write_weights(path, state, metadata)


def _weights_error(error: HeaderError, where: str) -> WeightsError:
    """The weights error for a structural problem, in the reader's own words."""
    if error.reason in ("missing", "not_file"):
        return WeightsNotFoundError(f"{where}: no such weights file")
    if error.reason == "unreadable":
        return WeightsError(f"{where}: {error}")
    truncated = error.reason in ("empty", "short", "header_cut", "past_end")
    kind = TruncatedWeightsError if truncated else CorruptWeightsError
    return kind(f"{where}: {error}")


def _read_header(path: Path) -> dict[str, str]:
    """Check the safetensors structure; returns the file's string metadata."""
    try:
        header = read_header(path)
    except HeaderError as error:
        raise _weights_error(error, _label(path)) from None
    meta = header.metadata
    try:
        header.check_tensors()
    except HeaderError as error:
        where = _label(path, meta.get(PREFIX + "skill"), meta.get(PREFIX + "variant"))
        raise _weights_error(error, where) from None
    return meta


def read_metadata(path: str | Path, *, skill: str | None = None) -> WeightsMetadata:
    """The kix metadata of a weights file, checked but without importing torch.

    With ``skill`` set, a file for another skill raises :class:`SkillMismatchError`.
    """
    path = Path(path)
    raw = _read_header(path)
    where = _label(path, raw.get(PREFIX + "skill"), raw.get(PREFIX + "variant"))
    metadata = WeightsMetadata.from_strings(raw, where)
    if skill is not None and metadata.skill != skill:
        raise SkillMismatchError(
            f"{where}: holds weights for skill {metadata.skill!r}, not {skill!r}"
        )
    return metadata


def load_weights(
    path: str | Path,
    *,
    skill: str | None = None,
    variant: str | None = None,
    architectures: Mapping[str, Builder] | None = None,
) -> LoadedWeights:
    """Rebuild a skill network from a weights file: metadata, then build, then strict load."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    _read_header(path)  # structure first: truncated and corrupt files get their own errors
    try:
        with safe_open(str(path), framework="pt") as handle:
            raw = handle.metadata()
            where = _label(
                path, (raw or {}).get(PREFIX + "skill"), (raw or {}).get(PREFIX + "variant")
            )
            metadata = WeightsMetadata.from_strings(raw, where)
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except SafetensorError as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise CorruptWeightsError(f"{_label(path, skill, variant)}: {message}") from None
    if skill is not None and metadata.skill != skill:
        raise SkillMismatchError(
            f"{where}: holds weights for skill {metadata.skill!r}, not {skill!r}"
        )
    if variant is not None and metadata.variant != variant:
        raise SkillMismatchError(
            f"{where}: holds {metadata.variant!r} weights, not {variant!r} ones"
        )

    overall, per_tensor = tensor_sha256(tensors)
    if overall != metadata.sha256:
        bad = sorted(n for n in per_tensor if metadata.tensor_sha256.get(n) != per_tensor[n])
        which = f"tensor {bad[0]!r}" if bad else "the tensor set"
        raise ChecksumError(f"{where}: {which} does not match the recorded kix.sha256")

    try:
        module = metadata.spec.build(architectures)
    except ArchitectureError as error:
        raise CorruptWeightsError(f"{where}: {error}") from None
    expected = module.state_dict()
    for name, tensor in expected.items():
        if name not in tensors:
            raise TensorMismatchError(f"{where}: tensor {name!r} is missing for {metadata.arch}")
        found = tensors[name]
        if tuple(found.shape) != tuple(tensor.shape):
            raise ShapeMismatchError(
                f"{where}: tensor {name!r} has shape {list(found.shape)}, "
                f"{metadata.arch} with this config expects {list(tensor.shape)}"
            )
        if found.dtype != tensor.dtype:
            raise TensorMismatchError(
                f"{where}: tensor {name!r} is {found.dtype}, {metadata.arch} expects {tensor.dtype}"
            )
    unexpected = sorted(set(tensors) - set(expected))
    if unexpected:
        raise TensorMismatchError(
            f"{where}: unexpected tensor {unexpected[0]!r} for {metadata.arch}"
        )
    module.load_state_dict(tensors, strict=True)
    return LoadedWeights(module=module, metadata=metadata, path=path)


def resave(
    source: str | Path,
    destination: str | Path,
    tensors: Mapping[str, Any] | None = None,
    **changes: Any,
) -> WeightsMetadata:
    """Copy a weights file, carrying its metadata over (safetensors would drop it).

    ``tensors`` replaces the weights (the checksums are recomputed); ``changes``
    updates metadata fields, e.g. ``frames=`` after more training.
    """
    from safetensors.torch import load_file

    metadata = read_metadata(source)
    if tensors is None:
        load_weights(source)  # verify before copying, so a bad file is never propagated
        tensors = load_file(str(source))
    return write_weights(destination, tensors, replace(metadata, **changes))
