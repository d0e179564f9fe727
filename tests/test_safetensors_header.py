"""The one safetensors header reader: every reason it refuses a file, and its callers.

:mod:`kix_registry.safetensors_header` tells a missing, truncated, corrupt or pickled
file apart before safetensors (or torch) sees it. These tests guard each refusal
reason on a file built by hand from bytes (8-byte little-endian header length, JSON
header, data), that a valid safetensors file is accepted with its tensors and metadata,
and that both callers (run checkpoints in :mod:`kix_cli.checkpoint`, skill weights in
:mod:`kix_registry.weights`) turn the reader's reasons into their own error classes.
Pickled files are only ever written as raw bytes here, to be refused: never loaded.
"""

from __future__ import annotations

import io
import json
import pickle
import struct
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from kix_registry.errors import UserError
from kix_registry.safetensors_header import (
    MAX_HEADER,
    HeaderError,
    SafetensorsHeader,
    read_header,
)
from kix_registry.weights import TruncatedWeightsError, load_weights, read_metadata
from safetensors.numpy import load_file, save_file

from kix_cli.checkpoint import TruncatedCheckpointError, load_checkpoint, read_checkpoint_info

# --- building files by hand ----------------------------------------------------------------


def frame(header: dict[str, Any] | bytes, data: bytes = b"") -> bytes:
    """A safetensors file's bytes: the header's length (u64 LE), the header, the data."""
    raw = header if isinstance(header, bytes) else json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + data


def write(tmp_path: Path, content: bytes, name: str = "model.safetensors") -> Path:
    path = tmp_path / name
    path.write_bytes(content)
    return path


def one_tensor(entry: dict[str, Any]) -> dict[str, Any]:
    """A header holding one tensor ``x`` described by ``entry``."""
    return {"__metadata__": {"kix.skill": "open"}, "x": entry}


def header_refusal(path: Path) -> HeaderError:
    """The error :func:`read_header` itself raises for ``path`` (first step)."""
    with pytest.raises(HeaderError) as caught:
        read_header(path)
    return caught.value


def tensor_refusal(path: Path) -> HeaderError:
    """The error of the second step: the framing is fine, a tensor entry is not."""
    header = read_header(path)
    with pytest.raises(HeaderError) as caught:
        header.check_tensors()
    return caught.value


# --- the file itself -------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    error = header_refusal(tmp_path / "nowhere.safetensors")
    assert error.reason == "missing"
    assert "no such file" in str(error)


def test_folder_is_not_a_file(tmp_path: Path) -> None:
    folder = tmp_path / "weights.safetensors"
    folder.mkdir()
    error = header_refusal(folder)
    assert error.reason == "not_file"
    assert "not a file" in str(error)


def test_empty_file(tmp_path: Path) -> None:
    error = header_refusal(write(tmp_path, b""))
    assert error.reason == "empty"
    assert "0 bytes" in str(error)


@pytest.mark.parametrize(
    "content",
    [b"{", b"\x02\x00\x00", b"\x02\x00\x00\x00\x00\x00\x00\x00"],
    ids=["1-byte", "3-bytes", "length-only"],
)
def test_shorter_than_a_header(tmp_path: Path, content: bytes) -> None:
    error = header_refusal(write(tmp_path, content))
    assert error.reason == "short"
    assert f"{len(content)} bytes" in str(error)
    assert "shorter than a header" in str(error)


# --- the length prefix and the JSON header ---------------------------------------------------


def test_length_prefix_over_the_limit(tmp_path: Path) -> None:
    length = MAX_HEADER + 1
    error = header_refusal(write(tmp_path, struct.pack("<Q", length) + b"{}"))
    assert error.reason == "too_long"
    assert "not a safetensors file" in str(error)
    assert str(length) in str(error)


def test_length_prefix_at_the_limit_is_not_too_long(tmp_path: Path) -> None:
    # Exactly the limit is allowed: this file is only cut off, not absurd.
    error = header_refusal(write(tmp_path, struct.pack("<Q", MAX_HEADER) + b"{}"))
    assert error.reason == "header_cut"


@pytest.mark.parametrize("raw", [b"[]", b' {"a": 1}', b"\x00\x00", b"null"])
def test_header_not_starting_with_a_brace(tmp_path: Path, raw: bytes) -> None:
    error = header_refusal(write(tmp_path, frame(raw)))
    assert error.reason == "bad_start"
    assert "not a safetensors file" in str(error)
    assert "JSON" in str(error)


def test_header_cut_off(tmp_path: Path) -> None:
    raw = json.dumps({"x": {"dtype": "U8", "shape": [4], "data_offsets": [0, 4]}}).encode()
    content = frame(raw, b"abcd")[: 8 + len(raw) // 2]
    error = header_refusal(write(tmp_path, content))
    assert error.reason == "header_cut"
    message = str(error)
    assert f"needs {len(raw)} bytes" in message
    assert f"has {len(raw) // 2}" in message


@pytest.mark.parametrize(
    "raw",
    [b'{"x": {"dtype": "U8",', b"{'x': 1}", b'{"x": 1}}', b'{"\xff\xfe": 1}'],
    ids=["unclosed", "single-quotes", "trailing", "not-utf8"],
)
def test_header_not_json(tmp_path: Path, raw: bytes) -> None:
    error = header_refusal(write(tmp_path, frame(raw)))
    assert error.reason == "not_json"
    assert "not a safetensors file" in str(error)
    assert "not JSON" in str(error)


@pytest.mark.parametrize("metadata", [["kix.skill", "open"], "open", 3])
def test_metadata_not_an_object(tmp_path: Path, metadata: Any) -> None:
    error = header_refusal(write(tmp_path, frame({"__metadata__": metadata})))
    assert error.reason == "bad_metadata"
    assert "__metadata__" in str(error)
    assert "not an object" in str(error)


# --- tensor entries (second step) -------------------------------------------------------------


@pytest.mark.parametrize(
    "offsets",
    [None, [0], [0, 2, 4], [-1, 3], "ab", {"start": 0, "end": 4}],
    ids=["missing", "one", "three", "negative", "string", "object"],
)
def test_bad_data_offsets(tmp_path: Path, offsets: Any) -> None:
    entry: dict[str, Any] = {"dtype": "U8", "shape": [4]}
    if offsets is not None:
        entry["data_offsets"] = offsets
    error = tensor_refusal(write(tmp_path, frame(one_tensor(entry), b"abcd")))
    assert error.reason == "bad_offsets"
    assert error.facts["tensor"] == "x"
    assert "'x'" in str(error)
    assert "data_offsets" in str(error)


def test_reversed_data_offsets(tmp_path: Path) -> None:
    entry = {"dtype": "U8", "shape": [2], "data_offsets": [4, 2]}
    error = tensor_refusal(write(tmp_path, frame(one_tensor(entry), b"abcd")))
    assert error.reason == "bad_range"
    assert error.facts == {"tensor": "x", "end": 2, "data_size": 4}
    assert "'x'" in str(error)
    assert "data_offsets" in str(error)


def test_tensor_ending_past_the_data(tmp_path: Path) -> None:
    entry = {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}
    error = tensor_refusal(write(tmp_path, frame(one_tensor(entry), b"\0" * 10)))
    assert error.reason == "past_end"
    assert error.facts == {"tensor": "x", "end": 16, "data_size": 10}
    message = str(error)
    assert "'x'" in message
    assert "16" in message
    assert "10" in message


def test_offsets_are_checked_before_dtypes(tmp_path: Path) -> None:
    # A truncated file says so, whichever other tensor is also odd.
    header = {
        "odd": {"dtype": "NOPE", "shape": [1], "data_offsets": [0, 1]},
        "cut": {"dtype": "U8", "shape": [8], "data_offsets": [1, 9]},
    }
    error = tensor_refusal(write(tmp_path, frame(header, b"\0" * 4)))
    assert error.reason == "past_end"
    assert error.facts["tensor"] == "cut"


@pytest.mark.parametrize(
    ("entry", "words"),
    [
        ({"dtype": "U8", "shape": [3]}, ["U8", "[3]", "3 bytes", "4 bytes"]),
        ({"dtype": "F32", "shape": [2]}, ["F32", "[2]", "8 bytes", "4 bytes"]),
        ({"dtype": "F4", "shape": [3]}, ["F4", "12 bits", "not whole bytes"]),
        ({"dtype": "F128", "shape": [1]}, ["F128", "does not know"]),
        ({"shape": [4]}, ["no dtype"]),
        ({"dtype": "U8"}, ["no shape"]),
        ({"dtype": "U8", "shape": [-4]}, ["shape", "not a list of sizes"]),
        ({"dtype": "U8", "shape": [True, 4]}, ["shape", "not a list of sizes"]),
        ({"dtype": "U8", "shape": 4}, ["shape", "not a list of sizes"]),
    ],
    ids=["short", "long", "bits", "dtype", "no-dtype", "no-shape", "negative", "bool", "int"],
)
def test_dtype_and_shape_not_filling_the_span(
    tmp_path: Path, entry: dict[str, Any], words: list[str]
) -> None:
    entry = {**entry, "data_offsets": [0, 4]}
    error = tensor_refusal(write(tmp_path, frame(one_tensor(entry), b"abcd")))
    assert error.reason == "bad_tensor"
    assert error.facts["tensor"] == "x"
    message = str(error)
    assert "'x'" in message
    for word in words:
        assert word in message


# --- pickles, refused unread -----------------------------------------------------------------


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_pickle_is_refused(tmp_path: Path, protocol: int) -> None:
    content = pickle.dumps({"w": [1.0, 2.0]}, protocol=protocol)
    error = header_refusal(write(tmp_path, content, "model.pkl"))
    assert error.reason == "pickle"
    assert error.facts["pickled"] == f"a pickle (protocol {protocol})"
    assert "not a safetensors file" in str(error)
    assert "never loaded" in str(error)


def test_torch_save_zip_is_refused(tmp_path: Path) -> None:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:  # the layout torch.save writes
        archive.writestr("archive/data.pkl", pickle.dumps({"w": [1.0]}, protocol=2))
        archive.writestr("archive/version", "3\n")
    error = header_refusal(write(tmp_path, buffer.getvalue(), "model.pt"))
    assert error.reason == "pickle"
    assert "zip" in error.facts["pickled"]
    assert "torch.save" in str(error)
    assert "never loaded" in str(error)


def test_header_length_that_looks_like_a_pickle_opcode_is_read(tmp_path: Path) -> None:
    # 0x280 = 640: the prefix starts 0x80 0x02, as a protocol 2 pickle does.
    raw = json.dumps({"x": {"dtype": "U8", "shape": [4], "data_offsets": [0, 4]}}).encode()
    path = write(tmp_path, frame(raw.ljust(0x280), b"abcd"))
    assert path.read_bytes()[:2] == b"\x80\x02"
    header = read_header(path)
    header.check_tensors()
    assert list(header.tensors) == ["x"]


# --- a valid file ----------------------------------------------------------------------------


def test_valid_file_is_read_back(tmp_path: Path) -> None:
    tensors = {
        "w": np.arange(6, dtype=np.float32).reshape(2, 3),
        "b": np.array([1, -2, 3], dtype=np.int64),
        "s": np.array(7, dtype=np.uint8),
    }
    metadata = {"kix.skill": "open", "kix.config": json.dumps({"hidden": 8})}
    path = tmp_path / "open.kix-r.safetensors"
    save_file(tensors, str(path), metadata=metadata)

    header = read_header(path)
    assert isinstance(header, SafetensorsHeader)
    assert header.metadata == metadata
    assert set(header.tensors) == set(tensors)
    assert header.tensors["w"]["dtype"] == "F32"
    assert header.tensors["w"]["shape"] == [2, 3]
    assert header.tensors["b"]["dtype"] == "I64"
    assert header.tensors["s"]["shape"] == []
    assert header.data_size == sum(array.nbytes for array in tensors.values())
    header.check_tensors()  # accepted: returns, raises nothing

    loaded = load_file(str(path))
    for name, array in tensors.items():
        np.testing.assert_array_equal(loaded[name], array)


def test_non_string_metadata_values_are_left_out(tmp_path: Path) -> None:
    header = {"__metadata__": {"kix.skill": "open", "frames": 12}, "x": {}}
    assert read_header(write(tmp_path, frame(header))).metadata == {"kix.skill": "open"}


# --- values safetensors refuses that int() and json.loads would not ----------------------


@pytest.mark.parametrize("offsets", [["0", "4"], "04", [0, 4.5]], ids=["strings", "str", "float"])
def test_offsets_that_are_not_integers(tmp_path: Path, offsets: Any) -> None:
    entry = {"dtype": "U8", "shape": [4], "data_offsets": offsets}
    error = tensor_refusal(write(tmp_path, frame(one_tensor(entry), b"abcd")))
    assert error.reason == "bad_offsets"


@pytest.mark.parametrize("end", [b"1e400", b"Infinity"])
def test_infinite_offset(tmp_path: Path, end: bytes) -> None:
    raw = b'{"x": {"dtype": "U8", "shape": [4], "data_offsets": [0, ' + end + b"]}}"
    error = tensor_refusal(write(tmp_path, frame(raw, b"abcd")))
    assert error.reason == "bad_offsets"


def test_deeply_nested_header(tmp_path: Path) -> None:
    depth = 100_000
    raw = b'{"x": ' + b"[" * depth + b"]" * depth + b"}"
    error = header_refusal(write(tmp_path, frame(raw)))
    assert error.reason == "not_json"


# --- each caller's own error class -----------------------------------------------------------


CHECKPOINT_METADATA = {
    "kix.format_version": "1",
    "kix.kind": "checkpoint",
    "kix.agent": "kix-r",
    "kix.env": "MiniGrid-Empty-5x5-v0",
    **{f"kix.{key}": "{}" for key in ("config", "counters", "modules", "skills")},
    **{f"kix.{key}": "{}" for key in ("optimizers", "extra", "tensor_sha256", "versions")},
    "kix.created": "2024-01-01T00:00:00+00:00",
    "kix.sha256": "0" * 64,
}


@pytest.fixture(params=["in-data", "in-header"])
def truncated(request: pytest.FixtureRequest, tmp_path: Path) -> tuple[Path, str]:
    """A checkpoint-shaped file cut short (an interrupted copy), and the reader's reason."""
    whole = tmp_path / "whole.ckpt"
    save_file({"meta/w": np.ones((4, 4), dtype=np.float32)}, str(whole), CHECKPOINT_METADATA)
    content = whole.read_bytes()
    length = int.from_bytes(content[:8], "little")
    keep = len(content) - 5 if request.param == "in-data" else 8 + length // 2
    path = write(tmp_path, content[:keep], "run.ckpt")
    with pytest.raises(HeaderError) as caught:
        read_header(path).check_tensors()
    expected = "past_end" if request.param == "in-data" else "header_cut"
    assert caught.value.reason == expected
    return path, expected


def _one_line_error(read: Callable[[Path], Any], path: Path, error: type[Exception]) -> str:
    """What ``read(path)`` raises: ``error``, a user error of one line naming ``path``."""
    with pytest.raises(error) as caught:
        read(path)
    message = str(caught.value)
    assert isinstance(caught.value, UserError)
    assert "\n" not in message
    assert str(path) in message
    return message


@pytest.mark.parametrize("read", [read_checkpoint_info, load_checkpoint])
def test_checkpoint_reports_a_truncated_file(
    truncated: tuple[Path, str], read: Callable[[Path], Any]
) -> None:
    message = _one_line_error(read, truncated[0], TruncatedCheckpointError)
    assert "truncated" in message
    assert "copy it again" in message


@pytest.mark.parametrize("read", [read_metadata, load_weights])
def test_weights_report_a_truncated_file(
    truncated: tuple[Path, str], read: Callable[[Path], Any]
) -> None:
    path, reason = truncated
    message = _one_line_error(read, path, TruncatedWeightsError)
    assert ("ends at byte" if reason == "past_end" else "header needs") in message
