"""What the agent's recognition system sees: the 7x7 view plus object identities.

The paper's agent "can access its partial view X and associate objects with their
corresponding types", and its view "contains objects with identifiers". MiniGrid's
observation has types, colours and states but no identifiers, so
:class:`ObjectViewWrapper` adds them: for every *visible* object cell of the view
(and the carried object) a small integer that stays the same for the same object
throughout an episode. Identities are looked up only for cells the observation
already shows; the hidden part of the grid is never read.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from minigrid.core.constants import DIR_TO_VEC, OBJECT_TO_IDX

VIEW_SIZE = 7
# The agent sits at the bottom centre of its egocentric view, facing "up" (row 0).
AGENT_VIEW_POS = (VIEW_SIZE // 2, VIEW_SIZE - 1)
OBJECT_TYPE_IDS = frozenset(OBJECT_TO_IDX[t] for t in ("door", "key", "ball", "box"))


def view_to_world(
    agent_pos: tuple[int, int], agent_dir: int, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of egocentric view cells (i, j) (column, row)."""
    fx, fy = DIR_TO_VEC[agent_dir]
    rx, ry = -fy, fx  # the agent's right-hand side
    forward = AGENT_VIEW_POS[1] - j
    right = i - AGENT_VIEW_POS[0]
    return agent_pos[0] + forward * fx + right * rx, agent_pos[1] + forward * fy + right * ry


class ObjectIdentities:
    """Per-episode identities: 1, 2, 3, ... in the order objects are first seen."""

    def __init__(self) -> None:
        # Keep the objects themselves so their id() cannot be reused within an episode.
        self._ids: dict[int, tuple[object, int]] = {}

    def reset(self) -> None:
        self._ids.clear()

    def known(self, obj: object) -> int:
        """The identity given to ``obj`` so far, 0 if it has not been seen."""
        entry = self._ids.get(id(obj))
        return 0 if entry is None else entry[1]

    def object_of(self, identity: int) -> object | None:
        """The object that was given ``identity`` (``None`` if none was)."""
        for obj, ident in self._ids.values():
            if ident == identity:
                return obj
        return None

    def __call__(self, obj: object) -> int:
        entry = self._ids.get(id(obj))
        if entry is None:
            entry = (obj, len(self._ids) + 1)
            self._ids[id(obj)] = entry
        return entry[1]


class ObjectViewWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Adds ``object_ids`` (7x7 int32, 0 = no object) and ``carried_id`` to observations.

    Other keys are minigrid's own, so ``obs["image"]`` is exactly ``gen_obs()``'s.
    """

    def __init__(self, env: gym.Env) -> None:
        # Recorded so gymnasium can rebuild the wrapped env from its spec (check_env).
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self.identities = ObjectIdentities()
        spaces = dict(env.observation_space.spaces)
        spaces["object_ids"] = gym.spaces.Box(0, 2**31 - 1, (VIEW_SIZE, VIEW_SIZE), np.int32)
        spaces["carried_id"] = gym.spaces.Box(0, 2**31 - 1, (), np.int32)
        self.observation_space = gym.spaces.Dict(spaces)

    def reset(self, **kwargs: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.identities.reset()
        return self._add_ids(obs), info

    def step(self, action: int) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._add_ids(obs), reward, terminated, truncated, info

    def identity_of(self, obj: object) -> int:
        """The identity ``obj`` has been given this episode (0 if never seen)."""
        return self.identities.known(obj)

    def object_of(self, identity: int) -> Any:
        """The MiniGrid object behind an identity of this episode, or ``None``."""
        return self.identities.object_of(identity)

    def _add_ids(self, obs: dict[str, Any]) -> dict[str, Any]:
        base = self.env.unwrapped
        image = obs["image"]
        ids = np.zeros((VIEW_SIZE, VIEW_SIZE), dtype=np.int32)
        is_object = np.isin(image[:, :, 0], list(OBJECT_TYPE_IDS))
        is_object[AGENT_VIEW_POS] = False  # that cell shows what the agent carries
        i, j = np.nonzero(is_object)
        xs, ys = view_to_world(base.agent_pos, base.agent_dir, i, j)
        for vi, vj, x, y in zip(i, j, xs, ys):
            ids[vi, vj] = self.identities(base.grid.get(int(x), int(y)))
        obs = dict(obs)
        obs["object_ids"] = ids
        carried = base.carrying
        obs["carried_id"] = np.int32(self.identities(carried) if carried is not None else 0)
        return obs
