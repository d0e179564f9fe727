"""The structure of a safetensors file, checked without safetensors or torch.

Skill weights files and run checkpoints are both safetensors files. Reading the header
here, before safetensors sees the file, tells a missing, truncated, corrupt or pickled
file apart, and gives the metadata without importing torch.

A problem raises :class:`HeaderError`: a :data:`Reason`, a plain one-line message and
the facts in it. Each file kind maps the reason to its own error class, and may word
the message its own way (with a hint on how to fix it) from those facts.

Reading is two steps, so that a caller can check its own metadata in between (a
checkpoint reader first says "this is a skill weights file", even if that file is
also truncated): :func:`read_header` checks the length prefix, the JSON header and
``__metadata__``; :meth:`SafetensorsHeader.check_tensors` checks each tensor's
``data_offsets`` against the data section, then its dtype and shape against its
byte span.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

MAX_HEADER = 100 * 1024 * 1024  # safetensors' own limit

# Bits per element of every dtype safetensors reads (F4 and F6 pack several per byte).
DTYPE_BITS: dict[str, int] = {
    "BOOL": 8,
    "U8": 8,
    "I8": 8,
    "F8_E5M2": 8,
    "F8_E4M3": 8,
    "F8_E4M3FNUZ": 8,
    "F8_E5M2FNUZ": 8,
    "F8_E8M0": 8,
    "F4": 4,
    "F6_E2M3": 6,
    "F6_E3M2": 6,
    "I16": 16,
    "U16": 16,
    "F16": 16,
    "BF16": 16,
    "I32": 32,
    "U32": 32,
    "F32": 32,
    "F64": 64,
    "I64": 64,
    "U64": 64,
    "C64": 64,
}

Reason = Literal[
    "missing",  # no such path
    "not_file",  # a folder or other non-file
    "empty",  # 0 bytes
    "unreadable",  # open() failed
    "pickle",  # a pickle or torch.save zip; facts: pickled (what it looks like)
    "short",  # shorter than the 8-byte length and the header's first byte
    "too_long",  # the length prefix exceeds MAX_HEADER
    "bad_start",  # the header does not start with "{"
    "header_cut",  # the file ends inside the header
    "not_json",  # the header is not UTF-8 JSON
    "bad_metadata",  # __metadata__ is not an object
    "bad_offsets",  # facts: tensor; data_offsets missing, not two integers, or negative
    "bad_range",  # facts: tensor, end, data_size; data_offsets start after their end
    "past_end",  # facts: tensor, end, data_size; the tensor ends past the data section
    "bad_tensor",  # facts: tensor; dtype or shape wrong, or not its byte span
]


class HeaderError(Exception):
    """What is wrong with a file's safetensors structure.

    ``str()`` is a one-line message without the file's name; ``facts`` are the values
    in it, for callers that word it their own way.
    """

    def __init__(self, reason: Reason, message: str, **facts: Any) -> None:
        super().__init__(message)
        self.reason: Reason = reason
        self.facts: dict[str, Any] = facts


@dataclass(frozen=True)
class SafetensorsHeader:
    """A safetensors header whose framing has been checked.

    ``metadata`` holds the string entries of ``__metadata__`` (safetensors allows no
    others); ``tensors`` maps each tensor name to its header entry, checked only by
    :meth:`check_tensors`; ``data_size`` is the length of the data section.
    """

    metadata: dict[str, str]
    tensors: dict[str, Any]
    data_size: int

    def check_tensors(self) -> None:
        """Every tensor's ``data_offsets`` lie in the data section, then every tensor's
        dtype and shape fill exactly its byte span."""
        spans = {}
        # Offsets first, over all tensors: a truncated file says so whichever tensor
        # is also odd.
        for name, entry in self.tensors.items():
            offsets = entry.get("data_offsets") if isinstance(entry, dict) else None
            # Two JSON integers, as safetensors itself requires: int() would take "04",
            # 4.5 or "4", and overflow on 1e400.
            if not (
                isinstance(offsets, list)
                and len(offsets) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) for v in offsets)
            ):
                raise _bad_offsets("bad_offsets", name)
            start, end = offsets
            if start < 0:
                raise _bad_offsets("bad_offsets", name)
            if start > end:
                raise _bad_offsets("bad_range", name, end=end, data_size=self.data_size)
            if end > self.data_size:
                raise HeaderError(
                    "past_end",
                    f"tensor {name!r} ends at byte {end}, the data section has {self.data_size}",
                    tensor=name,
                    end=end,
                    data_size=self.data_size,
                )
            spans[name] = end - start
        for name, entry in self.tensors.items():
            problem = _tensor_problem(entry, spans[name])
            if problem:
                raise HeaderError("bad_tensor", f"tensor {name!r} {problem}", tensor=name)


def _bad_offsets(reason: Reason, name: str, **facts: Any) -> HeaderError:
    return HeaderError(reason, f"tensor {name!r} has no valid data_offsets", tensor=name, **facts)


def _tensor_problem(entry: dict[str, Any], span: int) -> str | None:
    """Why a tensor's dtype and shape do not describe its ``span`` bytes, or None."""
    dtype, shape = entry.get("dtype"), entry.get("shape")
    if dtype is None:
        return "has no dtype"
    if not isinstance(dtype, str) or dtype not in DTYPE_BITS:
        return f"has dtype {dtype!r}, which safetensors does not know"
    if shape is None:
        return "has no shape"
    if not isinstance(shape, list) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
    ):
        return f"has shape {shape!r}, not a list of sizes"
    bits = math.prod(shape) * DTYPE_BITS[dtype]
    if bits % 8 or bits // 8 != span:
        needs = _bytes(bits // 8) if bits % 8 == 0 else f"{bits} bits, not whole bytes"
        return f"is {dtype} of shape {shape} ({needs}) but its data_offsets span {_bytes(span)}"
    return None


def _bytes(count: int) -> str:
    return f"{count} byte" if count == 1 else f"{count} bytes"


def looks_like_pickle(head: bytes) -> str | None:
    """What kind of pickle ``head`` (a file's first 9 bytes) starts, or None."""
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive, as torch.save writes"
    if len(head) >= 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        if len(head) > 8 and head[8:9] == b"{":  # a safetensors header length can start 0x80
            return None
        return f"a pickle (protocol {head[1]})"
    return None


def read_header(path: str | Path) -> SafetensorsHeader:
    """Read and check a safetensors file's length prefix, JSON header and metadata.

    Tensor entries are left to :meth:`SafetensorsHeader.check_tensors`. Raises
    :class:`HeaderError`; nothing past the header is read.
    """
    path = Path(path)
    if not path.exists():
        raise HeaderError("missing", "no such file")
    if not path.is_file():
        raise HeaderError("not_file", "not a file")
    size = path.stat().st_size
    short = f"file is {size} bytes, shorter than a header"
    if size == 0:
        raise HeaderError("empty", short)
    try:
        handle = open(path, "rb")  # noqa: SIM115 - closed by the with below
    except OSError as error:
        strerror = error.strerror or type(error).__name__
        raise HeaderError(
            "unreadable", f"cannot read it ({strerror}); check its permissions"
        ) from None
    with handle:
        head = handle.read(9)
        pickled = looks_like_pickle(head)
        if pickled:
            raise HeaderError(
                "pickle",
                f"not a safetensors file ({pickled}; pickle files are never loaded)",
                pickled=pickled,
            )
        if len(head) < 9:
            raise HeaderError("short", short)
        length = int.from_bytes(head[:8], "little")
        if length > MAX_HEADER:
            raise HeaderError("too_long", f"not a safetensors file (header length {length})")
        if head[8:9] != b"{":
            raise HeaderError("bad_start", "not a safetensors file (header is not JSON)")
        if 8 + length > size:
            raise HeaderError(
                "header_cut", f"header needs {length} bytes, file has {size - 8} after the length"
            )
        handle.seek(8)
        raw = handle.read(length)
    try:
        # A header that starts with "{" and parses is always a JSON object.
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):  # nested past Python's stack
        raise HeaderError("not_json", "not a safetensors file (header is not JSON)") from None
    metadata = header.pop("__metadata__", None)
    if metadata is not None and not isinstance(metadata, dict):
        raise HeaderError("bad_metadata", "__metadata__ is not an object")
    strings = {k: v for k, v in (metadata or {}).items() if isinstance(v, str)}
    return SafetensorsHeader(metadata=strings, tensors=header, data_size=size - 8 - length)
