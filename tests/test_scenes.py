"""Skill pretraining scenes: targets, start poses, rewards and determinism."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import pytest
from kix_registry import InteractionState, Skill
from kix_registry.manager import discover
from minigrid.core.constants import DIR_TO_VEC

from kix_cli.envs.scenes import SCENE_SKILLS, SkillScene, SkillSceneEnv

SEEDS = range(30)
LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE, DONE = range(7)


@pytest.fixture(scope="module")
def skills() -> dict[str, Skill]:
    registry = discover()
    return {name: registry.get(name).skill for name in SCENE_SKILLS}


def cases() -> list[tuple[str, str]]:
    return [
        (name, variant)
        for name in SCENE_SKILLS
        for variant in ("kix-a", "kix-r")
        if not (name == "reach" and variant == "kix-a")
    ]


def room_of(pos: tuple[int, int]) -> tuple[int, int]:
    return pos[0] // 5, pos[1] // 5


def shortest_reach(scene: SkillScene) -> int | None:
    """Fewest left/right/forward actions until the target is the object in front."""
    grid, target = scene.grid, scene.target
    start = (int(scene.agent_pos[0]), int(scene.agent_pos[1]), int(scene.agent_dir))
    seen = {start: 0}
    queue = deque([start])
    while queue:
        x, y, d = queue.popleft()
        dx, dy = DIR_TO_VEC[d]
        if seen[(x, y, d)] > 0 and grid.get(x + dx, y + dy) is target:
            return seen[(x, y, d)]
        front = grid.get(x + dx, y + dy)
        moves = [(x, y, (d + 1) % 4), (x, y, (d - 1) % 4)]
        if front is None or front.can_overlap():
            moves.append((x + dx, y + dy, d))
        for pose in moves:
            if pose not in seen:
                seen[pose] = seen[(x, y, d)] + 1
                queue.append(pose)
    return None


@pytest.mark.parametrize(("name", "variant"), cases())
def test_scenes_start_as_the_skill_needs(skills: dict[str, Skill], name: str, variant: str) -> None:
    env = SkillSceneEnv(skills[name], variant)
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        scene, target = env.scene, env.target
        assert obs.shape == (4, 7, 7) and obs.dtype == np.float32
        assert env.observation_space.contains(obs)
        state = InteractionState.from_env(scene, target)
        where = f"{name} {variant} seed {seed}"
        if name == "drop":
            assert state.target_carried and target.type in ("key", "ball", "box"), where
            assert not obs[3].any(), where  # carried: not in the view grid
            front_free = [
                scene.grid.get(*(scene.agent_pos + DIR_TO_VEC[d])) is None for d in range(4)
            ]
            assert any(front_free), where  # a drop is possible after turning
            continue
        assert obs[3].sum() == 1, f"target not visible at the start: {where}"
        assert state.target_present, where
        assert target.type in skills[name].applies_to, where
        if name != "open-with-key":
            assert scene.carrying is None, where
        if name == "open":
            assert state.target.state == "closed", where
        elif name == "open-with-key":
            assert state.target.state == "locked", where
            assert scene.carrying.type == "key" and scene.carrying.color == target.color, where
            assert state.carrying is not None and state.carrying.color == target.color
        elif name == "reveal":
            assert target.type == "box", where
        if variant == "kix-r" and name != "reach":
            assert state.target_in_front, where
        if name == "reach":
            assert not state.target_in_front, where


def test_reach_is_solvable_within_budget(skills: dict[str, Skill]) -> None:
    skill = skills["reach"]
    env = SkillSceneEnv(skill, "kix-r")
    other_room = 0
    types = set()
    for seed in SEEDS:
        env.reset(seed=seed)
        distance = shortest_reach(env.scene)
        assert distance is not None and 0 < distance <= env.budget, f"seed {seed}: {distance}"
        pos = env.scene.agent_pos
        types.add(env.target.type)
        if env.target.type != "door" and room_of(pos) != room_of(env.target.cur_pos):
            other_room += 1
    assert other_room > 0, "reach never starts in the neighbouring room"
    assert "door" in types and len(types) >= 3


def test_kix_a_targets_are_reachable_within_budget(skills: dict[str, Skill]) -> None:
    for name in ("open", "pickup", "reveal"):
        env = SkillSceneEnv(skills[name], "kix-a")
        for seed in range(10):
            env.reset(seed=seed)
            if env.scene.grid.get(*env.scene.front_pos) is env.target:
                continue  # already next to it
            distance = shortest_reach(env.scene)
            assert distance is not None and distance < env.budget, f"{name} seed {seed}"


@pytest.mark.parametrize(
    ("name", "action"),
    [("open", TOGGLE), ("open-with-key", TOGGLE), ("reveal", TOGGLE)] + [("pickup", PICKUP)],
)
def test_kix_r_one_action_succeeds(skills: dict[str, Skill], name: str, action: int) -> None:
    env = SkillSceneEnv(skills[name], "kix-r")
    for seed in SEEDS:
        env.reset(seed=seed)
        _, reward, terminated, truncated, info = env.step(action)
        assert (reward, terminated, truncated) == (1.0, True, False), f"{name} seed {seed}"
        assert info == {"success": True, "steps": 1}


def test_wrong_action_does_not_succeed(skills: dict[str, Skill]) -> None:
    env = SkillSceneEnv(skills["open"], "kix-r")
    env.reset(seed=3)
    _, reward, terminated, truncated, info = env.step(PICKUP)
    assert (reward, terminated, truncated, info) == (0.0, False, False, {})


def _front_touches_door(scene) -> bool:
    fx, fy = scene.front_pos
    for dx, dy in ((1, 0), (0, 1), (-1, 0), (0, -1)):
        cell = scene.grid.get(fx + dx, fy + dy)
        if cell is not None and cell.type == "door":
            return True
    return False


def _drop_scenes(skills: dict[str, Skill]):
    """Drop's KIX-R scene reset with each of SEEDS in turn: (seed, env, scene)."""
    env = SkillSceneEnv(skills["drop"], "kix-r")
    for seed in SEEDS:
        env.reset(seed=seed)
        yield seed, env, env.scene


def test_drop_succeeds_when_facing_an_empty_cell_away_from_doors(
    skills: dict[str, Skill],
) -> None:
    blocked = before_door = 0
    for seed, env, scene in _drop_scenes(skills):
        before_door += scene.grid.get(*scene.front_pos) is None and _front_touches_door(scene)
        steps = 0
        while scene.grid.get(*scene.front_pos) is not None or _front_touches_door(scene):
            env.step(LEFT)
            steps += 1
            if steps == 4:
                break
        if steps == 4:
            continue  # no clean drop from this cell: turning alone does not do
        blocked += steps > 0
        obs, reward, terminated, _, info = env.step(DROP)
        assert reward == 1.0 and terminated and info["steps"] == steps + 1, f"seed {seed}"
        assert obs[3].sum() == 1  # the dropped target is now in view, in front
    assert blocked > 0, "drop never starts facing a blocked cell"
    assert before_door > 0, "drop never starts where a blocking ball is picked up"


def test_drop_next_to_a_door_is_not_a_success(skills: dict[str, Skill]) -> None:
    tried = 0
    for _, env, scene in _drop_scenes(skills):
        if scene.grid.get(*scene.front_pos) is None and _front_touches_door(scene):
            _, reward, terminated, _, _ = env.step(DROP)
            assert reward == 0.0 and not terminated  # dropped, but blocking a doorway
            tried += 1
    assert tried > 0


def test_drop_sometimes_starts_in_an_open_doorway(skills: dict[str, Skill]) -> None:
    # Where a door has just been opened with a key: no drop is clean from the doorway
    # itself, so the skill must learn to step into a room first.
    in_doorway = 0
    for seed, env, scene in _drop_scenes(skills):
        cell = scene.grid.get(*scene.agent_pos)
        if cell is None or cell.type != "door":
            continue
        assert cell.is_open, f"seed {seed}"
        in_doorway += 1
        _, reward, terminated, _, _ = env.step(DROP)
        assert reward == 0.0 and not terminated, f"seed {seed}"
    assert in_doorway > 0, "drop never starts in a doorway"


def test_budget_exhaustion_truncates(skills: dict[str, Skill]) -> None:
    for name, variant in (("open", "kix-r"), ("pickup", "kix-a")):
        env = SkillSceneEnv(skills[name], variant)
        env.reset(seed=5)
        for step in range(1, env.budget + 1):
            _, reward, terminated, truncated, info = env.step(DONE)
            assert reward == 0.0 and not terminated
            assert truncated == (step == env.budget)
        assert info == {"success": False, "steps": env.budget}
        assert env.budget == skills[name].budget(variant)


def test_target_gone_terminates(skills: dict[str, Skill]) -> None:
    """Toggling a box that pickup targets replaces it by its content: a failure."""
    env = SkillSceneEnv(skills["pickup"], "kix-r")
    boxes = 0
    for seed in SEEDS:
        env.reset(seed=seed)
        if env.target.type != "box":
            continue
        boxes += 1
        _, reward, terminated, truncated, info = env.step(TOGGLE)
        assert (reward, terminated, truncated) == (0.0, True, False), f"seed {seed}"
        assert info == {"success": False, "steps": 1}
    assert boxes > 0


def test_same_seed_same_scene(skills: dict[str, Skill]) -> None:
    for name in ("reach", "pickup", "drop"):
        env = SkillSceneEnv(skills[name], "kix-r")
        other = SkillSceneEnv(skills[name], "kix-r")
        for seed in (0, 7, 11):
            a, _ = env.reset(seed=seed)
            b, _ = other.reset(seed=seed)
            c, _ = env.reset(seed=seed)
            assert np.array_equal(a, b) and np.array_equal(a, c)
            assert np.array_equal(env.scene.grid.encode(), other.scene.grid.encode())
            for action in (FORWARD, LEFT, FORWARD, RIGHT):
                assert np.array_equal(env.step(action)[0], other.step(action)[0])
    seeded = SkillSceneEnv(skills["open"], "kix-r", seed=4)
    assert np.array_equal(seeded.reset()[0], env.__class__(skills["open"]).reset(seed=4)[0])
    scenes = {env.reset(seed=s)[0].tobytes() for s in range(10)}
    assert len(scenes) > 5, "different seeds should give different scenes"


def test_unobserved_reset_generates_the_same_scene(skills: dict[str, Skill]) -> None:
    """reset_unobserved (for a compiled engine) leaves the scene reset() would, seeds
    and the constructor's seed alike; a step after it observes the grid afresh."""
    for name in ("reach", "open-with-key", "drop"):
        plain = SkillSceneEnv(skills[name], "kix-r", seed=9)
        unobserved = SkillSceneEnv(skills[name], "kix-r", seed=9)
        for _ in range(3):  # the constructor's seed, then the generator's next scenes
            plain.reset()
            unobserved.reset_unobserved()
            assert unobserved.before is None and unobserved.steps == 0
            a, b = plain.scene, unobserved.scene
            assert np.array_equal(a.grid.encode(), b.grid.encode())
            assert tuple(a.agent_pos) == tuple(b.agent_pos) and a.agent_dir == b.agent_dir
            assert (a.carrying is None) == (b.carrying is None)
        obs, *_ = unobserved.wrapper.step(LEFT)
        plain.wrapper.step(LEFT)
        assert np.array_equal(obs["image"], plain.scene.gen_obs()["image"])
        with pytest.raises(RuntimeError, match="reset"):
            unobserved.step(LEFT)


def test_shaped_reward(skills: dict[str, Skill]) -> None:
    env = SkillSceneEnv(skills["pickup"], "kix-r", shaped=True)
    env.reset(seed=2)
    env.step(LEFT)
    env.step(RIGHT)
    _, reward, terminated, _, info = env.step(PICKUP)
    assert terminated and info == {"success": True, "steps": 3}
    assert reward == pytest.approx(1 - 0.9 * 3 / env.budget)
    assert 0.0 < reward < 1.0


def test_scene_never_ends_by_itself() -> None:
    scene = SkillScene("reach", max_steps=5)
    scene.reset(seed=0)
    results = [scene.step(TOGGLE)[1:4] for _ in range(5)]
    assert results[:4] == [(0.0, False, False)] * 4
    assert results[4] == (0.0, False, True)


class Kick(Skill):
    """A third-party skill with no dedicated scene builder."""

    name = "kick"
    description = "Kick a ball."
    applies_to = ("ball",)

    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        return after.target_pos != before.target_pos


@pytest.mark.parametrize("variant", ["kix-a", "kix-r"])
def test_generic_scene_for_unknown_skill(variant: str) -> None:
    assert "kick" not in SCENE_SKILLS
    env = SkillSceneEnv(Kick(), variant)
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        assert env.target.type == "ball"
        assert obs[3].sum() == 1
        assert env.scene.mission == f"kick the {env.target.color} ball"


class Juggle(Kick):
    """A third-party skill that acts on the carried object."""

    name = "juggle"
    applies_to = ("ball", "door")
    carried = "only"


def test_generic_scene_with_carried_target() -> None:
    env = SkillSceneEnv(Juggle(), "kix-r")
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        assert env.scene.carrying is env.target and env.target.type == "ball"
        assert not obs[3].any()


def test_bad_arguments(skills: dict[str, Skill]) -> None:
    with pytest.raises(ValueError, match="variant"):
        SkillSceneEnv(skills["reach"], "kix-a")
    with pytest.raises(ValueError, match="variant"):
        SkillScene("open", "kix-x")
    with pytest.raises(ValueError, match="object types"):
        SkillScene("kick", applies_to=("lava",))


@pytest.mark.parametrize("name", ["reach", "pickup", "open"])
def test_compiled_sight_check_is_minigrids(name: str) -> None:
    """``sees_cell`` (every candidate start pose's view in one compiled call) says
    what minigrid's own ``agent_sees`` says, for every pose on every free cell."""
    from kix_cli.envs.compiled_view import sees_cell

    checked = seen = 0
    for seed in range(12):
        scene = SkillScene(name, "kix-a")
        scene.reset(seed=seed)
        target = tuple(int(v) for v in scene.target.cur_pos)
        opaque = scene._opaque_grid()
        poses = [(*pos, d) for pos in scene._free_cells(scene.active) for d in range(4)]
        verdicts = sees_cell(opaque, np.array(poses), target)
        for (x, y, d), verdict in zip(poses, verdicts.tolist()):
            scene.agent_pos, scene.agent_dir = np.array((x, y)), d
            assert verdict == bool(scene.agent_sees(*target)), (seed, x, y, d)
            checked += 1
            seen += verdict
    assert checked > 1000 and 0 < seen < checked  # both answers occur


def _walkable_to(scene: SkillScene, target: tuple[int, int]) -> set[tuple[int, int]]:
    """Cells from which the agent can walk next to ``target``, by a search in Python."""

    def passable(pos: tuple[int, int]) -> bool:
        inside = 0 <= pos[0] < scene.grid.width and 0 <= pos[1] < scene.grid.height
        cell = scene.grid.get(*pos) if inside else None
        return inside and (cell is None or (cell.type == "door" and cell.is_open))

    def around(pos: tuple[int, int]) -> list[tuple[int, int]]:
        return [(pos[0] + int(dx), pos[1] + int(dy)) for dx, dy in DIR_TO_VEC]

    seen = {p for p in around(target) if passable(p)}
    queue = deque(seen)
    while queue:
        for nxt in around(queue.popleft()):
            if nxt not in seen and passable(nxt):
                seen.add(nxt)
                queue.append(nxt)
    return seen


@pytest.mark.parametrize("name", ["reach", "open", "drop"])
def test_compiled_reachability_is_a_breadth_first_search(name: str) -> None:
    """``cells_reaching`` (one compiled search) finds the cells a search in Python
    finds, in scenes with open, closed and locked doors."""
    from kix_cli.envs.compiled_view import cells_reaching

    sizes = set()
    for seed in range(20):
        scene = SkillScene(name, "kix-a")
        scene.reset(seed=seed)
        for pos in [tuple(int(v) for v in scene.target.cur_pos), (1, 1), (0, 0)]:
            passable, _ = scene._grid_masks()
            found = cells_reaching(passable, pos)
            expected = _walkable_to(scene, pos)
            assert set(zip(*np.nonzero(found))) == expected, (seed, pos)
            sizes.add(len(expected))
    assert len(sizes) > 5 and 0 in sizes  # varied scenes, and a walled-in corner


def test_the_room_grid_is_minigrids() -> None:
    """``SkillScene._room_grid`` builds RoomGrid's rooms, walls and door positions from
    the same draws, leaving the generator where minigrid's leaves it."""
    from minigrid.core.roomgrid import RoomGrid

    for seed in range(30):
        ours, theirs = SkillScene("reach"), SkillScene("reach")
        ours.reset(seed=seed)
        theirs.reset(seed=seed)
        ours._room_grid(ours.width, ours.height)
        RoomGrid._gen_grid(theirs, theirs.width, theirs.height)
        assert np.array_equal(ours.grid.encode(), theirs.grid.encode())
        for row_a, row_b in zip(ours.room_grid, theirs.room_grid):
            for a, b in zip(row_a, row_b):
                assert (a.top, a.size, a.door_pos) == (b.top, b.size, b.door_pos)
                assert [n and n.top for n in a.neighbors] == [n and n.top for n in b.neighbors]
        assert ours.np_random.bit_generator.state == theirs.np_random.bit_generator.state


def test_grid_masks_read_every_cell_as_minigrid_says() -> None:
    """The masks compare most cells by identity (empty, the shared wall); any other
    object, a wall of its own included, is asked."""
    from minigrid.core.world_object import Wall

    scene = SkillScene("reach")
    for seed in range(20):
        scene.reset(seed=seed)
        scene.grid.set(1, 1, Wall())  # a wall that is not the scenes' shared one
        passable, opaque = scene._grid_masks()
        for y in range(scene.height):
            for x in range(scene.width):
                cell = scene.grid.get(x, y)
                open_door = cell is not None and cell.type == "door" and cell.is_open
                assert passable[x, y] == (cell is None or open_door)
                assert opaque[x, y] == (cell is not None and not cell.see_behind())
