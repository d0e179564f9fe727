"""The compiled observation dict is FastObservationWrapper's, the compiled snapshot
InteractionState.from_env's.

One batch holds every environment of the catalogue twice: one copy plays random
actions biased toward forward, pickup and toggle, the other follows the privileged
planner with some random actions mixed in (so keys are carried, boxes revealed,
doors unlocked and episodes won). Each runs as a ``FastObservationWrapper`` on
minigrid, stepped with the same actions as :class:`CompiledGrids`; after every step
the compiled observation dict (image, direction, mission, ``object_ids``,
``carried_id``, and the identities' objects) must be the wrapper's, and the compiled
snapshot must equal ``InteractionState.from_env`` for many targets: every box and
its content and the goal, followed through the episode with the previous snapshot
(so a revealed box keeps its cell and its key appears), the object carried and the
one in front (followed into the next step), a visible door and a visible object. On
some steps the compiled observation is skipped, which must not change the numbering.
Episodes that end are reset by minigrid and loaded again, alternately from the
wrapper and from the environment under it. The test asserts that each kind of event
happened, so a quiet run cannot pass for a checked one.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from kix_registry.manager import discover
from kix_registry.state import InteractionState, ObjectInfo
from minigrid.core.constants import OBJECT_TO_IDX
from minigrid.core.world_object import Ball, Box, Door, Key

from kix_cli.envs import compiled_judge, compiled_obs
from kix_cli.envs.catalog import make_env
from kix_cli.envs.compiled_obs import SNAPSHOT_FIELDS
from kix_cli.envs.compiled_step import CompiledGrids
from kix_cli.envs.fast_view import PAD, FastObservationWrapper
from kix_cli.knowledge import ObjectViewWrapper
from tests.compiled_play import BIAS, Play, assert_seen, catalogue, long_play

_SKIP_OBSERVATION = 0.1  # share of steps whose compiled observation is not asked for
_DOOR, _BOX = OBJECT_TO_IDX["door"], OBJECT_TO_IDX["box"]
_DIRS = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _assert_same_obs(got: dict[str, Any], expected: dict[str, Any], where: str) -> None:
    assert set(got) == set(expected), where
    assert got["image"].dtype == expected["image"].dtype == np.uint8, where
    assert np.array_equal(got["image"], expected["image"]), f"image {where}"
    # minigrid's agent_dir is numpy's or Python's integer, as the layout drew it.
    assert isinstance(got["direction"], np.int64), where
    assert got["direction"] == expected["direction"], f"direction {where}"
    assert got["mission"] == expected["mission"], f"mission {where}"
    assert got["object_ids"].dtype == expected["object_ids"].dtype, where
    assert got["object_ids"].shape == expected["object_ids"].shape, where
    assert np.array_equal(got["object_ids"], expected["object_ids"]), f"object_ids {where}"
    assert type(got["carried_id"]) is type(expected["carried_id"]), where
    assert got["carried_id"] == expected["carried_id"], f"carried_id {where}"


def _assert_same_identities(
    compiled: CompiledGrids, n: int, ref: FastObservationWrapper, obs: dict[str, Any], where: str
) -> None:
    """Every identity in the observation names the same object on both sides."""
    objects = compiled.objects(n)
    for identity in {*obs["object_ids"].ravel().tolist(), int(obs["carried_id"])} - {0}:
        obj = compiled.object_id(n, identity)
        assert obj != 0, f"identity {identity} {where}"
        assert objects[obj] is ref.object_of(identity), f"object of {identity} {where}"
        assert compiled.identity(n, obj) == ref.identity_of(objects[obj]) == identity, where


def _front_id(compiled: CompiledGrids, n: int) -> int:
    x, y, d = (int(v) for v in compiled.agent[n])
    fx, fy = x + _DIRS[d][0], y + _DIRS[d][1]
    return int(compiled.cells[n, (fx + PAD) * int(compiled.heights[n]) + fy + PAD])


def _followed(compiled: CompiledGrids, n: int, rng: np.random.Generator) -> list[int]:
    """The targets followed through an episode: the goal, every box and its content,
    and one door."""
    count = int(compiled.object_counts[n])
    types = compiled.obj_enc[n, :count, 0]
    boxes = np.flatnonzero(types == _BOX).tolist()
    contents = [int(compiled.contains[n, box]) for box in boxes]
    doors = np.flatnonzero(types == _DOOR)
    followed = boxes + [c for c in contents if c] + [int(rng.choice(doors))]
    if compiled.target[n]:
        followed.append(int(compiled.target[n]))
    return followed


def _events(before: InteractionState, after: InteractionState, seen: Counter[str]) -> None:
    """What happened to one target between two snapshots."""
    if before.target.type == "door" and before.target.state != after.target.state:
        change = {"closed": "door opened", "locked": "door unlocked", "open": "door closed"}
        seen[change[before.target.state]] += 1
    if before.target_present and after.target_gone:
        seen["box revealed" if before.target.type == "box" else "target vanished"] += 1
        if after.cell_pos == before.target_pos and after.cell is not None:
            seen["revealed content in the kept cell"] += 1
    if before.target_gone and after.target_present:
        seen["content appeared"] += 1
    if after.target_carried and not before.target_carried:
        seen["picked up"] += 1
    if before.target_carried and after.target_in_front:
        seen["dropped"] += 1
    if after.target_carried and after.front_next_to_door:
        seen["carrying next to a door"] += 1


def _play(ticks: int, seed: int) -> Counter[str]:
    """The batch's comparison over ``ticks`` steps; returns the events it saw."""
    names = catalogue()
    refs = [FastObservationWrapper(make_env(name)) for name in names]
    play = Play(refs, seed)
    first = [play.reset(n) for n in range(len(refs))]
    # Loaded from under the wrappers: the compiled numbering starts on its own.
    compiled = CompiledGrids([ref.env for ref in refs])
    for n, obs in enumerate(compiled.observation_dicts()):
        _assert_same_obs(obs, first[n], f"{names[n]} env {n} first")
    rng = np.random.default_rng(seed)
    followed = [_followed(compiled, n, rng) for n in range(len(refs))]
    last: list[dict[int, tuple[InteractionState, InteractionState]]] = [{} for _ in refs]
    current: list[list[int]] = [[] for _ in refs]  # carried, front, ... of the last step
    identities = [int(compiled.next_identity[n]) for n in range(len(refs))]
    seen: Counter[str] = Counter()
    for tick in range(ticks):
        actions = play.actions(rng)
        result = compiled.step(actions)
        observe = rng.random() >= _SKIP_OBSERVATION
        dicts = compiled.observation_dicts() if observe else None
        seen["observation skipped"] += not observe
        steps = [ref.step(int(action)) for ref, action in zip(refs, actions.tolist())]
        pairs: list[tuple[int, int]] = []
        for n, ref in enumerate(refs):
            where = f"{names[n]} env {n} tick {tick}"
            obs, reward, terminated, truncated, _ = steps[n]
            assert (result.reward[n], result.terminated[n], result.truncated[n]) == (
                reward,
                terminated,
                truncated,
            ), where
            now = [int(compiled.carrying[n]), _front_id(compiled, n)]
            if dicts is not None:
                _assert_same_obs(dicts[n], obs, where)
                _assert_same_identities(compiled, n, ref, dicts[n], where)
                view = obs["object_ids"]
                doors = view[(obs["image"][..., 0] == _DOOR) & (view > 0)]
                visible = view[view > 0]
                for choices in (doors, visible):
                    if choices.size:
                        now.append(compiled.object_id(n, int(rng.choice(choices))))
            if int(compiled.next_identity[n]) > identities[n]:
                seen["identity given"] += 1
                identities[n] = int(compiled.next_identity[n])
            wanted = dict.fromkeys(followed[n] + now + current[n])
            wanted.pop(0, None)
            pairs += [(n, target) for target in wanted]
            current[n] = now
        before = [last[n].get(target) for n, target in pairs]
        rows = compiled.snapshots(
            [n for n, _ in pairs], [t for _, t in pairs], [b[0] if b else None for b in before]
        )
        got = compiled.states_of(rows)
        last = [{} for _ in refs]
        judged: list[_Judged] = []
        for (n, target), state, previous, row in zip(pairs, got, before, rows):
            obj = compiled.objects(n)[target]
            expected = InteractionState.from_env(refs[n], obj, previous[1] if previous else None)
            assert state == expected, f"{names[n]} env {n} tick {tick} target {target}"
            last[n][target] = (state, expected, row)
            if previous is not None:
                _events(previous[1], expected, seen)
                judged.append((previous, expected, row, obj))
            seen["target carried"] += state.target_carried
            seen["target in front"] += state.target_in_front
        _judge_as_the_skills(judged, seen)
        for n, ref in enumerate(refs):
            _, reward, terminated, truncated, _ = steps[n]
            obs = play.end(n, reward, terminated, truncated, result.goal_moved[n], seen)
            if obs is not None:
                # From the wrapper (its numbering goes on) or from under it (afresh).
                compiled.load(n, ref if play.episode % 2 else ref.env)
                seen["reset"] += 1
                _assert_same_obs(compiled.observation_dicts()[n], obs, f"{names[n]} reset")
                followed[n] = _followed(compiled, n, rng)
                last[n], current[n] = {}, []
                identities[n] = int(compiled.next_identity[n])
    return seen


_SKILLS = {name: entry.skill for name, entry in discover().skills.items()}


# (the previous (state, expected, row), the expected snapshot, its row, the target)
_Judged = tuple[tuple[Any, InteractionState, np.ndarray], InteractionState, np.ndarray, Any]


def _judge_as_the_skills(judged: list[_Judged], seen: Counter[str]) -> None:
    """The compiled success tests (and "target gone") equal each built-in skill's own
    ``succeeded`` (and ``target_gone``) on every pair of consecutive snapshots."""
    if not judged:
        return
    before = np.stack([previous[2] for previous, _, _, _ in judged])
    after = np.stack([row for _, _, row, _ in judged])
    for name, skill in _SKILLS.items():
        kind = CompiledGrids.judge_kind(skill)
        assert kind != compiled_judge.PYTHON, name  # every built-in skill is compiled
        succeeded, gone = CompiledGrids.judge([kind] * len(judged), before, after)
        for q, (previous, expected, _, obj) in enumerate(judged):
            own = skill.succeeded(previous[1], expected, obj)
            assert succeeded[q] == own, (name, previous[1], expected)
            assert gone[q] == expected.target_gone, (name, expected)
            seen[f"{name} succeeded"] += own


_EVENTS = (
    "door opened",
    "door closed",
    "door unlocked",
    "box revealed",
    "revealed content in the kept cell",
    "content appeared",
    "picked up",
    "dropped",
    "target carried",
    "target in front",
    "carrying next to a door",
    "identity given",
    "observation skipped",
    "success",
    "truncated",
    "reset",
    "goal moved",
    *(f"{name} succeeded" for name in _SKILLS),
)


def test_compiled_observation_and_snapshot() -> None:
    assert_seen(_play(400, seed=0), _EVENTS)  # 4,000 steps


@pytest.mark.slow
def test_compiled_observation_and_snapshot_long() -> None:
    assert_seen(long_play(_play), _EVENTS)


@pytest.mark.parametrize("wrapper", [FastObservationWrapper, ObjectViewWrapper])
def test_load_goes_on_with_a_wrappers_numbering(wrapper: type[gym.Wrapper]) -> None:
    """Loaded mid-episode from an observation wrapper, the numbering is the wrapper's:
    identities it gave are kept and new ones follow its last."""
    ref = wrapper(make_env("full"))
    ref.reset(seed=5)
    actions = np.random.default_rng(5).choice(7, size=600, p=BIAS).tolist()
    for action in actions[:200]:
        ref.step(action)
    given = ref.identity_of
    assert sum(1 for obj in ref.unwrapped.grid.grid if given(obj)) > 3  # some seen
    compiled = CompiledGrids([ref])
    objects = compiled.objects(0)
    assert [compiled.identity(0, i) for i in range(1, len(objects))] == [
        given(obj) for obj in objects[1:]
    ]
    at_load = int(compiled.next_identity[0])
    for tick, action in enumerate(actions[200:]):
        compiled.step([action])
        obs, _, terminated, truncated, _ = ref.step(action)
        got = compiled.observation_dicts()[0]
        assert np.array_equal(got["object_ids"], obs["object_ids"]), tick
        assert got["carried_id"] == obs["carried_id"], tick
        assert np.array_equal(got["image"], obs["image"]), tick
        if terminated or truncated:
            break
    assert int(compiled.next_identity[0]) > at_load  # new identities followed the wrapper's


def test_snapshots_refuse_pairs_that_name_no_object() -> None:
    """An environment index out of range, or a target that is no object id of its
    environment (0, or past its last), is one clear error, not a row read from
    another environment's memory."""
    refs = [FastObservationWrapper(make_env(name)) for name in ("full", "task2")]
    for seed, ref in enumerate(refs):
        ref.reset(seed=seed)
    compiled = CompiledGrids([ref.env for ref in refs])
    last = [len(compiled.objects(n)) - 1 for n in range(2)]
    rows = compiled.snapshots([0, 1], last)  # each environment's last object: fine
    assert rows.shape == (2, len(SNAPSHOT_FIELDS))
    with pytest.raises(ValueError, match="out of range"):
        compiled.snapshots([0, 2], [1, 1])
    with pytest.raises(ValueError, match="out of range"):
        compiled.snapshots([-1], [1])
    with pytest.raises(ValueError, match="object ids"):
        compiled.snapshots([1, 0], [1, 0])
    with pytest.raises(ValueError, match="object ids"):
        compiled.snapshots([0], [last[0] + 1])
    assert compiled.snapshots([], []).shape == (0, len(SNAPSHOT_FIELDS))


def test_numbering_without_observations() -> None:
    """Steps taken without asking for observations number objects as the wrapper,
    which observes every state, does: each state is observed before the next step."""
    refs = [FastObservationWrapper(make_env(name)) for name in ("full", "task2")]
    for seed, ref in enumerate(refs):
        ref.reset(seed=seed)
    compiled = CompiledGrids([ref.env for ref in refs])
    rng = np.random.default_rng(0)
    for tick in range(300):
        actions = rng.choice(7, size=len(refs), p=BIAS).tolist()
        compiled.step(actions)
        steps = [ref.step(action) for ref, action in zip(refs, actions)]
        if tick % 50 == 49:
            for n, got in enumerate(compiled.observation_dicts()):
                _assert_same_obs(got, steps[n][0], f"env {n} tick {tick}")
    # Observed only every 50 steps, yet identities were given along the way.
    assert int(compiled.next_identity.min()) > 8


class _Sparse(FastObservationWrapper):
    """The wrapper observing only the states :meth:`observe` is called on."""

    def observation(self) -> Any:  # type: ignore[override]
        return None

    def observe(self) -> dict[str, Any]:
        return FastObservationWrapper.observation(self)


def test_numbering_over_the_observed_states_only() -> None:
    """With observe_every_state off, identities are given over the states observed,
    as a wrapper that observes only those gives them (and differ from the numbering
    over every state)."""
    names = ("full", "task2")
    sparse = [_Sparse(make_env(name)) for name in names]
    every = [FastObservationWrapper(make_env(name)) for name in names]
    for seed, (ref, other) in enumerate(zip(sparse, every)):
        ref.reset(seed=seed)
        ref.observe()
        other.reset(seed=seed)
    compiled = CompiledGrids([ref.env for ref in sparse], observe_every_state=False)
    compiled.observations()  # the reset states, which the wrappers observed
    rng = np.random.default_rng(0)
    differ = 0
    for tick in range(300):
        actions = rng.choice(7, size=len(names), p=BIAS).tolist()
        compiled.step(actions)
        full = [other.step(action)[0] for other, action in zip(every, actions)]
        for ref, action in zip(sparse, actions):
            ref.step(action)
        if tick % 50 == 49:
            for n, got in enumerate(compiled.observation_dicts()):
                _assert_same_obs(got, sparse[n].observe(), f"env {n} tick {tick}")
                differ += not np.array_equal(got["object_ids"], full[n]["object_ids"])
    assert differ > 0


def test_nested_boxes_and_refusals(monkeypatch: pytest.MonkeyPatch) -> None:
    """A box within a box is described to the bottom; targets that are no object,
    and boxes nested past what a description holds, are refused. The snapshots are
    InteractionState's in every way (equality, hash, repr), built either way."""
    env = gym.make("MiniGrid-Empty-8x8-v0")
    env.reset(seed=0)
    base = env.unwrapped
    base.agent_pos, base.agent_dir = (1, 1), 0
    inner = Key("yellow")
    middle = Box("green", contains=inner)
    outer = Box("red", contains=middle)
    base.grid.set(2, 1, outer)
    base.grid.set(3, 1, Door("blue", is_locked=True))
    base.grid.set(1, 2, Ball("purple"))
    compiled = CompiledGrids([env])
    objects = compiled.objects(0)
    targets = list(range(1, int(compiled.object_counts[0])))
    states = compiled.interaction_states([0] * len(targets), targets)
    monkeypatch.setattr(compiled_obs, "_FILL", False)  # through InteractionState(...)
    built = compiled.interaction_states([0] * len(targets), targets)
    for target, state, other in zip(targets, states, built):
        expected = InteractionState.from_env(env, objects[target])
        assert state == expected == other, target
        assert hash(state) == hash(expected) and repr(state) == repr(expected), target
        assert type(state) is InteractionState
        with pytest.raises(dataclasses.FrozenInstanceError):
            state.agent_dir = 3  # type: ignore[misc]
    outer_state = states[objects.index(outer) - 1]
    assert outer_state.target == ObjectInfo(
        "box", "red", contains=ObjectInfo("box", "green", contains=ObjectInfo("key", "yellow"))
    )
    assert outer_state.target_in_front and outer_state.front_next_to_door
    rows = compiled.snapshots([0], [objects.index(outer)])
    assert rows.shape == (1, len(SNAPSHOT_FIELDS))
    compiled.step([5])  # the outer box becomes the middle one
    previous = outer_state
    after = compiled.interaction_states([0], [objects.index(outer)], [previous])[0]
    env.step(5)
    assert after == InteractionState.from_env(env, outer, previous)
    assert after.target_gone and after.cell == previous.target.contains
    with pytest.raises(ValueError, match="object ids"):
        compiled.snapshots([0], [0])
    with pytest.raises(ValueError, match="object ids"):
        compiled.snapshots([0], [len(objects)])
    with pytest.raises(ValueError, match="out of range"):
        compiled.snapshots([1], [1])
    with pytest.raises(ValueError, match="one length"):
        compiled.snapshots([0, 0], [1])
    deep: Any = Key("red")
    for _ in range(5):
        deep = Box("grey", contains=deep)
    base.grid.set(4, 4, deep)
    with pytest.raises(ValueError, match="nested more than 5"):
        CompiledGrids([env])
    # Other view sizes step as before; only their observations are refused.
    narrow = gym.make("MiniGrid-Empty-5x5-v0", agent_view_size=5)
    narrow.reset(seed=0)
    compiled = CompiledGrids([narrow])
    compiled.step([2])
    narrow.step(2)
    assert compiled.interaction_states([0], [1])[0] == InteractionState.from_env(
        narrow, compiled.objects(0)[1]
    )
    with pytest.raises(ValueError, match="agent_view_size=7"):
        compiled.observations()


def test_carried_identity_follows_the_view() -> None:
    """An object carried from the start and never seen gets its identity after the
    view's new ones, as the wrapper gives it."""
    ref = FastObservationWrapper(gym.make("MiniGrid-Empty-8x8-v0"))
    ref.reset(seed=0)
    base = ref.unwrapped
    base.agent_pos, base.agent_dir = (1, 1), 0
    base.grid.set(3, 1, Ball("blue"))
    base.grid.set(2, 2, Box("red", contains=Key("green")))
    base.carrying = Key("yellow")
    ref.resync()
    compiled = CompiledGrids([ref])
    got = compiled.observation_dicts()[0]
    expected = ref.observation()
    _assert_same_obs(got, expected, "carrying from the start")
    assert int(expected["carried_id"]) == 3  # after the ball and the box


def test_growing_the_batch_keeps_identities() -> None:
    """Loading a bigger grid into a batch sized for smaller ones keeps the other
    environments' identities and the numbering they go on with."""
    refs = [FastObservationWrapper(make_env("1dlhb")) for _ in range(2)]
    for seed, ref in enumerate(refs):
        ref.reset(seed=seed)
    compiled = CompiledGrids([ref.env for ref in refs])
    actions = np.random.default_rng(1).choice(7, size=(200, 2), p=BIAS).tolist()
    for tick, pair in enumerate(actions):
        if tick == 100:
            big = FastObservationWrapper(make_env("full"))
            big.reset(seed=3)
            compiled.load(1, big)
            refs[1] = big
        compiled.step(pair)
        got = compiled.observation_dicts()
        for n, (ref, action) in enumerate(zip(refs, pair)):
            _assert_same_obs(got[n], ref.step(action)[0], f"env {n} tick {tick}")
    assert int(compiled.next_identity[0]) > 2  # env 0 had identities to keep
