"""The run checkpoint file: round trip, atomic writes, refusals, skill export and import."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys

import pytest
import torch
from kix_registry import PolicySpec
from kix_registry.weights import PREFIX, read_metadata, save_weights
from safetensors.torch import load_file, save
from typer.testing import CliRunner

from kix_cli.checkpoint import (
    Checkpoint,
    CheckpointChecksumError,
    CheckpointError,
    CheckpointNotFoundError,
    CheckpointVersionError,
    CorruptCheckpointError,
    NotACheckpointError,
    PickleCheckpointError,
    TruncatedCheckpointError,
    checkpoint_with_skill,
    load_checkpoint,
    read_checkpoint_info,
    save_checkpoint,
    skill_weights_file_from_checkpoint,
)
from kix_cli.cli import build_app
from kix_cli.cli.errors import KixError

SKILLS = ("open", "pickup")
SPEC = PolicySpec()


def _skill_meta(name: str) -> dict:
    return {
        "skill": name,
        "version": "0.1.0",
        "variant": "kix-r",
        "arch": SPEC.arch,
        "config": SPEC.resolved_config(),
        "obs_spec": SPEC.obs_spec(),
        "trained_on": "MiniGrid-ObstructedMaze-1Dl-v0",
        "frames": 2048,
        "created": "2025-01-01T00:00:00+00:00",
    }


def _adam(model: torch.nn.Module, steps: int) -> torch.optim.Adam:
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2, betas=(0.8, 0.99))
    for _ in range(steps):
        _step(model, optimizer)
    return optimizer


def _step(model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> None:
    x = torch.linspace(-1, 1, 12).reshape(3, 4)
    optimizer.zero_grad()
    (model(x) ** 2).sum().backward()
    optimizer.step()


def make_checkpoint(seed: int = 0) -> tuple[Checkpoint, torch.nn.Linear]:
    torch.manual_seed(seed)
    meta = torch.nn.Linear(4, 3)
    optimizer = _adam(meta, 3)
    modules = {"meta": meta.state_dict(), "base": {"w": torch.arange(6.0).reshape(2, 3)}}
    for name in SKILLS:
        modules[f"skill/{name}"] = SPEC.build().state_dict()
    ckpt = Checkpoint(
        agent="kix-r",
        env="MiniGrid-ObstructedMaze-1Dl-v0",
        config={"lr": 1e-2, "stages": [{"frames": 10}], "nested": {"a": None}},
        counters={"frames": 4096, "episodes": 12, "updates": 3, "stage_frames": [4096]},
        modules=modules,
        module_specs={"meta": {"arch": "linear", "config": {"in": 4, "out": 3}}},
        skills={name: _skill_meta(name) for name in SKILLS},
        optimizers={"meta": optimizer.state_dict()},
        extra={"skills_from": None},
    )
    return ckpt, meta


@pytest.fixture
def saved(tmp_path):
    ckpt, _ = make_checkpoint()
    path = tmp_path / "run.ckpt"
    save_checkpoint(path, ckpt)
    return path, ckpt


def assert_one_line(error: Exception, path) -> None:
    message = str(error)
    assert "\n" not in message and str(path) in message, message


# --- round trip ---------------------------------------------------------------------------


def test_round_trip_keeps_every_field_and_every_bit(saved):
    path, ckpt = saved
    loaded = load_checkpoint(path)
    for field in ("agent", "env", "config", "counters", "extra"):
        assert getattr(loaded, field) == getattr(ckpt, field)
    assert loaded.created
    assert set(loaded.modules) == set(ckpt.modules)
    for module, state in ckpt.modules.items():
        assert sorted(loaded.modules[module]) == sorted(state)
        for name, tensor in state.items():
            got = loaded.modules[module][name]
            assert got.dtype == tensor.dtype and torch.equal(got, tensor)
    assert loaded.module_specs["meta"] == ckpt.module_specs["meta"]
    assert loaded.module_specs["skill/open"] == {}
    assert loaded.skill_names() == list(SKILLS)
    for name in SKILLS:
        assert {k: v for k, v in loaded.skills[name].items() if k != "sha256"} == _skill_meta(name)
    assert torch.equal(
        loaded.skill_state("open")["actor.2.bias"], ckpt.modules["skill/open"]["actor.2.bias"]
    )
    groups = loaded.optimizers["meta"]["param_groups"]
    assert groups == ckpt.optimizers["meta"]["param_groups"]
    assert groups[0]["betas"] == (0.8, 0.99)  # tuples stay tuples
    assert sorted(loaded.optimizers["meta"]["state"]) == [0, 1]
    assert not load_checkpoint(path, map_optimizers=False).optimizers
    with pytest.raises(CheckpointError, match=r"no skill 'fly' \(skills: open, pickup\)"):
        loaded.skill_state("fly")


def test_tensors_are_namespaced_by_module(saved):
    path, _ = saved
    names = set(load_file(str(path)))
    assert {"meta/weight", "base/w", "skill/open/actor.0.weight", "optim/meta/0/exp_avg"} <= names
    assert "optim/meta/1/step" in names and "optim/meta/0/exp_avg_sq" in names


def test_resumed_adam_step_is_bit_identical(tmp_path):
    ckpt, model = make_checkpoint()
    optimizer = _adam(model, 0)
    optimizer.load_state_dict(ckpt.optimizers["meta"])  # the uninterrupted one, at step 3
    save_checkpoint(tmp_path / "a.ckpt", ckpt)

    loaded = load_checkpoint(tmp_path / "a.ckpt")
    resumed = torch.nn.Linear(4, 3)
    resumed.load_state_dict(loaded.modules["meta"])
    resumed_optimizer = torch.optim.Adam(resumed.parameters(), lr=0.5)
    resumed_optimizer.load_state_dict(loaded.optimizers["meta"])
    for _ in range(2):
        _step(model, optimizer)
        _step(resumed, resumed_optimizer)
    for a, b in zip(model.parameters(), resumed.parameters()):
        assert torch.equal(a, b)
    assert resumed_optimizer.param_groups[0]["lr"] == 1e-2


def _resumed(
    path, model: torch.nn.Module, optimizer: torch.optim.Optimizer, make_optimizer
) -> tuple[torch.nn.Linear, torch.optim.Optimizer]:
    """``model`` and ``optimizer`` saved to ``path`` and loaded into a fresh copy
    (``make_optimizer(parameters)`` builds its optimiser), as a resumed run is."""
    ckpt = Checkpoint(
        agent="base",
        env="e",
        modules={"base": model.state_dict()},
        optimizers={"adam": optimizer.state_dict()},
    )
    save_checkpoint(path, ckpt)
    loaded = load_checkpoint(path)
    resumed = torch.nn.Linear(4, 3)
    resumed.load_state_dict(loaded.modules["base"])
    resumed_optimizer = make_optimizer(resumed.parameters())
    resumed_optimizer.load_state_dict(loaded.optimizers["adam"])
    return resumed, resumed_optimizer


def test_uninterrupted_and_resumed_runs_agree(tmp_path):
    """Save after k steps, load into a fresh optimizer, one more step on both."""
    torch.manual_seed(3)
    a = torch.nn.Linear(4, 3)
    opt_a = torch.optim.Adam(a.parameters(), lr=1e-3)
    for _ in range(4):
        _step(a, opt_a)
    b, opt_b = _resumed(
        tmp_path / "b.ckpt", a, opt_a, lambda params: torch.optim.Adam(params, lr=1e-3)
    )
    _step(a, opt_a)
    _step(b, opt_b)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


def test_a_packed_optimiser_saved_and_resumed_steps_as_if_uninterrupted(tmp_path):
    """Every learner's optimiser (PackedAdam, whose state is views of packed buffers)
    goes through a checkpoint file and on with the same bits as the one that never
    stopped."""
    from kix_cli.learning.packed_adam import clip_and_step
    from kix_cli.learning.ppo import adam

    def step(model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> None:
        x = torch.linspace(-1, 1, 12).reshape(3, 4)
        optimizer.zero_grad(set_to_none=True)
        (model(x) ** 2).sum().backward()
        clip_and_step(optimizer, list(model.parameters()), 0.5)

    torch.manual_seed(4)
    a = torch.nn.Linear(4, 3)
    opt_a = adam(a.parameters(), 1e-2)
    for _ in range(5):
        step(a, opt_a)
    b, opt_b = _resumed(tmp_path / "p.ckpt", a, opt_a, lambda params: adam(params, 1e-2))
    for _ in range(3):
        step(a, opt_a)
        step(b, opt_b)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert float(opt_b.state[b.weight]["step"]) == float(opt_a.state[a.weight]["step"]) == 8.0


def test_shared_and_strided_tensors_are_saved(tmp_path):
    weight = torch.arange(12.0).reshape(3, 4)
    ckpt = Checkpoint(
        agent="base",
        env="e",
        modules={"base": {"w": weight, "view": weight[:, 1], "t": weight.t()}},
    )
    save_checkpoint(tmp_path / "c.ckpt", ckpt)
    state = load_checkpoint(tmp_path / "c.ckpt").modules["base"]
    assert torch.equal(state["view"], weight[:, 1]) and torch.equal(state["t"], weight.t())


def test_info_reads_the_header_without_torch(saved):
    path, ckpt = saved
    info = read_checkpoint_info(path)
    assert info["agent"] == "kix-r" and info["env"] == ckpt.env
    assert info["counters"] == ckpt.counters and info["config"] == ckpt.config
    assert sorted(info["skills"]) == list(SKILLS) and info["optimizers"] == ["meta"]
    assert info["format_version"] == "1" and info["tensors"] > 10
    code = (
        "import sys; from kix_cli.checkpoint import read_checkpoint_info as r; "
        f"i = r({str(path)!r}); assert 'torch' not in sys.modules, 'torch'; print(i['agent'])"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "kix-r", done.stderr


def test_saving_an_inconsistent_checkpoint_is_refused(tmp_path):
    ckpt, _ = make_checkpoint()
    del ckpt.skills["open"]
    with pytest.raises(CheckpointError, match="skill 'open' has weights but no metadata"):
        save_checkpoint(tmp_path / "x.ckpt", ckpt)
    with pytest.raises(CheckpointError, match="agent must be one of"):
        save_checkpoint(tmp_path / "x.ckpt", Checkpoint(agent="kix-z", env="e"))
    assert not (tmp_path / "x.ckpt").exists()


# --- atomic writes ------------------------------------------------------------------------


def test_a_failed_write_leaves_the_old_file_and_no_temp_file(saved, monkeypatch):
    path, _ = saved
    before = path.read_bytes()
    ckpt, _ = make_checkpoint(seed=9)
    real_fdopen = os.fdopen

    class HalfWriter:
        def __init__(self, handle):
            self.handle = handle

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.handle.close()

        def write(self, data):
            self.handle.write(data[: len(data) // 2])
            raise OSError("disk full")

    monkeypatch.setattr(os, "fdopen", lambda fd, mode: HalfWriter(real_fdopen(fd, mode)))
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, ckpt)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert [p.name for p in path.parent.iterdir()] == ["run.ckpt"]
    load_checkpoint(path)


def test_save_creates_the_parent_folder(tmp_path):
    ckpt, _ = make_checkpoint()
    save_checkpoint(tmp_path / "runs" / "a" / "last.ckpt", ckpt)
    assert load_checkpoint(tmp_path / "runs" / "a" / "last.ckpt").agent == "kix-r"


# --- refusals -----------------------------------------------------------------------------


def _refused(path, kind, match):
    for read in (load_checkpoint, read_checkpoint_info):
        with pytest.raises(kind, match=match) as caught:
            read(path)
        assert_one_line(caught.value, path)


def test_refuses_missing_empty_truncated_and_random_files(saved, tmp_path):
    path, _ = saved
    _refused(tmp_path / "nope.ckpt", CheckpointNotFoundError, "no such file")
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    _refused(empty, CorruptCheckpointError, "empty file")
    half = tmp_path / "half.ckpt"
    half.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    _refused(half, TruncatedCheckpointError, "truncated")
    header_cut = tmp_path / "cut.ckpt"
    header_cut.write_bytes(path.read_bytes()[:100])
    _refused(header_cut, TruncatedCheckpointError, "truncated")
    noise = tmp_path / "noise.ckpt"
    noise.write_bytes(bytes(range(7, 256)) * 40)
    _refused(noise, CorruptCheckpointError, "not a safetensors file")


def test_refuses_pickle_and_torch_zip_files(tmp_path):
    for name, data in (("p.ckpt", pickle.dumps({})), ("z.pt", b"PK\x03\x04" + bytes(60))):
        path = tmp_path / name
        path.write_bytes(data)
        _refused(path, PickleCheckpointError, "pickle files are never loaded; re-save as a kix")


def test_refuses_skill_weights_and_foreign_safetensors(tmp_path):
    weights = tmp_path / "open.kix-r.safetensors"
    save_weights(weights, SPEC.build(), skill="open", skill_version="0.1.0", variant="kix-r")
    _refused(weights, NotACheckpointError, "skill weights file .*skill 'open', kix-r.*import")
    foreign = tmp_path / "model.safetensors"
    foreign.write_bytes(save({"w": torch.zeros(2)}, metadata={"format": "pt"}))
    _refused(foreign, NotACheckpointError, "not a kix run checkpoint")


def _rewrite(path, **changes):
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata()
    metadata.update({PREFIX + k: v for k, v in changes.items()})
    path.write_bytes(save(load_file(str(path)), metadata=metadata))


def test_refuses_a_flipped_byte_and_a_future_format(saved):
    path, _ = saved
    data = bytearray(path.read_bytes())
    length = int.from_bytes(data[:8], "little")
    data[8 + length + 5] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointChecksumError, match="tensor '.*' does not match") as caught:
        load_checkpoint(path)
    assert_one_line(caught.value, path)
    read_checkpoint_info(path)  # the header alone is fine

    _rewrite(path, format_version="2")
    _refused(path, CheckpointVersionError, "format version '2', this kix reads '1'")


# --- skills in and out --------------------------------------------------------------------


def test_skill_weights_file_round_trip(saved, tmp_path):
    path, ckpt = saved
    loaded = load_checkpoint(path, map_optimizers=False)
    out = tmp_path / "out"
    out.mkdir()
    written = skill_weights_file_from_checkpoint(loaded, "open", out)
    assert written == out / "open.kix-r.safetensors"
    metadata = read_metadata(written, skill="open")
    assert (metadata.trained_on, metadata.frames, metadata.created) == (
        "MiniGrid-ObstructedMaze-1Dl-v0",
        2048,
        "2025-01-01T00:00:00+00:00",
    )
    assert metadata.sha256 == loaded.skills["open"]["sha256"]

    other, _ = make_checkpoint(seed=5)
    swapped = checkpoint_with_skill(other, "open", load_file(str(written)), metadata)
    assert torch.equal(
        swapped.skill_state("open")["actor.0.weight"], ckpt.modules["skill/open"]["actor.0.weight"]
    )
    assert not torch.equal(
        other.skill_state("open")["actor.0.weight"], ckpt.modules["skill/open"]["actor.0.weight"]
    )


def test_swapping_in_a_mismatched_skill_is_refused():
    ckpt, _ = make_checkpoint()
    state = ckpt.skill_state("open")
    with pytest.raises(CheckpointError, match="kix-a weights, the checkpoint uses kix-r"):
        checkpoint_with_skill(ckpt, "open", state, {**_skill_meta("open"), "variant": "kix-a"})
    with pytest.raises(CheckpointError, match="architecture 'mlp'"):
        checkpoint_with_skill(ckpt, "open", state, {**_skill_meta("open"), "arch": "mlp"})
    wide = PolicySpec(config={"hidden": 32})
    with pytest.raises(CheckpointError, match="config differs .*hidden: 32 vs 64"):
        checkpoint_with_skill(
            ckpt,
            "open",
            wide.build().state_dict(),
            {**_skill_meta("open"), "config": wide.resolved_config()},
        )
    with pytest.raises(CheckpointError, match="tensor 'actor.0.weight' is \\[64, 32\\]"):
        bad = {**state, "actor.0.weight": torch.zeros(64, 32)}
        checkpoint_with_skill(ckpt, "open", bad, _skill_meta("open"))
    with pytest.raises(CheckpointError, match="no skill 'drop'"):
        checkpoint_with_skill(ckpt, "drop", state, _skill_meta("drop"))


def test_cli_export_then_import_is_bit_identical(saved, tmp_path, monkeypatch):
    path, ckpt = saved
    monkeypatch.setenv("KIX_PLUGINS", "kix-skills")
    target = tmp_path / "other.ckpt"
    save_checkpoint(target, make_checkpoint(seed=7)[0])
    before = load_checkpoint(target)
    runner = CliRunner()
    out = tmp_path / "exported"

    result = runner.invoke(
        build_app(), ["skills", "export", str(path), "--out", str(out), "--json"]
    )
    assert result.exit_code == 0, result.output
    assert [w["skill"] for w in json.loads(result.stdout)] == list(SKILLS)
    result = runner.invoke(
        build_app(), ["skills", "import", str(out), "--into", str(target), "--skill", "open"]
    )
    assert result.exit_code == 0, result.output

    after = load_checkpoint(target)
    for name, tensor in ckpt.modules["skill/open"].items():
        assert torch.equal(after.skill_state("open")[name], tensor)
    for name, tensor in before.modules["skill/pickup"].items():
        assert torch.equal(after.skill_state("pickup")[name], tensor)  # not imported
    assert after.counters == before.counters and after.optimizers["meta"]["state"].keys() == {0, 1}
    assert after.skills["open"]["sha256"] == load_checkpoint(path).skills["open"]["sha256"]

    # Importing a checkpoint itself, or into a missing one, is a user error; nothing changes.
    bytes_before = target.read_bytes()
    wrong = runner.invoke(build_app(), ["skills", "import", str(path), "--into", str(target)])
    assert isinstance(wrong.exception, KixError) and wrong.exception.exit_code == 2
    assert "is a run checkpoint" in str(wrong.exception)
    missing = runner.invoke(
        build_app(), ["skills", "import", str(out), "--into", str(tmp_path / "no.ckpt")]
    )
    assert isinstance(missing.exception, KixError) and missing.exception.exit_code == 2
    assert target.read_bytes() == bytes_before


@pytest.mark.parametrize("name", ["kix-r-1dlhb", "kix-a-1dlhb", "base-1dlhb"])
def test_the_networks_built_from_a_checkpoints_specs_take_its_weights(name) -> None:
    """build_modules rebuilds every network a checkpoint stores, from its specs alone:
    the same tensor names and shapes, so its weights load strictly."""
    from kix_registry.manager import discover

    from kix_cli.checkpoints import resolve_checkpoint
    from kix_cli.networks import build_modules

    ckpt = load_checkpoint(resolve_checkpoint(name), map_optimizers=False)
    modules = build_modules(ckpt.module_specs, discover())
    assert set(modules) == set(ckpt.modules) and modules
    for key, module in modules.items():
        module.load_state_dict(ckpt.modules[key], strict=True)
    torch.manual_seed(0)
    first = build_modules(ckpt.module_specs, discover())
    torch.manual_seed(0)
    again = build_modules(ckpt.module_specs, discover())
    for key in first:  # a seed decides the initial weights
        mine, theirs = first[key].state_dict(), again[key].state_dict()
        assert all(torch.equal(mine[k], theirs[k]) for k in mine)
