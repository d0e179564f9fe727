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
        # No trained weights are shipped yet, and none are pretended.
        for variant in skill.variants:
            assert skill.weights(variant).source == "untrained"
