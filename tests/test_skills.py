"""The six built-in skills: every success predicate on hand-built scenes, both ways."""

from __future__ import annotations

from kix_registry import InteractionState, ObjectInfo, Skill
from kix_registry.manager import discover
from kix_skills.drop import Drop
from kix_skills.open import Open
from kix_skills.open_with_key import OpenWithKey
from kix_skills.pickup import Pickup
from kix_skills.reach import Reach
from kix_skills.reveal import Reveal
from minigrid.core.actions import Actions
from minigrid.core.world_object import Ball, Box, Door, Key, Wall

from .scenes import scene

EAST, WEST = 0, 2
AGENT, FRONT = (4, 5), (5, 5)  # the agent at (4, 5) facing east looks at (5, 5)


def attempt(place: dict, action: int | None, target_at=FRONT, carrying=None, agent_dir=EAST):
    """Build a scene, take one action (or none), return (before, after, target)."""

    def build(env):
        for pos, obj in place.items():
            env.grid.set(*pos, obj)
        env.agent_pos, env.agent_dir = AGENT, agent_dir

    env, _ = scene(build, carrying=carrying)
    base = env.unwrapped
    target = carrying if target_at == "carried" else base.grid.get(*target_at)
    before = InteractionState.from_env(env, target)
    if action is not None:
        env.step(action)
    return before, InteractionState.from_env(env, target, previous=before), target


def ok(skill: Skill, result) -> bool:
    return skill.succeeded(*result)


# --- the snapshot -------------------------------------------------------------------


def test_state_snapshot_finds_the_target_by_identity():
    twin = Key("red")
    before, _, target = attempt({FRONT: Key("red"), (7, 5): twin}, None, target_at=(7, 5))
    assert target is twin
    assert before.target_pos == (7, 5) and not before.target_in_front
    assert before.front == ObjectInfo("key", "red") == before.target  # same look, other key
    assert before.agent_pos == AGENT and before.front_pos == FRONT


def test_state_describes_doors_and_box_contents():
    before, _, _ = attempt(
        {FRONT: Box("green", Key("blue")), (5, 7): Door("red", is_locked=True)}, None
    )
    assert before.target == ObjectInfo("box", "green", "none", ObjectInfo("key", "blue"))
    grid_door = InteractionState.from_env(*_env_and((5, 7), Door("red", is_locked=True)))
    assert grid_door.target.state == "locked"


def _env_and(pos, obj):
    def build(env):
        env.grid.set(*pos, obj)
        env.agent_pos, env.agent_dir = AGENT, EAST

    env, _ = scene(build)
    return env, env.unwrapped.grid.get(*pos)


# --- reach ---------------------------------------------------------------------------


def test_reach_succeeds_when_adjacent_and_facing():
    result = attempt({(6, 5): Ball("blue")}, Actions.forward, target_at=(6, 5))
    assert ok(Reach(), result)


def test_reach_fails_when_not_adjacent_or_not_facing():
    far = attempt({(7, 5): Ball("blue")}, Actions.forward, target_at=(7, 5))
    assert not ok(Reach(), far)  # one step short
    behind = attempt({(3, 5): Ball("blue")}, None, target_at=(3, 5))
    assert not ok(Reach(), behind)  # adjacent but facing away
    assert ok(Reach(), attempt({(3, 5): Ball("blue")}, None, target_at=(3, 5), agent_dir=WEST))


# --- open ------------------------------------------------------------------------------


def test_open_succeeds_on_a_closed_door():
    assert ok(Open(), attempt({FRONT: Door("yellow")}, Actions.toggle))


def test_open_fails_on_locked_open_or_untouched_doors():
    assert not ok(Open(), attempt({FRONT: Door("yellow", is_locked=True)}, Actions.toggle))
    assert not ok(Open(), attempt({FRONT: Door("yellow", is_open=True)}, Actions.toggle))
    assert not ok(Open(), attempt({FRONT: Door("yellow", is_open=True)}, None))  # already open
    assert not ok(Open(), attempt({FRONT: Door("yellow")}, Actions.left))


# --- open-with-key ----------------------------------------------------------------------


def test_open_with_key_succeeds_on_a_locked_door_with_its_key():
    result = attempt({FRONT: Door("red", is_locked=True)}, Actions.toggle, carrying=Key("red"))
    assert ok(OpenWithKey(), result)
    assert ok(Open(), result)  # the door is also "now open"


def test_open_with_key_fails_with_the_wrong_key_or_an_unlocked_door():
    wrong = attempt({FRONT: Door("red", is_locked=True)}, Actions.toggle, carrying=Key("blue"))
    assert not ok(OpenWithKey(), wrong)
    unlocked = attempt({FRONT: Door("red")}, Actions.toggle, carrying=Key("red"))
    assert ok(Open(), unlocked) and not ok(OpenWithKey(), unlocked)


# --- reveal -------------------------------------------------------------------------------


def test_reveal_succeeds_when_the_box_gives_way_to_its_content():
    before, after, target = attempt({FRONT: Box("purple", Key("yellow"))}, Actions.toggle)
    assert after.target_gone and after.cell == ObjectInfo("key", "yellow")
    assert Reveal().succeeded(before, after, target)
    assert not Reveal().failed(before, after, target, steps=1)  # gone, but by success


def test_reveal_counts_an_empty_box_that_vanished():
    assert ok(Reveal(), attempt({FRONT: Box("purple")}, Actions.toggle))


def test_reveal_fails_if_the_box_stays_or_is_carried_away():
    assert not ok(Reveal(), attempt({FRONT: Box("purple", Key("yellow"))}, Actions.right))
    carried = attempt({FRONT: Box("purple", Key("yellow"))}, Actions.pickup)
    assert carried[1].target_carried and not ok(Reveal(), carried)


# --- pickup ---------------------------------------------------------------------------------


def test_pickup_succeeds_when_the_agent_carries_the_target():
    assert ok(Pickup(), attempt({FRONT: Key("green")}, Actions.pickup))
    assert ok(Pickup(), attempt({FRONT: Ball("green")}, Actions.pickup))


def test_pickup_fails_for_another_object_or_no_pickup():
    other = attempt({FRONT: Key("green"), (7, 5): Key("green")}, Actions.pickup, target_at=(7, 5))
    assert other[1].carrying == ObjectInfo("key", "green") and not ok(Pickup(), other)
    assert not ok(Pickup(), attempt({FRONT: Key("green")}, Actions.toggle))


# --- drop --------------------------------------------------------------------------------------


def test_drop_succeeds_when_the_carried_target_lands_in_front():
    result = attempt({}, Actions.drop, target_at="carried", carrying=Ball("blue"))
    before, after, target = result
    assert before.target_carried and after.target_in_front and after.carrying is None
    assert ok(Drop(), result)


def test_drop_fails_when_the_front_is_blocked_or_nothing_was_carried():
    blocked = attempt({FRONT: Wall()}, Actions.drop, target_at="carried", carrying=Ball("blue"))
    assert blocked[1].target_carried and not ok(Drop(), blocked)
    empty_handed = attempt({FRONT: Ball("blue")}, Actions.drop)
    assert not ok(Drop(), empty_handed)


# --- failure tests and budgets ---------------------------------------------------------------


def test_failed_when_the_target_is_gone():
    before, after, target = attempt({FRONT: Box("purple", Key("yellow"))}, Actions.toggle)
    assert Pickup().failed(before, after, target, steps=1)  # the box to pick up is gone


def test_failed_when_the_budget_is_exhausted_and_never_on_success():
    before, after, target = attempt({FRONT: Door("yellow")}, Actions.left)
    skill = Open()
    assert not skill.failed(before, after, target, steps=skill.step_budget - 1)
    assert skill.failed(before, after, target, steps=skill.step_budget)
    assert not skill.failed(
        before, after, target, steps=skill.budget("kix-a") - 1, budget=skill.budget("kix-a")
    )
    opened = attempt({FRONT: Door("yellow")}, Actions.toggle)
    assert not skill.failed(*opened, steps=10_000)


def test_builtin_contracts():
    by_name = {e.skill.name: e.skill for e in discover(only=["kix-skills"])}
    assert {name: s.applies_to for name, s in by_name.items()} == {
        "reach": ("door", "key", "ball", "box"),
        "open": ("door",),
        "open-with-key": ("door",),
        "reveal": ("box",),
        "pickup": ("key", "ball", "box"),
        "drop": ("key", "ball", "box"),
    }
    assert by_name["reach"].variants == ("kix-r",)
    for skill in by_name.values():
        assert skill.policy.arch == "kix-cnn" and skill.description
        # Weights of both variants are shipped, pretrained on kix scenes.
        for variant in skill.variants:
            assert skill.weights(variant).source == "bundled", (skill.name, variant)


# --- kix skills (the sub-app, tested on its own) ---------------------------------------------

import json  # noqa: E402

import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from kix_cli.cli.errors import KixError  # noqa: E402
from kix_cli.cli.skills import build_skills_app  # noqa: E402

BUILTINS = ["reach", "open", "open-with-key", "reveal", "pickup", "drop"]


@pytest.fixture
def run(monkeypatch):
    monkeypatch.setenv("KIX_PLUGINS", "kix-skills")
    monkeypatch.delenv("KIX_SKILL_WEIGHTS", raising=False)
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(build_skills_app(), list(args))

    return invoke


def test_cli_list_json_shows_the_six_builtins_and_their_bundled_weights(run):
    result = run("list", "--json")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert [r["name"] for r in rows] == BUILTINS
    for row in rows:
        assert set(row) == {"name", "version", "distribution", "applies_to", "weights"}
        assert row["distribution"] == "kix-skills"
        weights = row["weights"]
        assert weights["source"] == "bundled" and weights["trained_on"] == "kix scenes"
        assert weights["frames"] > 0
    assert rows[1]["applies_to"] == ["door"]
    kix_a = json.loads(run("list", "--json", "--variant", "kix-a").stdout)
    assert all(r["weights"]["source"] == "bundled" for r in kix_a if r["name"] != "reach")
    assert [r["weights"]["source"] for r in kix_a if r["name"] == "reach"] == ["not-in-variant"]
    table = run("list", "--variant", "kix-a").stdout
    assert "not a kix-a" in table and "untrained" not in table


def test_bundled_weights_load_strictly_and_match_their_skill():
    from kix_registry.manager import discover
    from kix_registry.weights import load_weights

    registry = discover()
    for name in BUILTINS:
        ref = registry.get(name).skill.weights("kix-r")
        loaded = load_weights(ref.path, skill=name, variant="kix-r")
        assert loaded.metadata.skill == name and loaded.metadata.frames > 0


def test_cli_list_table(run):
    result = run("list")
    assert result.exit_code == 0
    for name in BUILTINS:
        assert name in result.stdout
    assert "bundled" in result.stdout and "kix-skills" in result.stdout
    # and the plugins with their hooks, and the policy architectures
    assert "register_skills" in result.stdout and "kix-cnn" in result.stdout


def test_cli_plugins_json_lists_hooks_versions_and_registrations(run):
    result = run("plugins")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert sorted(r["name"] for r in rows) == sorted(BUILTINS)  # one plugin per built-in
    for row in rows:
        assert row["distribution"] == "kix-skills" and row["version"]
        assert row["hooks"] == ["register_skills"] and row["skills"] == [row["name"]]


def test_cli_show(run):
    result = run("show", "open-with-key", "--json")
    details = json.loads(result.stdout)
    assert details["applies_to"] == ["door"] and details["variants"] == ["kix-a", "kix-r"]
    assert details["step_budget"]["kix-a"] > details["step_budget"]["kix-r"]
    assert details["policy"]["config"]["channels"] == [16, 32, 64]
    assert details["weights"]["kix-r"]["source"] == "bundled"
    assert details["weights"]["kix-a"]["source"] == "bundled"
    assert "Open a locked target door" in run("show", "open-with-key").stdout


def test_cli_unknown_skill_and_bad_variant_are_user_errors(run):
    result = run("show", "fly")
    assert isinstance(result.exception, KixError) and result.exception.exit_code == 2
    assert "unknown skill 'fly'" in str(result.exception)
    assert isinstance(run("list", "--variant", "kix-z").exception, KixError)


def _checkpoint(path, seed=0):
    """A kix-r run checkpoint at ``path`` with random weights for every built-in skill."""
    import torch

    from kix_cli.checkpoint import Checkpoint, save_checkpoint

    torch.manual_seed(seed)
    modules, skills = {}, {}
    for entry in discover(only=["kix-skills"]):
        skill = entry.skill
        modules[f"skill/{skill.name}"] = skill.policy.build().state_dict()
        skills[skill.name] = {
            "version": skill.version,
            "variant": "kix-r",
            "arch": skill.policy.arch,
            "config": skill.policy.resolved_config(),
            "trained_on": "MiniGrid-ObstructedMaze-2Dlh-v0",
            "frames": 4096,
        }
    ckpt = Checkpoint(
        agent="kix-r", env="MiniGrid-ObstructedMaze-2Dlh-v0", modules=modules, skills=skills
    )
    save_checkpoint(path, ckpt)
    return path


def test_cli_export_then_serve_weights_from_a_path(run, tmp_path, monkeypatch):
    ckpt = _checkpoint(tmp_path / "run.ckpt")
    out = tmp_path / "exported"
    result = run("export", str(ckpt), "--out", str(out), "--skill", "open", "--json")
    assert result.exit_code == 0, result.output
    (written,) = json.loads(result.stdout)
    assert written["skill"] == "open" and (out / "open.kix-r.safetensors").is_file()
    assert not (out / "pickup.kix-r.safetensors").exists()

    monkeypatch.setenv("KIX_SKILL_WEIGHTS", str(out))
    rows = {r["name"]: r for r in json.loads(run("list", "--json").stdout)}
    assert rows["open"]["weights"] == {
        "source": "path",
        "trained_on": "MiniGrid-ObstructedMaze-2Dlh-v0",
        "frames": 4096,
    }
    assert rows["pickup"]["weights"]["source"] == "bundled"
    shown = json.loads(run("show", "open", "--json").stdout)
    assert shown["weights"]["kix-r"]["metadata"]["kix.frames"] == "4096"


def test_cli_import_into_a_checkpoint(run, tmp_path):
    from kix_cli.checkpoint import load_checkpoint

    exported = tmp_path / "exported"
    assert (
        run("export", str(_checkpoint(tmp_path / "a.ckpt")), "--out", str(exported)).exit_code == 0
    )
    assert sorted(p.name for p in exported.iterdir()) == sorted(
        f"{n}.kix-r.safetensors" for n in BUILTINS
    )
    other = _checkpoint(tmp_path / "b.ckpt", seed=1)
    result = run("import", str(exported), "--into", str(other), "--variant", "kix-r", "--json")
    assert result.exit_code == 0, result.output
    assert sorted(w["skill"] for w in json.loads(result.stdout)) == sorted(BUILTINS)
    a, b = load_checkpoint(tmp_path / "a.ckpt"), load_checkpoint(other)
    assert a.skills["open"]["sha256"] == b.skills["open"]["sha256"]

    kix_a = run("import", str(exported), "--into", str(other), "--variant", "kix-a")
    assert isinstance(kix_a.exception, KixError) and kix_a.exception.exit_code == 2


def test_cli_import_refuses_a_mismatched_skill(run, tmp_path):
    from kix_registry import PolicySpec
    from kix_registry.weights import save_weights

    ckpt = _checkpoint(tmp_path / "run.ckpt")
    before = ckpt.read_bytes()
    wide = PolicySpec(config={"hidden": 32})
    for variant, spec in (("kix-a", PolicySpec()), ("kix-r", wide)):
        path = tmp_path / variant / "open.safetensors"
        save_weights(
            path, spec.build(), skill="open", skill_version="0.1.0", variant=variant, spec=spec
        )
        result = run("import", str(path), "--into", str(ckpt))
        assert isinstance(result.exception, KixError) and result.exception.exit_code == 1
        message = str(result.exception)
        assert "\n" not in message and str(path) in message and "skill 'open'" in message
    assert "hidden: 32 vs 64" in message
    assert ckpt.read_bytes() == before


def test_cli_export_refuses_a_corrupt_file(run, tmp_path):
    ckpt = _checkpoint(tmp_path / "run.ckpt")
    data = bytearray(ckpt.read_bytes())
    data[-1] ^= 0xFF
    ckpt.write_bytes(bytes(data))
    result = run("export", str(ckpt), "--out", str(tmp_path / "out"))
    assert isinstance(result.exception, KixError) and result.exception.exit_code == 1
    assert str(ckpt) in str(result.exception) and "sha256" in str(result.exception)
    assert not (tmp_path / "out").exists()
    missing = run("export", str(tmp_path / "nowhere.ckpt"), "--out", str(tmp_path / "out"))
    assert isinstance(missing.exception, KixError) and missing.exception.exit_code == 2
    weights = tmp_path / "open.kix-r.safetensors"
    run("export", str(_checkpoint(tmp_path / "ok.ckpt")), "--out", str(tmp_path), "--skill", "open")
    not_ckpt = run("export", str(weights), "--out", str(tmp_path / "out"))
    assert "a skill weights file" in str(not_ckpt.exception)
