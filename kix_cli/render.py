"""Episode replays: what the agent did, frame by frame, with the meta level's decision.

Each frame is MiniGrid's full-grid rendering (the agent's view highlighted) with the
current recommendation drawn on it: the target object framed, and a caption with the
interaction, the skill acting (KIX-R runs ``reach`` first) and its step count. Frames
are written as an animated GIF, or as a PNG strip of every n-th frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from kix_registry.weights import atomic_write

TILE = 16  # pixels per grid cell: small files, still legible


@dataclass
class Replay:
    """The frames of one episode and how it ended."""

    frames: list[np.ndarray] = field(default_factory=list)
    captions: list[str] = field(default_factory=list)
    success: bool = False
    steps: int = 0
    env_return: float = 0.0


def _frame(env: Any, target: Any = None) -> np.ndarray:
    base = env.unwrapped
    image = base.get_frame(highlight=True, tile_size=TILE)
    pos = getattr(target, "cur_pos", None)
    if target is not None and pos is not None and pos[0] >= 0:
        x, y = int(pos[0]) * TILE, int(pos[1]) * TILE
        image = image.copy()
        for width in range(2):  # a 2-pixel yellow frame round the target cell
            image[y + width, x : x + TILE] = (255, 220, 0)
            image[y + TILE - 1 - width, x : x + TILE] = (255, 220, 0)
            image[y : y + TILE, x + width] = (255, 220, 0)
            image[y : y + TILE, x + TILE - 1 - width] = (255, 220, 0)
    return image


def replay_kix(ckpt_path: str | Path, env: str, seed: int, max_steps: int | None = None) -> Replay:
    """Play one episode of a KIX checkpoint on ``env`` (reset seed ``seed``)."""
    from kix_cli.agent import KixAgent
    from kix_cli.interaction.recommender import EXPLORE

    agent = KixAgent.from_checkpoint(ckpt_path, env)
    names = agent.meta.config.interactions
    (instance,) = agent.task_envs(1)
    runner = agent.runner([instance], seed, episode_seeds=iter([seed]))
    replay = Replay()
    replay.frames.append(_frame(instance))
    replay.captions.append("start")
    limit = max_steps or instance.unwrapped.max_steps
    while replay.steps < limit:
        attempt = runner.attempts[0]
        caption = _caption(attempt, names)
        target = attempt.target if attempt is not None else None
        result = runner.tick()
        if result.episodes:
            episode = result.episodes[0]
            replay.success, replay.env_return = episode.success, episode.env_return
            replay.steps = episode.length
            break
        if result.frames:
            replay.steps += result.frames
            now = runner.attempts[0]
            replay.frames.append(_frame(instance, now.target if now else target))
            if any(t.interaction == EXPLORE for _, t in result.transitions):
                caption = "explore: the meta level chose a step to look around"
            replay.captions.append(_caption(now, names) if now else caption)
    replay.captions.append(_ending(replay))
    replay.frames.append(replay.frames[-1])
    return replay


def _caption(attempt: Any, names: list[str]) -> str:
    if attempt is None:
        return "no candidate visible: exploring"
    target = attempt.target
    interaction = names[attempt.decision.interaction]
    phase = attempt.phases[attempt.phase]
    what = f"{getattr(target, 'color', '')} {getattr(target, 'type', 'object')}"
    return f"{interaction} {what} | {phase} step {attempt.steps}"


def _ending(replay: Replay) -> str:
    outcome = "goal reached" if replay.success else "goal not reached"
    return f"{outcome} after {replay.steps} steps, return {replay.env_return:.3f}"


def replay_planner(env: str, seed: int) -> Replay:
    """Play one episode with the privileged planner."""
    from kix_cli.envs.catalog import make_env
    from kix_cli.envs.planner import PrivilegedPlanner

    instance = make_env(env)
    instance.reset(seed=seed)
    planner = PrivilegedPlanner(instance)
    replay = Replay(frames=[_frame(instance)], captions=["planner: start"])
    while True:
        action = planner.act()
        _, reward, terminated, truncated, _ = instance.step(action)
        replay.steps += 1
        replay.env_return += float(reward)
        kind = planner.interactions[-1].kind if planner.interactions else "plan"
        replay.frames.append(_frame(instance))
        replay.captions.append(f"planner: {kind}")
        if terminated or truncated:
            replay.success = bool(terminated and reward > 0)
            break
    replay.captions.append(_ending(replay))
    replay.frames.append(replay.frames[-1])
    return replay


def _annotated(frame: np.ndarray, caption: str, index: int) -> Any:
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    banner = 30
    canvas = Image.new("RGB", (image.width, image.height + banner), "white")
    canvas.paste(image, (0, 0))
    draw = ImageDraw.Draw(canvas)
    draw.text((4, image.height + 3), f"t={index}", fill="black")
    draw.text((4, image.height + 15), caption[:80], fill="black")
    return canvas


def write_gif(replay: Replay, path: Path, frame_ms: int = 120) -> Path:
    """The replay as an animated GIF, written atomically."""
    images = [_annotated(f, c, i) for i, (f, c) in enumerate(zip(replay.frames, replay.captions))]
    return atomic_write(path, lambda handle: images[0].save(
        handle, format="GIF", save_all=True, append_images=images[1:], duration=frame_ms, loop=0
    ))  # fmt: skip


def write_strip(replay: Replay, path: Path, columns: int = 8, every: int | None = None) -> Path:
    """Every ``every``-th frame (about 32 in all by default) side by side, as a PNG."""
    from PIL import Image

    count = len(replay.frames)
    step = every or max(1, count // 32)
    picks = [*range(0, count - 1, step), count - 1]
    images = [_annotated(replay.frames[i], replay.captions[i], i) for i in picks]
    width, height = images[0].size
    rows = (len(images) + columns - 1) // columns
    sheet = Image.new("RGB", (width * min(columns, len(images)), height * rows), "white")
    for n, image in enumerate(images):
        sheet.paste(image, ((n % columns) * width, (n // columns) * height))
    return atomic_write(path, lambda handle: sheet.save(handle, format="PNG"))
