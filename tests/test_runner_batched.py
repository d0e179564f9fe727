"""``KixRunner.tick_batched``: a tick's steps taken together (the seam for a compiled
engine) plays exactly what ``tick`` plays, step for step, for the agents of both
presets and every helper they use: directed walks, masks and fail-fast (the bundled
KIX-R), the learned feasibility head and its judged fail-fast, frontier and revisit
walks, the explore option (the learned preset), and object memory with its recalls."""

from __future__ import annotations

from pathlib import Path

import pytest
from kix_registry.state import InteractionState

from kix_cli.agent import KixAgent
from kix_cli.checkpoint import load_checkpoint
from kix_cli.checkpoints import resolve_checkpoint
from kix_cli.envs.catalog import make_task_envs
from tests.compiled_play import tick_stepwise

LEARNED = Path(__file__).parent.parent / "experiments" / "learned-task0"

AGENTS = {
    "default preset": resolve_checkpoint("kix-r-task0"),
    "learned, feasibility head": LEARNED / "feas-c200k-s0.ckpt",
    "learned, object memory": LEARNED / "memory-s0.ckpt",
}


def _record(result, played: list) -> None:
    played += [
        (i, t.decision.logprob, t.decision.target_id, t.interaction, t.reward, t.steps, t.judged)
        for i, t in result.transitions
    ]
    played += [
        (s.env, s.skill, s.success, tuple(s.actions), tuple(s.logprobs)) for s in result.segments
    ]
    played += [(e.env, e.seed, e.success, e.length, e.env_return) for e in result.episodes]
    played.append(("frames", result.frames))


def _play(
    agent: KixAgent, batched: bool, per_episode: bool, ticks: int, env: str | None = None
) -> list:
    envs = make_task_envs(env or agent.config.env, 6, False)
    seeds = iter(range(700, 800)) if per_episode else None
    runner = agent.runner(envs, 11, episode_seeds=seeds, record_segments=lambda name: True)
    played: list = []

    def step_all(pairs: list[tuple[int, int]]) -> list:
        played.append(tuple(pairs))
        return [runner.envs[i].step(action) for i, action in pairs]

    for _ in range(ticks):
        if batched:
            result = runner.tick_batched(step_all)
        else:
            result, pairs = tick_stepwise(runner)
            played.append(tuple(pairs))
        _record(result, played)
    played.append((runner.skill_attempts, runner.skill_successes, runner.fast_failures))
    return played


@pytest.mark.parametrize("per_episode", [False, True], ids=["training", "evaluation"])
@pytest.mark.parametrize("name", list(AGENTS))
def test_batched_ticks_play_what_ticks_play(name: str, per_episode: bool) -> None:
    agent = KixAgent.from_checkpoint(load_checkpoint(AGENTS[name], map_optimizers=False))
    stepwise = _play(agent, batched=False, per_episode=per_episode, ticks=400)
    batched = _play(agent, batched=True, per_episode=per_episode, ticks=400)
    assert sum(1 for row in stepwise if row and row[0] == "frames") == 400
    transitions = [row for row in stepwise if len(row) == 7]
    assert len(transitions) > 20  # decisions were made and concluded, not only steps
    assert stepwise == batched


def test_a_batched_tick_refuses_a_short_list_of_outcomes() -> None:
    agent = KixAgent.from_checkpoint(load_checkpoint(resolve_checkpoint("kix-r-task0")))
    runner = agent.runner(make_task_envs(agent.config.env, 2, False), 0)
    with pytest.raises(ValueError, match="2 steps taken, 0 outcomes"):
        for _ in range(3):  # the first tick only decides: its skills act from the next
            runner.tick_batched(lambda pairs: [])


def _play_compiled(agent: KixAgent, per_episode: bool, ticks: int, env: str | None = None) -> list:
    """What :func:`_play` records, from a runner on the compiled engine."""
    envs = make_task_envs(env or agent.config.env, 6, False)
    seeds = iter(range(700, 800)) if per_episode else None
    runner = agent.runner(
        envs, 11, episode_seeds=seeds, record_segments=lambda name: True, compiled=True
    )
    played: list = []
    step_all = runner._compiled_steps

    def recorded(pairs: list[tuple[int, int]]) -> list:
        played.append(tuple(pairs))
        return step_all(pairs)

    runner._compiled_steps = recorded
    for _ in range(ticks):
        _record(runner.tick(), played)
    played.append((runner.skill_attempts, runner.skill_successes, runner.fast_failures))
    return played


@pytest.mark.parametrize("per_episode", [False, True], ids=["training", "evaluation"])
@pytest.mark.parametrize("name", list(AGENTS))
def test_the_compiled_engine_plays_what_minigrid_plays(name: str, per_episode: bool) -> None:
    """Step, observations, identities, snapshots and resets from the engine's
    arrays: the same steps, decisions, rewards, skill segments and episodes."""
    agent = KixAgent.from_checkpoint(load_checkpoint(AGENTS[name], map_optimizers=False))
    assert agent.compiled_engine_applies()
    reference = _play(agent, batched=False, per_episode=per_episode, ticks=400)
    compiled = _play_compiled(agent, per_episode=per_episode, ticks=400)
    assert reference == compiled


def test_a_compiled_runner_judges_a_skill_without_a_compiled_test_by_its_own_methods(
    monkeypatch,
) -> None:
    """Where a skill has no compiled test (``judge_kind`` 0), the compiled runner
    calls its ``succeeded`` and ``failed`` on the rows made InteractionState objects:
    the same play as with the compiled tests, and the skills' methods did the judging."""
    from kix_cli.envs.compiled_step import CompiledGrids

    agent = KixAgent.from_checkpoint(load_checkpoint(resolve_checkpoint("kix-r-task0")))
    judged = _play_compiled(agent, per_episode=True, ticks=300)
    calls = []
    for skill in agent.skills.values():
        own = skill.succeeded

        def counted(before, after, target, own=own):
            assert isinstance(before, InteractionState) and isinstance(after, InteractionState)
            calls.append(1)
            return own(before, after, target)

        monkeypatch.setattr(skill, "succeeded", counted)
    monkeypatch.setattr(CompiledGrids, "judge_kind", staticmethod(lambda skill: 0))
    assert _play_compiled(agent, per_episode=True, ticks=300) == judged
    assert len(calls) > 300


@pytest.mark.parametrize("env", ["task1", "task2", "task3", "1dlhb"])
def test_the_compiled_engine_plays_every_task_as_minigrid(env: str) -> None:
    """The bundled KIX-R on the other tasks (Task 3: the goal that moves once) and
    the transfer maze, unseeded resets included (the training mode)."""
    agent = KixAgent.from_checkpoint(load_checkpoint(resolve_checkpoint("kix-r-task0")))
    for per_episode in (False, True):
        reference = _play(agent, batched=False, per_episode=per_episode, ticks=300, env=env)
        assert reference == _play_compiled(agent, per_episode=per_episode, ticks=300, env=env)
    if env == "1dlhb":  # short episodes: the resets are played too
        ended = [row for row in reference if len(row) == 5 and isinstance(row[2], bool)]
        assert len([row for row in ended if not isinstance(row[1], str)]) >= 5


def test_a_compiled_runner_refuses_to_be_stepped_from_outside() -> None:
    agent = KixAgent.from_checkpoint(load_checkpoint(resolve_checkpoint("kix-r-task0")))
    runner = agent.runner(make_task_envs(agent.config.env, 2, False), 0, compiled=True)
    with pytest.raises(RuntimeError, match="tick"):
        next(runner.steps())


def test_kix_engine_minigrid_turns_the_engine_off(monkeypatch) -> None:
    agent = KixAgent.from_checkpoint(load_checkpoint(resolve_checkpoint("kix-r-task0")))
    assert agent.compiled_engine_applies()
    monkeypatch.setenv("KIX_ENGINE", "minigrid")
    assert not agent.compiled_engine_applies()


def test_evaluation_gives_the_same_episodes_on_either_engine(monkeypatch) -> None:
    """``kix eval``'s path end to end, per-skill figures and recommendations too."""
    from kix_cli.evaluate import evaluate_checkpoint

    args = dict(env="1dlhb", episodes=6, seed=30, envs=3, workers=1)
    compiled = evaluate_checkpoint(resolve_checkpoint("kix-r-task0"), **args)
    monkeypatch.setenv("KIX_ENGINE", "minigrid")
    reference = evaluate_checkpoint(resolve_checkpoint("kix-r-task0"), **args)
    assert compiled.summary() == reference.summary()
    assert compiled.lengths == reference.lengths and compiled.returns == reference.returns


def test_training_gives_the_same_run_on_either_engine(tmp_path, monkeypatch) -> None:
    """``kix train`` of the learned preset with fine-tuned skills, the feasibility
    head and its judged fail-fast over a curriculum phase (1Dlhb, then Task 0), the
    type graphs with the same-colour relation: every tensor, optimiser state, counter
    and metric the same on the compiled engine as on minigrid's step."""
    from tests.test_update_threads import TINY, _assert_same_run

    args = ["train", "--agent", "kix-r", "--env", "full", "--preset", "learned"]
    args += ["--skills-from", "bundled", "--finetune-skills", "--seed", "5", "--frames", "3000"]
    args += ["--set", 'curriculum=["1dlhb:1500"]', "--set", "feasibility_head=true"]
    args += ["--set", "feasibility_fail_fast=0.1", "--set", "colour_relation=true"]
    args += [*TINY, "--save-every", "600"]
    from kix_cli.envs.compiled_step import CompiledGrids
    from tests.conftest import train_on_each_engine

    runs, builds = train_on_each_engine(tmp_path, monkeypatch, args, CompiledGrids)
    # One engine per curriculum phase on the compiled run, none on minigrid's.
    assert builds == [[2, 2], [2, 2]]
    _assert_same_run(*runs)


def test_an_evaluation_runner_stops_environments_whose_seeds_ran_out() -> None:
    """With ``stop_after_seeds`` an environment plays no unseeded episode once the
    seeds are gone: the frames are the seeded episodes' own, and those episodes are
    the ones a runner that keeps every environment playing gives."""
    agent = KixAgent.from_checkpoint(
        load_checkpoint(resolve_checkpoint("kix-r-1dlhb"), map_optimizers=False)
    )

    def play(stop: bool) -> tuple[dict, int, object]:
        envs = make_task_envs(agent.config.env, 3, False)
        runner = agent.runner(
            envs, 5, episode_seeds=iter(range(900, 905)), stop_after_seeds=stop, compiled=True
        )
        episodes: dict = {}
        frames = 0
        while len(episodes) < 5:
            result = runner.tick()
            frames += result.frames
            for e in result.episodes:
                if e.seed is not None:
                    episodes[e.seed] = (e.success, e.length, e.env_return, e.interactions)
        return episodes, frames, runner

    stopping, frames, runner = play(stop=True)
    playing, more_frames, _ = play(stop=False)
    assert stopping == playing and sorted(stopping) == list(range(900, 905))
    assert frames == sum(length for _, length, _, _ in stopping.values()) < more_frames
    assert runner.stopped == [True, True, True]
    after = runner.tick()
    assert after.frames == 0 and not after.episodes and not after.transitions
    with pytest.raises(ValueError, match="needs episode_seeds"):
        agent.runner(make_task_envs(agent.config.env, 1, False), 5, stop_after_seeds=True)
