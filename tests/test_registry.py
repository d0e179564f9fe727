"""The plugin SDK: discovery, plugin failures, the policy network, the weights format."""

from __future__ import annotations

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from kix_registry import PolicySpec, Skill, hookimpl, hookspecs
from kix_registry.manager import (
    DuplicateArchitectureError,
    DuplicateSkillError,
    UnknownPluginError,
    UnknownSkillError,
    discover,
    interaction_names,
    plugin_filter,
)
from kix_registry.skill import SkillContractError, check_skill
from kix_registry.state import OBJECT_TYPES

from tests.plugins.fakedist import on_sys_path, write_builtin_duplicate, write_dist

BUILTINS = ["reach", "open", "open-with-key", "reveal", "pickup", "drop"]
DOCS = Path(__file__).resolve().parents[1] / "docs"


class Wave(Skill):
    name = "wave"
    description = "A test skill."
    applies_to = ("ball",)

    def succeeded(self, before, after, target) -> bool:
        return True


def plugin(**hooks) -> SimpleNamespace:
    """A plugin object whose attributes are ``hookimpl``-marked functions."""
    return SimpleNamespace(**{name: hookimpl(fn) for name, fn in hooks.items()})


def skills_plugin(*skills: Skill) -> SimpleNamespace:
    def register_skills(register):
        for skill in skills:
            register(skill)

    return plugin(register_skills=register_skills)


# --- discovery ------------------------------------------------------------------


def test_builtins_are_discovered_through_entry_points():
    registry = discover(only=["kix-skills"])
    assert [e.skill.name for e in registry] == BUILTINS
    assert {e.distribution for e in registry} == {"kix-skills"}
    assert {e.plugin for e in registry} == set(BUILTINS)  # one plugin per skill
    assert registry.problems == []


def test_interaction_sets_of_the_two_variants():
    registry = discover(only=["kix-skills"])
    assert registry.interaction_names("kix-r") == BUILTINS
    assert registry.interaction_names("kix-a") == BUILTINS[1:]  # kix-a reaches inside each
    assert interaction_names("kix-r", registry) == BUILTINS
    with pytest.raises(ValueError, match="unknown agent variant"):
        registry.interaction_names("kix-x")


def test_kix_plugins_limits_by_entry_point_or_distribution(monkeypatch):
    monkeypatch.setenv("KIX_PLUGINS", "open, Pickup")
    assert [e.skill.name for e in discover()] == ["open", "pickup"]
    monkeypatch.setenv("KIX_PLUGINS", "kix_skills")
    assert len(discover()) == 6
    monkeypatch.setenv("KIX_PLUGINS", "")
    assert plugin_filter() is None
    assert plugin_filter("a,,B_c") == {"a", "b-c"}


def test_kix_plugins_naming_an_unknown_plugin_is_an_error(monkeypatch):
    monkeypatch.setenv("KIX_PLUGINS", "kix-skills,opne")
    with pytest.raises(
        UnknownPluginError, match=r"KIX_PLUGINS names 'opne'.*installed plugins: drop"
    ):
        discover()
    # A plugin given directly (embedding code, tests) counts as installed.
    registry = discover(only=["w"], entry_points=False, plugins=[(skills_plugin(Wave()), "w", "d")])
    assert [e.skill.name for e in registry] == ["wave"]


def test_hooks_run_inside_pluggys_wrappers_one_plugin_at_a_time():
    """Hooks are called by pluggy (so a hookwrapper sees each plugin's call), and the
    registry records which hooks each plugin implements."""
    seen = []

    def wrapper(register):
        seen.append("before")
        result = yield
        seen.append("after")
        return result

    wrapping = SimpleNamespace(register_skills=hookimpl(wrapper=True)(wrapper))
    registry = discover(
        entry_points=False,
        plugins=[(wrapping, "wrap", "kix-wrap"), (skills_plugin(Wave()), "w", "kix-w")],
    )
    assert [e.skill.name for e in registry] == ["wave"]
    assert seen == ["before", "after"]  # once, around the one plugin that registers skills
    assert registry.hooks == {"wrap": ["register_skills"], "w": ["register_skills"]}


def test_unknown_skill_lists_the_installed_ones():
    with pytest.raises(UnknownSkillError, match="unknown skill 'fly'.*reach, open"):
        discover(only=["kix-skills"]).get("fly")


def test_plugin_that_fails_to_import_is_reported_and_skipped(tmp_path):
    write_dist(
        tmp_path,
        "kix-skill-broken",
        {"broken": "kix_broken_plugin"},
        {"kix_broken_plugin.py": "import kix_no_such_module_anywhere\n"},
    )
    with on_sys_path(tmp_path):
        registry = discover(only=["kix-skills", "kix-skill-broken"])
    assert [e.skill.name for e in registry] == BUILTINS
    (problem,) = registry.problems
    assert (problem.plugin, problem.distribution, problem.kind) == (
        "broken",
        "kix-skill-broken",
        "import-error",
    )
    assert "kix_no_such_module_anywhere" in str(problem)


def test_misspelled_hook_is_an_error_naming_the_plugin():
    def register_skill(register):  # missing the final "s"
        register(Wave())

    registry = discover(
        entry_points=False, plugins=[(plugin(register_skill=register_skill), "typo", "kix-typo")]
    )
    assert len(registry) == 0
    (problem,) = registry.problems
    assert problem.kind == "unknown-hook" and problem.distribution == "kix-typo"
    assert "register_skill" in problem.message


def test_hook_with_a_bad_signature_is_reported():
    def register_skills(register, extra):
        register(Wave())

    registry = discover(
        entry_points=False, plugins=[(plugin(register_skills=register_skills), "bad", "kix-bad")]
    )
    assert len(registry) == 0
    assert [(p.kind, p.distribution) for p in registry.problems] == [("bad-hook", "kix-bad")]


def test_hook_that_raises_is_reported_and_adds_nothing():
    def register_skills(register):
        register(Wave())  # registered before the crash: must not survive it
        raise RuntimeError("boom")

    registry = discover(
        entry_points=False, plugins=[(plugin(register_skills=register_skills), "boom", "kix-boom")]
    )
    assert "wave" not in registry
    (problem,) = registry.problems
    assert problem.kind == "hook-error" and "RuntimeError: boom" in problem.message


def test_object_breaking_the_contract_is_reported():
    class NoTypes(Wave):
        name = "no-types"
        applies_to = ("agent",)

    registry = discover(
        entry_points=False,
        plugins=[
            (skills_plugin(NoTypes(), object()), "odd", "kix-odd"),
            (skills_plugin(Wave()), "w", "kix-w"),
        ],
    )
    assert [e.skill.name for e in registry] == ["wave"]
    assert [p.kind for p in registry.problems] == ["invalid-skill", "invalid-skill"]


def test_duplicate_skill_name_names_both_distributions():
    with pytest.raises(DuplicateSkillError) as info:
        discover(
            entry_points=False,
            plugins=[
                (skills_plugin(Wave()), "wave", "kix-skill-wave"),
                (skills_plugin(Wave()), "wave2", "kix-skill-wave-too"),
            ],
        )
    assert "kix-skill-wave " in str(info.value) and "kix-skill-wave-too" in str(info.value)


def test_duplicate_of_a_builtin_entry_point_skill(tmp_path):
    write_builtin_duplicate(tmp_path)
    with on_sys_path(tmp_path), pytest.raises(DuplicateSkillError, match="kix-skill-myopen"):
        discover(only=["kix-skills", "myopen"])


# --- every hook has a test and a documented signature ----------------------------


def hook_names() -> list[str]:
    return sorted(n for n, f in vars(hookspecs).items() if hasattr(f, "kix_spec"))


def test_hookspecs_are_the_expected_ones():
    assert hook_names() == ["register_architectures", "register_skills"]
    for name in hook_names():
        assert getattr(hookspecs, name).__doc__.count("\n") == 0, f"{name}: one-line docstring"


@pytest.mark.parametrize("hook", hook_names())
def test_every_hook_is_documented_with_its_signature(hook):
    text = (DOCS / "plugins.md").read_text()
    signature = f"{hook}{inspect.signature(getattr(hookspecs, hook))}"
    # Compare without annotations: the docs show the parameter names a plugin uses.
    params = ", ".join(inspect.signature(getattr(hookspecs, hook)).parameters)
    assert re.search(rf"def {hook}\({params}\)", text), f"docs/plugins.md lacks {signature}"


@pytest.mark.parametrize("hook", hook_names())
def test_every_hook_has_a_test(hook):
    # Datasette's guard: a test named test_hook_<name> exercises each hook.
    body = "".join(p.read_text() for p in Path(__file__).parent.glob("test_*.py"))
    assert f"def test_hook_{hook}" in body, f"no test_hook_{hook} test"


def test_hook_register_skills():
    def register_skills(register):
        register(Wave())

    registry = discover(
        entry_points=False, plugins=[(plugin(register_skills=register_skills), "w", "kix-wave")]
    )
    entry = registry.get("wave")
    assert (entry.distribution, entry.plugin) == ("kix-wave", "w")
    assert registry.interaction_names("kix-a") == ["wave"]


def test_hook_register_architectures():
    torch = pytest.importorskip("torch")

    def register_architectures(register):
        register("tiny-mlp", lambda config: torch.nn.Linear(4 * 49, config["n_actions"]))

    registry = discover(
        entry_points=False,
        plugins=[(plugin(register_architectures=register_architectures), "mlp", "kix-mlp")],
    )
    assert registry.architectures["tiny-mlp"].distribution == "kix-mlp"
    net = PolicySpec("tiny-mlp", {"n_actions": 3}).build(registry.builders())
    assert net.out_features == 3
    with pytest.raises(DuplicateArchitectureError, match="kix-registry"):
        discover(
            entry_points=False,
            plugins=[
                (
                    plugin(register_architectures=lambda register: register("kix-cnn", len)),
                    "x",
                    "kix-x",
                )
            ],
        )


def test_listing_skills_does_not_import_torch():
    code = (
        "import sys; from kix_registry.manager import discover; r = discover(only=['kix-skills']);"
        "[e.skill.weights(v) for e in r for v in e.skill.variants];"
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# --- the contract -----------------------------------------------------------------


def test_object_types_match_the_knowledge_level():
    from kix_cli.knowledge import NODE_TYPES

    assert tuple(t for t in NODE_TYPES if t != "agent") == OBJECT_TYPES


def test_check_skill_rejects_bad_names_and_budgets():
    class Bad(Wave):
        name = "Bad Name"

    class NoBudget(Wave):
        step_budget = 0

    for skill in (Bad(), NoBudget()):
        with pytest.raises(SkillContractError):
            check_skill(skill)
    check_skill(Wave())


def test_budget_adds_reaching_in_kix_a():
    skill = Wave()
    assert skill.budget("kix-r") == Wave.step_budget
    assert skill.budget("kix-a") == Wave.step_budget + Wave.reach_budget


# --- the policy network ------------------------------------------------------------


def test_default_policy_is_the_papers_cnn():
    torch = pytest.importorskip("torch")
    net = PolicySpec().build()
    convs = [m for m in net.conv if isinstance(m, torch.nn.Conv2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [
        (4, 16, (2, 2)),
        (16, 32, (2, 2)),
        (32, 64, (2, 2)),
    ]
    kinds = [type(m).__name__ for m in net.conv]
    assert kinds[:3] == ["Conv2d", "ELU", "MaxPool2d"] and kinds.count("ELU") == 3
    assert net.embedding_size == 64
    logits, value = net(torch.zeros(5, 4, 7, 7))
    assert logits.shape == (5, 7) and value.shape == (5,)
    assert net.actor[0].out_features == 64 and net.critic[0].out_features == 64
    # Orthogonal init: rows of the first hidden layer are orthonormal up to the gain.
    w = net.actor[0].weight.detach()
    assert torch.allclose(w @ w.T, 2 * torch.eye(64), atol=1e-4)


def test_policy_spec_is_configurable_and_validated():
    pytest.importorskip("torch")
    assert PolicySpec(config={"n_actions": 3}).build()(__import__("torch").zeros(1, 4, 7, 7))[
        0
    ].shape == (1, 3)
    with pytest.raises(ValueError, match="unknown config keys"):
        PolicySpec(config={"colour": 1}).build()
    with pytest.raises(ValueError, match="unknown architecture"):
        PolicySpec("nope").build()
    with pytest.raises(ValueError, match="too small"):
        PolicySpec(config={"view_size": 4}).build()


def test_encode_observation_marks_the_target():
    import numpy as np
    from kix_registry import encode_observation

    image = np.ones((7, 7, 3), dtype=np.uint8)
    ids = np.zeros((7, 7), dtype=np.int32)
    ids[2, 3] = 5
    x = encode_observation(image, ids, 5)
    assert x.shape == (4, 7, 7) and x.dtype == np.float32
    assert x[3].sum() == 1 and x[3, 2, 3] == 1
    assert encode_observation(image, ids, 0)[3].sum() == 0  # id 0 is "no object"
    json.dumps(PolicySpec().obs_spec())


# --- the weights format --------------------------------------------------------------

torch = pytest.importorskip("torch")

from kix_registry import weights as W  # noqa: E402


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    net = PolicySpec().build()
    path = tmp_path / "open.kix-r.safetensors"
    meta = W.save_weights(
        path,
        net,
        skill="open",
        skill_version="0.1.0",
        variant="kix-r",
        trained_on="MiniGrid-ObstructedMaze-1Dlhb-v0",
        frames=12345,
    )
    return path, net, meta


def test_weights_round_trip_with_metadata(saved):
    path, net, meta = saved
    loaded = W.load_weights(path, skill="open", variant="kix-r")
    for name, tensor in net.state_dict().items():
        assert torch.equal(loaded.module.state_dict()[name], tensor)
    m = loaded.metadata
    assert m == meta == W.read_metadata(path)
    assert (m.skill, m.variant, m.arch, m.frames) == ("open", "kix-r", "kix-cnn", 12345)
    assert m.trained_on == "MiniGrid-ObstructedMaze-1Dlhb-v0"
    assert m.config["channels"] == [16, 32, 64] and m.obs_spec["shape"] == [4, 7, 7]
    assert {"kix-registry", "torch", "safetensors"} <= set(m.versions)
    x = torch.randn(2, 4, 7, 7)
    assert torch.equal(loaded.module(x)[0], net(x)[0])
    # Every metadata value is a string under the kix. namespace.
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        raw = handle.metadata()
    assert all(k.startswith("kix.") and isinstance(v, str) for k, v in raw.items())
    for key in ("format_version", "skill", "skill_version", "variant", "arch", "config"):
        assert f"kix.{key}" in raw
    for key in ("obs_spec", "trained_on", "frames", "created", "sha256"):
        assert f"kix.{key}" in raw
    assert not list(path.parent.glob("*.tmp"))  # the atomic write cleaned up


def test_sha256_is_deterministic_and_order_free(saved):
    _, net, meta = saved
    state = net.state_dict()
    reordered = dict(reversed(list(state.items())))
    assert W.tensor_sha256(reordered)[0] == W.tensor_sha256(state)[0] == meta.sha256


def test_resave_carries_the_metadata_over(saved, tmp_path):
    path, _, meta = saved
    out = W.resave(path, tmp_path / "copy" / path.name, frames=20000)
    again = W.read_metadata(tmp_path / "copy" / path.name)
    assert again == out
    assert (again.frames, again.trained_on, again.sha256) == (20000, meta.trained_on, meta.sha256)


def test_missing_file(tmp_path):
    with pytest.raises(W.WeightsNotFoundError, match="no such weights file"):
        W.load_weights(tmp_path / "none.safetensors")


def test_corrupt_file(saved):
    path, _, _ = saved
    data = bytearray(path.read_bytes())
    data[8:16] = b"\xff\xfe garb"  # break the JSON header
    path.write_bytes(bytes(data))
    with pytest.raises(W.CorruptWeightsError, match="header is not JSON") as info:
        W.load_weights(path)
    assert "\n" not in str(info.value)
    path.write_bytes(b"PK\x03\x04 a zip file, perhaps a pickled torch checkpoint")
    with pytest.raises(W.CorruptWeightsError, match="not a safetensors file"):
        W.read_metadata(path)


def test_truncated_file_names_the_tensor(saved):
    path, _, _ = saved
    data = path.read_bytes()
    path.write_bytes(data[:-100])
    with pytest.raises(W.TruncatedWeightsError, match=r"skill 'open' \(kix-r\).*tensor '") as info:
        W.load_weights(path)
    assert not isinstance(info.value, W.CorruptWeightsError)
    path.write_bytes(data[:20])
    with pytest.raises(W.TruncatedWeightsError, match="header needs"):
        W.load_weights(path)
    path.write_bytes(data[:3])
    with pytest.raises(W.TruncatedWeightsError, match="shorter than a header"):
        W.read_metadata(path)


def test_wrong_shape_names_skill_tensor_and_expectation(tmp_path):
    small = PolicySpec(config={"hidden": 32}).build()
    meta = W.WeightsMetadata(
        skill="open",
        skill_version="0.1.0",
        variant="kix-r",
        arch="kix-cnn",
        config=PolicySpec().resolved_config(),  # claims hidden=64
        obs_spec=PolicySpec().obs_spec(),
    )
    path = tmp_path / "open.kix-r.safetensors"
    W.write_weights(path, small.state_dict(), meta)
    with pytest.raises(W.ShapeMismatchError) as info:
        W.load_weights(path)
    message = str(info.value)
    assert "skill 'open'" in message and "tensor 'actor.0.weight'" in message
    assert "[32, 64]" in message and "expects [64, 64]" in message


def test_missing_and_unexpected_tensors(saved, tmp_path):
    path, net, meta = saved
    state = net.state_dict()
    W.write_weights(path, {k: v for k, v in state.items() if k != "critic.2.bias"}, meta)
    with pytest.raises(W.TensorMismatchError, match="'critic.2.bias' is missing"):
        W.load_weights(path)
    W.write_weights(path, {**state, "extra": torch.zeros(1)}, meta)
    with pytest.raises(W.TensorMismatchError, match="unexpected tensor 'extra'"):
        W.load_weights(path)


def test_wrong_format_version(saved):
    from dataclasses import replace

    path, net, meta = saved
    W.write_weights(path, net.state_dict(), replace(meta, format_version="99"))
    with pytest.raises(W.FormatVersionError, match="format version '99'"):
        W.load_weights(path)
    with pytest.raises(W.FormatVersionError):
        W.read_metadata(path)


def test_plain_safetensors_without_kix_metadata(tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(2)}, str(path))
    with pytest.raises(W.CorruptWeightsError, match="not a kix weights file"):
        W.load_weights(path)


def test_checksum_mismatch_names_the_tensor(saved):
    path, _, meta = saved
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # flip one bit of the last tensor's data
    path.write_bytes(bytes(data))
    with pytest.raises(W.ChecksumError, match=r"skill 'open' \(kix-r\).*tensor '.+'"):
        W.load_weights(path)


def test_wrong_skill_or_variant(saved):
    path, _, _ = saved
    with pytest.raises(W.SkillMismatchError, match="for skill 'open', not 'pickup'"):
        W.load_weights(path, skill="pickup")
    with pytest.raises(W.SkillMismatchError, match="'kix-r' weights, not 'kix-a'"):
        W.load_weights(path, skill="open", variant="kix-a")
    with pytest.raises(W.SkillMismatchError):
        W.read_metadata(path, skill="pickup")


def test_every_weights_error_is_a_weights_error():
    for name, cls in vars(W).items():
        defined_here = isinstance(cls, type) and cls.__module__ == W.__name__
        if defined_here and name.endswith("Error") and cls is not W.WeightsError:
            assert issubclass(cls, W.WeightsError), name


def test_no_pickle_or_torch_load_in_the_sdk():
    root = Path(W.__file__).parent
    for source in root.glob("*.py"):
        text = source.read_text()
        assert "torch.load(" not in text and "import pickle" not in text, source.name


def test_encode_observations_is_each_encode_observation_stacked():
    import numpy as np
    from kix_registry.policy import encode_observation, encode_observations

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 11, (7, 7, 3)).astype(np.uint8) for _ in range(5)]
    ids = [rng.integers(0, 4, (7, 7)).astype(np.int32) for _ in range(5)]
    targets = [0, 1, 2, 3, 2]
    got = encode_observations(images, ids, targets)
    expected = np.stack([encode_observation(*args) for args in zip(images, ids, targets)])
    assert got.dtype == np.float32 and got.flags.c_contiguous
    assert np.array_equal(got, expected)
    assert got[0, 3].sum() == 0 and got[1, 3].sum() == (ids[1] == 1).sum() > 0
