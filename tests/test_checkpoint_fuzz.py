"""Fuzzing the checkpoint loader: mutated files are refused with one line or load.

A few hundred mutations of one small valid checkpoint (bit flips, truncations, header
length and JSON edits, metadata values replaced by other JSON) go through
``read_checkpoint_info`` and ``load_checkpoint``. Each must either load or raise
:class:`CheckpointError` with a one-line message: any other exception is a loader bug,
and the whole run must stay well under CI's 20 s.
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch

from kix_cli.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    read_checkpoint_info,
    save_checkpoint,
)

SEED = 20_261_215
BUDGET_S = 20.0


def _small_checkpoint() -> bytes:
    """A valid checkpoint with a module, a skill and Adam state, a few KB in all."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2))
    skill = torch.nn.Linear(2, 2)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.ones(1, 3)).sum().backward()
    optimizer.step()
    spec = {"arch": "test-mlp", "config": {"hidden": 4}}
    ckpt = Checkpoint(
        agent="kix-r",
        env="KIX/ObstructedMaze-1Dlhb-v0",
        config={"agent": "kix-r", "frames": 64, "envs": 1},
        counters={"frames": 64, "updates": 1, "stage_frames": {"meta": 64}},
        modules={"meta": net.state_dict(), "skill/open": skill.state_dict()},
        module_specs={"meta": spec, "skill/open": spec},
        skills={"open": {"version": "1", "variant": "kix-r", "arch": "test-mlp", "config": {}}},
        optimizers={"meta": optimizer.state_dict()},
        extra={"skills_from": "bundled"},
    )
    return _saved(ckpt)


def _saved(ckpt: Checkpoint) -> bytes:
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "small.ckpt"
        save_checkpoint(path, ckpt)
        return path.read_bytes()


def _split(data: bytes) -> tuple[dict, bytes]:
    length = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + length]), data[8 + length :]


def _join(header: dict, body: bytes) -> bytes:
    raw = json.dumps(header).encode()
    return len(raw).to_bytes(8, "little") + raw + body


# Values a metadata field or header entry may be replaced with.
ODD_JSON = ["null", "[]", "{}", "1", '"x"', "{", '{"a": []}', '{"state": 1}', "1e999", "[[[["]
ODD_VALUES = [None, [], {}, -1, 2**70, "x", [1, 2], {"data_offsets": "x"}, 1.5, True]


def _mutations(data: bytes, rng: random.Random) -> Iterator[tuple[str, bytes]]:
    header, body = _split(data)
    tensors = [name for name in header if name != "__metadata__"]
    keys = sorted(header["__metadata__"])
    for i in range(120):
        flipped = bytearray(data)
        for _ in range(rng.randint(1, 3)):
            bit = rng.randrange(len(flipped) * 8)
            flipped[bit // 8] ^= 1 << (bit % 8)
        yield f"bit flips #{i}", bytes(flipped)
    for i in range(40):
        yield f"truncated #{i}", data[: rng.randrange(len(data))]
    for i in range(20):
        edited = bytearray(data)
        edited[:8] = rng.choice([0, 1, 2**63, len(data), rng.randrange(2**64)]).to_bytes(
            8, "little"
        )
        yield f"header length #{i}", bytes(edited)
    for i in range(60):
        edited = json.loads(json.dumps(header))
        name = rng.choice(tensors)
        field = rng.choice(["dtype", "shape", "data_offsets", None])
        if field is None:
            del edited[name]
        elif field == "dtype":
            edited[name]["dtype"] = rng.choice(["F16", "I64", "BOOL", "U8", "F64", "XX"])
        elif field == "shape":
            edited[name]["shape"] = rng.choice([[], [0], [1, 2, 3], [-1], [2**40]])
        else:
            start, end = edited[name]["data_offsets"]
            edited[name]["data_offsets"] = rng.choice(
                [[end, start], [start, start], [0, end], [start + 1, end + 1], [-4, end]]
            )
        yield f"tensor {name} {field or 'removed'} #{i}", _join(edited, body)
    for i in range(60):
        edited = json.loads(json.dumps(header))
        key = rng.choice(keys)
        edited["__metadata__"][key] = rng.choice(ODD_JSON)
        yield f"metadata {key} #{i}", _join(edited, body)
    for i in range(20):
        edited = json.loads(json.dumps(header))
        value = rng.choice(ODD_VALUES)
        if rng.random() < 0.5:
            edited["__metadata__"] = value
        else:
            edited[rng.choice(tensors)] = value
        yield f"header value {value!r} #{i}", _join(edited, body)
    # Structured metadata with the right top-level type but wrong insides.
    inner = {
        "kix.modules": ['{"meta": 1}', '{"meta": {"arch": []}}', '{"x": {}}'],
        "kix.skills": ['{"open": 1}', '{"open": {}}', '{"open": {"config": []}}'],
        "kix.optimizers": [
            '{"meta": 1}',
            '{"meta": {"state": []}}',
            '{"meta": {"state": {"x": {}}, "param_groups": []}}',
            '{"meta": {"state": {}, "param_groups": 1}}',
            '{"meta": {"state": {"0": {"exp_avg": {"$tensor": "nope"}}}, "param_groups": []}}',
        ],
        "kix.tensor_sha256": ['{"meta/0.weight": 1}'],
        "kix.counters": ['{"frames": "many"}'],
    }
    for key, values in inner.items():
        for j, value in enumerate(values):
            edited = json.loads(json.dumps(header))
            edited["__metadata__"][key] = value
            yield f"inner {key} #{j}", _join(edited, body)


@pytest.fixture(scope="module")
def valid() -> bytes:
    return _small_checkpoint()


def _check(path: Path, what: str, load: Callable[[Path], object]) -> str:
    try:
        load(path)
    except CheckpointError as error:
        message = str(error)
        assert message and "\n" not in message, f"{what}: not one line: {message!r}"
        return "refused"
    except Exception as error:  # any other exception is a loader bug
        raise AssertionError(f"{what}: {type(error).__name__}: {error}") from error
    return "loaded"


def test_the_valid_checkpoint_loads(valid, tmp_path) -> None:
    path = tmp_path / "valid.ckpt"
    path.write_bytes(valid)
    assert load_checkpoint(path).counters["frames"] == 64


def test_mutated_checkpoints_are_refused_with_one_line_or_load(valid, tmp_path) -> None:
    rng = random.Random(SEED)
    path = tmp_path / "mutated.ckpt"
    started = time.monotonic()
    outcomes: dict[str, int] = {"refused": 0, "loaded": 0}
    count = 0
    for what, data in _mutations(valid, rng):
        path.write_bytes(data)
        for load in (read_checkpoint_info, load_checkpoint):
            outcomes[_check(path, what, load)] += 1
        count += 1
    elapsed = time.monotonic() - started
    assert count >= 300
    assert outcomes["refused"] > count  # most mutations must be caught
    assert elapsed < BUDGET_S, f"{count} mutations took {elapsed:.1f} s"
