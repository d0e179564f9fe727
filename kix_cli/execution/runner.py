"""Run KIX agents in many environments at once: recognise, recommend, execute.

:class:`KixRunner` steps N environments in lockstep. An environment is either
*deciding* (the meta level must recommend) or *executing* an :class:`Attempt`: the
recommended interaction carried out by skill policies. Every tick:

1. deciding environments build G_I and G_K (the fast path and a graph cache) and
   get one recommendation each from one batched forward pass of the meta-policy;
2. every executing environment takes one low-level action; environments running
   the same skill share one forward pass of that skill's CNN.

An attempt is a list of phases: in KIX-R ``reach`` then the interaction (reach is
skipped when the target is already in front or is carried), in KIX-A the interaction
alone with the larger budget. A phase ends when its skill's success predicate holds,
its failure test fires (target gone, budget spent) or the episode ends; a failed
phase ends the attempt. The status then goes back to the meta level as its reward:
``interaction_reward`` for a successful interaction (by default only the first time
that object and interaction succeed in an episode, so picking a key up and dropping
it again cannot farm reward; ``reward_repeats=True`` is the paper's rule) plus
``1 + r`` when the environment's goal is reached, r being the environment's return,
minus ``interaction_cost`` for every recommendation (0 in the paper; a small cost
stops the meta level from looping through free pickup-and-drop cycles), and minus
``failure_cost`` for every interaction that fails (0 in the paper).

Exploration: when no visible object has an applicable interaction, the environment
takes one uniformly random action among turn left, turn right and forward, and
decides again on the next tick. These steps count as frames but are not meta
decisions. A meta-policy with the explore option (see
:mod:`kix_cli.interaction.recommender`) can also choose that step while objects are
visible; that choice is a meta decision of one step, rewarded only by the goal (and
charged ``interaction_cost``).

Directed exploration (``explore_mode`` ``frontier``, ``revisit``, ``directed``,
beyond the paper; :mod:`kix_cli.execution.exploration` has one class per mode):
instead of one random step, exploring walks a path planned on the agent's own
dead-reckoned map (:class:`~kix_cli.knowledge.egomap.EgoMap`, built from its
observations and moves only). An interruptible walk ends when an object it had not
seen comes into view; every walk ends when its plan is done or the episode ends.
Chosen by the meta level a walk is one decision; with no walk to take the runner
takes the random step.

Failing fast (``fail_fast=True``, beyond the paper): an interaction whose declared
preconditions visibly fail when it is recommended (``open`` on a locked door,
``open-with-key`` without the door's key, ``pickup`` with full hands), or whose
target has no free cell beside it that the agent's own map knows a way to (a door
behind its blocking ball), is not executed: the agent spends one no-op step and the
meta level gets the failure at once, instead of after the reach and the skill's
whole budget; with ``feasibility_fail_fast``, so is one the learned feasibility head
rates hopeless. :mod:`~kix_cli.execution.fail_fast` gives the verdicts, the runner
carries them out. ``mask_unreachable=True`` goes further and does not offer such
targets at all (an affordance read off the agent's own map).

Decision history (the meta-policy's ``history_features``, beyond the paper): the
runner counts, per object identity it has seen, how often each interaction failed and
succeeded in this episode, and appends those counts to the object's node in G_K
(:func:`~kix_cli.knowledge.graphs.with_history`) before the meta level scores it.
With the meta-policy's ``colour_relation``, G_K also gets the ``same-colour`` edges
between objects of one colour (:func:`~kix_cli.knowledge.graphs.with_colour_relation`),
after the remembered objects join it and before the history.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterator, Sequence
from dataclasses import dataclass, field
from types import GeneratorType
from typing import Any, TypeVar

import numpy as np
import torch
from kix_registry import InteractionState, Skill
from kix_registry.policy import encode_observations

from kix_cli.execution.exploration import Exploration, explorer, random_step, recall
from kix_cli.execution.fail_fast import FailFast
from kix_cli.execution.inference import acting_logits, log_softmax, policy_forward
from kix_cli.execution.reachability import reachable_mask
from kix_cli.interaction.draws import (
    ExponentialStream,
    exponential,
    exponential_rows,
    generator_of,
)
from kix_cli.interaction.recommender import EXPLORE, Decision, Recommender
from kix_cli.knowledge.egomap import EgoMap
from kix_cli.knowledge.fast_graphs import GraphCache, fast_with_history_table
from kix_cli.knowledge.graphs import with_colour_relation
from kix_cli.knowledge.memory import ObjectMemory, with_memory

_NOOP = 6  # MiniGrid's "done": changes nothing, costs one step

#: What ``env.step`` returns: observation, reward, terminated, truncated, info.
StepOutcome = tuple[dict[str, Any], float, bool, bool, dict[str, Any]]
_T = TypeVar("_T")
#: A generator that yields ``(environment index, action)`` before each low-level step,
#: is sent that step's :data:`StepOutcome` and returns ``T`` (see :meth:`KixRunner.steps`).
Steps = Generator[tuple[int, int], StepOutcome, _T]


#: What carries on after a plain step: ``then(i, action, outcome, result)``.
After = Callable[[int, int, StepOutcome, "TickResult"], None]
#: Jobs that are one step each and a plain method after it, ``(i, action, then)``:
#: the skills' and the walks' steps, the busiest kinds of job, yielded a group at a
#: time without a generator each to make and resume.
PlainSteps = list[tuple[int, int, After]]


@dataclass
class Segment:
    """One skill phase's low-level experience (for the skill's PPO)."""

    skill: str
    record: bool = False  # keep the low-level experience (the skill is learning)
    env: int = -1  # index of the environment it ran in
    obs: list[np.ndarray] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    logprobs: list[float] = field(default_factory=list)
    values: list[float] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    success: bool = False


@dataclass
class Attempt:
    """A recommended interaction being executed."""

    decision: Decision
    target: Any  # the MiniGrid WorldObj (its object id in a compiled runner)
    phases: list[str]  # skill names in order
    phase: int = 0
    steps: int = 0  # steps of the current phase
    total_steps: int = 0
    before: InteractionState | None = None
    # A compiled runner's snapshot row of the phase's start, in place of ``before``
    before_row: np.ndarray | None = None
    segment: Segment = field(default_factory=lambda: Segment(""))


@dataclass
class MetaTransition:
    """One completed recommendation and what it earned at the meta level."""

    decision: Decision
    reward: float
    done: bool  # the episode ended during the attempt
    success: bool
    interaction: str
    steps: int
    # Failed on the feasibility head's word, not by trying: no outcome to learn from.
    judged: bool = False


@dataclass
class EpisodeRecord:
    """Statistics of one finished episode."""

    env_return: float
    success: bool
    length: int
    meta_return: float
    interactions: int
    seed: int | None = None  # the reset seed (None: the env continued its own stream)
    env: int = -1  # index of the environment that played it


@dataclass
class TickResult:
    """What one tick produced: finished transitions, segments and episodes."""

    transitions: list[tuple[int, MetaTransition]] = field(default_factory=list)
    segments: list[Segment] = field(default_factory=list)
    episodes: list[EpisodeRecord] = field(default_factory=list)
    frames: int = 0


def reference_graphs(obs: dict[str, Any]) -> tuple[Any, Any]:
    """Φ and Ψ by the reference implementation (``kix_cli.knowledge.graphs``)."""
    from kix_cli.knowledge.graphs import phi, psi

    graph = phi(obs)
    return graph, psi(graph)


_TORCH_DTYPES = {np.dtype(np.float32): torch.float32, np.dtype(np.float64): torch.float64}


def _exponential(
    n: int, like: np.ndarray, generator: torch.Generator | ExponentialStream
) -> np.ndarray:
    """``n`` Exp(1) draws in ``like``'s dtype (``torch.multinomial`` draws in the
    probabilities' dtype, and the stream depends on it): a stream's own float32
    blocks, any other dtype from its generator."""
    if like.dtype == np.float32:
        return exponential(n, generator)
    dtype = _TORCH_DTYPES.get(like.dtype) or torch.from_numpy(like).dtype
    source = generator_of(generator)
    return torch.empty(n, dtype=dtype).exponential_(1, generator=source).numpy()


class KixRunner:
    """N environments driven by a recommender and a set of skill policies."""

    def __init__(
        self,
        envs: Sequence[Any],
        recommender: Recommender,
        skills: dict[str, Skill],
        policies: dict[str, torch.nn.Module],
        variant: str,
        seed: int,
        interaction_reward: float = 0.1,
        reward_repeats: bool = False,
        interaction_cost: float = 0.0,
        failure_cost: float = 0.0,
        record_segments: Callable[[str], bool] = lambda name: False,
        greedy: bool = False,
        episode_seeds: Iterator[int] | None = None,
        stop_after_seeds: bool = False,
        graphs: Callable[[dict[str, Any]], tuple[Any, Any]] | None = None,
        explore_mode: str = "step",
        fail_fast: bool = False,
        mask_unreachable: bool = False,
        fail_fast_preconditions: bool = True,
        feasibility_fail_fast: float = 0.0,
        object_memory: bool = False,
        engine: Callable[[list[Any]], Any] | None = None,
        decision_values: bool = True,
    ) -> None:
        if variant not in ("kix-a", "kix-r"):
            raise ValueError(f"unknown KIX variant {variant!r}")
        self.explorer = explorer(explore_mode)  # a ValueError for an unknown mode
        if variant == "kix-r" and "reach" not in policies:
            raise ValueError("kix-r needs a 'reach' skill")
        self.envs = list(envs)
        self.recommender = recommender
        self.skills = skills
        self.policies = policies
        # Acting runs the paper's CNN in numpy (small batches; see execution.inference).
        self._forwards = {name: policy_forward(module) for name, module in policies.items()}
        self._logits = {name: acting_logits(f) for name, f in self._forwards.items()}
        self.variant = variant
        self.interactions = recommender.policy.config.interactions
        self.interaction_reward = interaction_reward
        self.reward_repeats = reward_repeats
        self.interaction_cost = interaction_cost
        self.failure_cost = failure_cost
        self.record_segments = record_segments
        self.greedy = greedy
        # Each decision's state value, for the meta level's PPO (an evaluation: off).
        self.decision_values = decision_values
        self.explore_mode = explore_mode
        self.failing = FailFast(fail_fast, fail_fast_preconditions, feasibility_fail_fast)
        self.object_memory = object_memory
        self.mask_unreachable = mask_unreachable
        self.generator = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        # With episode seeds every environment samples from its own generators,
        # reseeded from the episode's seed, so an episode plays the same however
        # many environments run beside it (parallel evaluation equals serial).
        self.per_episode = episode_seeds is not None
        # (float32 Exp(1) draws made a block ahead: the same numbers, fewer calls)
        self.generators = [ExponentialStream() for _ in envs]
        self.rngs = [np.random.default_rng(0) for _ in envs]
        # Φ and Ψ: the memoised fast build by default; reference_graphs for checks.
        self.graphs = graphs or GraphCache()
        n = len(self.envs)
        # Evaluation passes episode_seeds so every episode has its own seed; training
        # seeds each environment once and lets it continue its own stream.
        self.episode_seeds = episode_seeds
        # With stop_after_seeds an environment whose episode seeds have run out plays
        # no further episode: it is never ticked again. An evaluation otherwise kept
        # every environment playing unseeded episodes, thrown away, until its last
        # seeded one ended (a 3,600-step failure, say).
        if stop_after_seeds and episode_seeds is None:
            raise ValueError("stop_after_seeds needs episode_seeds")
        self.stop_after_seeds = stop_after_seeds
        self.stopped = [False] * len(self.envs)
        self.seed_of: list[int | None] = []
        for i in range(len(self.envs)):
            self.seed_of.append(self._next_seed(None))
            if self.seed_of[i] is None:
                self.stopped[i] = stop_after_seeds
                self.seed_of[i] = seed + i  # as before: seeded by its place
        self.obs: list[dict[str, Any]] = [
            env.reset(seed=s)[0] for env, s in zip(self.envs, self.seed_of)
        ]
        for i, s in enumerate(self.seed_of):
            self._reseed(i, s)
        # The agent's own maps (every explore mode but step, fail-fast, the
        # reachability mask): a radius of the grid's
        # larger side holds any pose it can reach from where it starts.
        self.maps: list[EgoMap | None] = [None] * n
        if explore_mode != "step" or fail_fast or mask_unreachable or object_memory:
            for i, env in enumerate(self.envs):
                base = env.unwrapped
                self.maps[i] = EgoMap(max(base.width, base.height))
                self.maps[i].reset(self.obs[i]["image"])
        # Where each object was last seen, on the agent's own map (object memory).
        self.memories: list[ObjectMemory | None] = [
            ObjectMemory() if object_memory else None for _ in range(n)
        ]
        for i in range(n):
            self._remember(i)
        self.explorations: list[Exploration | None] = [None] * n
        self.attempts: list[Attempt | None] = [None] * n
        # A compiled engine (``engine(envs)`` after the resets: a CompiledGrids that
        # observes only what it is asked to): the environments' state as arrays, every
        # step of a tick in one call (tick_batched), the observations and the skills'
        # snapshots from the same arrays; minigrid only resets. Attempts' targets are
        # then object ids, not minigrid objects.
        self._grids: Any = engine(self.envs) if engine is not None else None
        # A compiled runner judges each step from the snapshot rows: per executing
        # environment, its row and (with the skill's compiled test, kind > 0) whether
        # the skill succeeded and whether the target is gone.
        self._after: dict[int, tuple[np.ndarray, bool, bool]] = {}
        self._judge_kinds: dict[str, int] = {}
        if self._grids is not None:
            self._judge_kinds = {name: self._grids.judge_kind(s) for name, s in skills.items()}
            columns = self._grids.SNAPSHOT_COLUMNS
            self._row_cell = [columns["cell_x"], columns["cell_y"]]
            self._row_target_x = columns["target_x"]
            self._row_in_front = columns["target_in_front"]
            self._row_carried = columns["target_carried"]
        self._episode_return = np.zeros(n)
        self._meta_return = np.zeros(n)
        self._length = np.zeros(n, dtype=np.int64)
        self._interactions = np.zeros(n, dtype=np.int64)
        self._succeeded: list[set[tuple[int, str]]] = [set() for _ in range(n)]
        # The decision history the meta-policy reads (with history_features): per
        # environment, object identity -> (failures, successes) x interaction counts.
        self.history_features = recommender.policy.config.history_features
        self.colour_relation = recommender.policy.config.colour_relation
        # Each episode's decision history: (identities, 2, P) counts of failures and
        # successes by identity (row 0: the agent), so a graph's lookup is one indexing.
        self._history = [self._no_history() for _ in range(n)]
        # Per-skill counters over the whole run: attempts and successes.
        self.skill_attempts: dict[str, int] = {name: 0 for name in policies}
        self.skill_successes: dict[str, int] = {name: 0 for name in policies}
        # Failed attempts and the low-level steps they spent, per interaction; how
        # often failing fast cut an attempt short; steps spent exploring.
        self.failed_attempts: dict[str, int] = {}
        self.failed_steps: dict[str, int] = {}
        self.fast_failures = 0
        self.explore_steps = 0

    # ------------------------------------------------------------------ ticks
    def tick(self) -> TickResult:
        """One recommendation round for deciding environments, one step for the rest."""
        if self._grids is not None:
            return self.tick_batched(self._compiled_steps)
        ticking = self.steps()
        try:
            i, action = next(ticking)
            while True:
                i, action = ticking.send(self.envs[i].step(action))
        except StopIteration as done:
            return done.value

    def steps(self) -> Generator[tuple[int, int], StepOutcome, TickResult]:
        """:meth:`tick` with the stepping left to the caller, who can then act in an
        environment it steps itself (``kix_cli.api``'s ``Agent.act``).

        The generator yields ``(i, action)`` where the tick would call
        ``envs[i].step(action)``, expects what that step returned back through
        ``send()`` and returns the :class:`TickResult` (``StopIteration.value``).
        Each environment takes at most one step per tick, none when an interaction
        has just been recommended (its skill acts from the next tick). Driven by
        ``envs[i].step`` it is exactly :meth:`tick`."""
        if self._grids is not None:
            raise RuntimeError("a compiled runner steps its environments itself: call tick()")
        result = TickResult()
        for job in self._jobs(result):
            if type(job) is list:
                for i, action, then in job:
                    outcome = yield i, action
                    then(i, action, outcome, result)
            else:
                yield from job
        return result

    def tick_batched(
        self, step_all: Callable[[list[tuple[int, int]]], Sequence[StepOutcome]]
    ) -> TickResult:
        """:meth:`tick` with the tick's steps taken together: every environment's
        work up to its step first, then ``step_all([(i, action), ...])`` (the
        outcomes in the same order), then each one's work after its step, in the
        order :meth:`tick` does it. The same result as :meth:`tick` when
        ``step_all`` steps each ``envs[i]``: every random draw of a tick (decisions,
        skill actions, random and judged steps) comes before any of its steps, and
        what comes after a step touches only its own environment, the counters and
        the result, in the same order (``tests/test_runner_batched.py``). A compiled
        engine can take all of a tick's steps in one call here."""
        result = TickResult()
        pending: list[tuple[Steps[None] | After, int, int]] = []
        for job in self._jobs(result):
            if type(job) is list:  # plain steps: their method after each step
                pending.extend([(then, i, action) for i, action, then in job])
                continue
            try:
                i, action = next(job)
            except StopIteration:
                continue  # decided on an interaction: its skill acts from the next tick
            pending.append((job, i, action))
        outcomes = step_all([(i, action) for _, i, action in pending])
        if len(outcomes) != len(pending):
            raise ValueError(f"{len(pending)} steps taken, {len(outcomes)} outcomes given")
        for (job, i, action), outcome in zip(pending, outcomes):
            if type(job) is not GeneratorType:
                job(i, action, outcome, result)  # a plain step's method
                continue
            try:
                job.send(outcome)
            except StopIteration:
                continue
            raise RuntimeError(f"environment {i} asked for a second step in one tick")
        return result

    def _compiled_steps(self, pairs: list[tuple[int, int]]) -> list[StepOutcome]:
        """A tick's steps in one compiled call, with the stepped environments'
        observations, and the snapshots that executing ones' skills judge, each in one
        call too (kept for :meth:`_executed`)."""
        grids = self._grids
        assert grids is not None
        if not pairs:  # every environment just decided on an interaction
            return []
        indices = [i for i, _ in pairs]
        actions = np.full(len(self.envs), -1, dtype=np.int64)
        actions[indices] = [action for _, action in pairs]
        stepped = grids.step(actions)
        observations = grids.observation_dicts_of(indices)
        executing = [i for i in indices if self.attempts[i] is not None]
        if executing:
            attempts = [self.attempts[i] for i in executing]
            before = np.stack([a.before_row for a in attempts])
            rows = grids.snapshots(
                executing, [a.target for a in attempts], before[:, self._row_cell]
            )
            kinds = [self._judge_kinds[a.phases[a.phase]] for a in attempts]
            succeeded, gone = grids.judge(kinds, before, rows)
            self._after = dict(
                zip(executing, zip(rows, succeeded.tolist(), gone.tolist(), strict=True))
            )
        # Python floats and bools read once per tick (tolist), not per environment.
        rewards = stepped.reward[indices].tolist()
        terminated = stepped.terminated[indices].tolist()
        truncated = stepped.truncated[indices].tolist()
        return [
            (obs, reward, done, cut, {})
            for obs, reward, done, cut in zip(observations, rewards, terminated, truncated)
        ]

    def _state(self, i: int, target: Any) -> InteractionState | np.ndarray:
        """The interaction snapshot of ``target`` in environment ``i`` now: an
        InteractionState, or a compiled runner's snapshot row."""
        if self._grids is None:
            return InteractionState.from_env(self.envs[i], target)
        return self._grids.snapshots([i], [target])[0]

    def _jobs(self, result: TickResult) -> Generator[Steps[None] | PlainSteps, None, None]:
        """Each environment's share of one tick, in order, as a generator that
        yields its one step (or none), or among :data:`PlainSteps`. A job is
        finished before the next is taken when :meth:`steps` drives them;
        :meth:`tick_batched` takes each to its step first."""
        stopped = self.stopped
        walking = [i for i, e in enumerate(self.explorations) if e is not None and not stopped[i]]
        if walking:
            walked = self._walked
            yield [(i, self.explorations[i].next_action(), walked) for i in walking]
        busy = set(walking)
        deciding = [
            i for i, a in enumerate(self.attempts) if a is None and i not in busy and not stopped[i]
        ]
        if deciding:
            graphs = [self.graphs(self.obs[i]) for i in deciding]
            if self.object_memory:
                graphs = [
                    with_memory(g, t, self.memories[i], self.maps[i])
                    for i, (g, t) in zip(deciding, graphs)
                ]
            if self.colour_relation:
                graphs = [(g, with_colour_relation(t, g.colors)) for g, t in graphs]
            if self.history_features:
                graphs = [
                    (g, fast_with_history_table(t, g.ids, self._history[i]))
                    for i, (g, t) in zip(deciding, graphs)
                ]
            generator = (
                [self.generators[i] for i in deciding] if self.per_episode else self.generator
            )
            allowed = (
                [self._approachable(i, g) for i, (g, _) in zip(deciding, graphs)]
                if self.mask_unreachable
                else None
            )
            decisions = self.recommender.recommend(
                graphs, generator, greedy=self.greedy, allowed=allowed, values=self.decision_values
            )
            for i, (instance, _), decision in zip(deciding, graphs, decisions):
                yield self._decide(i, instance, decision, result)
        just_decided = set(deciding)
        executing = [
            i
            for i, a in enumerate(self.attempts)
            if a is not None and i not in just_decided and not stopped[i]
        ]
        by_skill: dict[str, list[int]] = {}
        for i in executing:
            attempt = self.attempts[i]
            by_skill.setdefault(attempt.phases[attempt.phase], []).append(i)
        # Every group's forward pass first (a group's steps change only its own
        # environments), then all its actions from one draw of noise for the tick.
        groups = []
        for name, indices in by_skill.items():
            obs4 = self._skill_obs_batch(indices)
            recording = [self.attempts[i].segment.record for i in indices]
            if any(recording):
                logits_np, values = self._forwards[name](obs4)
            else:  # an evaluation records none: no critic to run, no log-softmax to take
                logits_np, values = self._logits[name](obs4), None
            groups.append((indices, obs4, logits_np, values, recording))
        sampled = self._skill_actions([g[0] for g in groups], [g[2] for g in groups])
        for (indices, obs4, logits_np, values, recording), actions in zip(groups, sampled):
            if values is not None:
                logprobs = log_softmax(logits_np)[np.arange(len(indices)), actions]
                for row, i in enumerate(indices):
                    if recording[row]:
                        segment = self.attempts[i].segment
                        segment.obs.append(obs4[row])
                        segment.actions.append(int(actions[row]))
                        segment.logprobs.append(float(logprobs[row]))
                        segment.values.append(float(values[row]))
            executed = self._executed
            yield [(i, action, executed) for i, action in zip(indices, actions.tolist())]

    def _decide(
        self, i: int, instance: Any, decision: Decision | None, result: TickResult
    ) -> Steps[None]:
        """Carry out a deciding environment's recommendation: explore, walk, fail
        fast (each one step this tick), or start the interaction (no step)."""
        if decision is None:
            if not (yield from self._begin_exploration(i, None, result)):
                yield from self._step(i, self._explore_action(i), result)
        elif self.interactions[decision.interaction] == EXPLORE:
            if decision.target_node != 0:  # a remembered object: go and look
                yield from self._recall(i, instance, decision, result)
            elif not (yield from self._begin_exploration(i, decision, result)):
                yield from self._explore(i, decision, result)
        elif self.failing.cannot_succeed(self.recommender, self.maps[i], instance, decision):
            yield from self._fail_fast(i, decision, result)
        elif self.failing.judged_hopeless(decision, self.rngs[i] if self.per_episode else self.rng):
            yield from self._fail_fast(i, decision, result, judged=True)
        else:
            self._start(i, decision)

    def _skill_actions(
        self, groups: Sequence[Sequence[int]], logits: Sequence[np.ndarray]
    ) -> list[np.ndarray]:
        """Each skill group's actions: the logits' argmax when greedy, else exactly
        ``torch.multinomial(softmax(logits), 1)``'s draws, group after group from the
        tick's generator (or row by row from each episode's), made as
        :func:`~kix_cli.interaction.recommender.exponential_noise` makes a decision's:
        ``argmax(p / q)`` with ``q`` one ``Exp(1)`` draw for the whole tick."""
        if self.greedy:
            return [np.argmax(group, axis=-1) for group in logits]
        probs = [torch.from_numpy(group).softmax(-1).numpy() for group in logits]
        if self.per_episode:
            noise = [
                exponential_rows(p.shape[1], [self.generators[i] for i in indices])
                if p.dtype == np.float32
                else np.stack([_exponential(p.shape[1], p, self.generators[i]) for i in indices])
                for indices, p in zip(groups, probs)
            ]
        elif len({p.dtype for p in probs}) == 1:
            flat = _exponential(sum(p.size for p in probs), probs[0], self.generator)
            ends = np.cumsum([p.size for p in probs])[:-1]
            noise = [q.reshape(p.shape) for q, p in zip(np.split(flat, ends), probs)]
        else:  # a plugin's float64 policy beside float32 ones: one draw per group
            noise = [_exponential(p.size, p, self.generator).reshape(p.shape) for p in probs]
        return [np.argmax(p / q, axis=1) for p, q in zip(probs, noise)]

    def _explore_action(self, i: int) -> int:
        return random_step(self.rngs[i] if self.per_episode else self.rng)

    def _explore(self, i: int, decision: Decision, result: TickResult) -> Steps[None]:
        """The explore option: one exploration step, then straight back to the meta
        level with the goal reward (if the step ended the episode) as its reward."""
        action = self._explore_action(i)
        reward, terminated, truncated, _ = yield from self._advance(i, action, result)
        goal = bool(terminated and reward > 0)
        meta_reward = -self.interaction_cost + (1.0 + float(reward) if goal else 0.0)
        self._meta_return[i] += meta_reward
        ended = bool(terminated or truncated)
        transition = MetaTransition(decision, meta_reward, ended, False, EXPLORE, 1)
        self._conclude(i, transition, result)
        if ended:
            self._end_episode(i, goal, result)

    def in_progress(self, i: int) -> Decision | None:
        """The meta decision environment ``i`` is carrying out, if any (an
        interaction, or a frontier walk the meta level chose)."""
        attempt, walk = self.attempts[i], self.explorations[i]
        if attempt is not None:
            return attempt.decision
        return walk.decision if walk is not None else None

    # ------------------------------------------------------------- exploration
    def _begin_exploration(
        self, i: int, decision: Decision | None, result: TickResult
    ) -> Steps[bool]:
        """Start the explorer's walk and take its first step; False if there is none
        (random-step mode, or nothing left to explore)."""
        ego = self.maps[i]
        # Fail-fast and the reachability mask keep a map in step mode too; it still
        # explores by random steps.
        walk = self.explorer.plan(ego, self.obs[i]["image"]) if ego is not None else None
        if walk is None:
            return False
        self._walk(i, walk.actions, decision, walk.interruptible)
        yield from self._continue_exploration(i, result)
        return True

    def _remember(self, i: int) -> None:
        memory = self.memories[i]
        if memory is not None:
            memory.observe(self.maps[i], self.obs[i]["object_ids"])

    def _recall(self, i: int, instance: Any, decision: Decision, result: TickResult) -> Steps[None]:
        """Walk, over the agent's own map, to face a remembered object's last known
        cell: one meta decision (an exploration), not ended by what comes into view.
        With no known way there it fails at once, after one no-op step."""
        walk = recall(self.maps[i], instance, decision.target_node)
        if walk is None:
            yield from self._fail_fast(i, decision, result)
            return
        self._walk(i, walk.actions, decision, walk.interruptible)
        yield from self._continue_exploration(i, result)

    def _walk(
        self, i: int, actions: list[int], decision: Decision | None, interruptible: bool
    ) -> None:
        self.explorations[i] = Exploration.start(
            actions, decision, self.obs[i]["object_ids"], interruptible
        )

    def _continue_exploration(self, i: int, result: TickResult) -> Steps[None]:
        """The walk's next step, then :meth:`_walked` (a walk begun within a job;
        one under way is among :data:`PlainSteps`)."""
        action = self.explorations[i].next_action()
        outcome = yield (i, action)
        self._walked(i, action, outcome, result)

    def _walked(self, i: int, action: int, outcome: StepOutcome, result: TickResult) -> None:
        """A walk's step, once taken: end the walk when what it was for is done."""
        walk = self.explorations[i]
        reward, terminated, truncated, _ = self._stepped(i, action, outcome, result)
        self.explore_steps += 1
        ended = bool(terminated or truncated)
        goal = bool(terminated and reward > 0)
        if not (walk.stepped(self.obs[i]["object_ids"]) or ended):
            return
        self.explorations[i] = None
        if walk.decision is not None:
            meta_reward = -self.interaction_cost + (1.0 + float(reward) if goal else 0.0)
            self._meta_return[i] += meta_reward
            self._conclude(
                i,
                MetaTransition(walk.decision, meta_reward, ended, False, EXPLORE, walk.steps),
                result,
            )
        if ended:
            self._end_episode(i, goal, result)

    def _approachable(self, i: int, instance: Any) -> np.ndarray:
        """(K,) bool over the recommender's candidates: which are within reach."""
        return reachable_mask(self.maps[i], instance, self.recommender.candidates(instance))

    def _fail_fast(
        self, i: int, decision: Decision, result: TickResult, judged: bool = False
    ) -> Steps[None]:
        """An interaction that visibly cannot succeed (or, ``judged``, that the
        feasibility head rates hopeless): one no-op step, failed."""
        interaction = self.interactions[decision.interaction]
        reward, terminated, truncated, _ = yield from self._advance(i, _NOOP, result)
        ended = bool(terminated or truncated)
        meta_reward = -self.interaction_cost - self.failure_cost
        self._meta_return[i] += meta_reward
        self._interactions[i] += 1
        self.fast_failures += 1
        self._count_failure(interaction, 1)
        self._conclude(
            i,
            MetaTransition(decision, meta_reward, ended, False, interaction, 1, judged=judged),
            result,
        )
        if ended:
            self._end_episode(i, False, result)

    def _conclude(self, i: int, transition: MetaTransition, result: TickResult) -> None:
        """Hand a finished recommendation to the meta level, and remember it in the
        episode's decision history."""
        result.transitions.append((i, transition))
        if self.history_features:
            decision = transition.decision
            counts = self._history[i]
            if decision.target_id >= len(counts):  # a new identity past the table's end
                grown = np.zeros((2 * decision.target_id + 1, *counts.shape[1:]), np.float32)
                grown[: len(counts)] = counts
                counts = self._history[i] = grown
            counts[decision.target_id, int(transition.success), decision.interaction] += 1

    def _no_history(self) -> np.ndarray:
        """An episode's table of history counts before its first decision ends."""
        return np.zeros((16, 2, len(self.interactions)), dtype=np.float32)

    def _count_failure(self, interaction: str, steps: int) -> None:
        self.failed_attempts[interaction] = self.failed_attempts.get(interaction, 0) + 1
        self.failed_steps[interaction] = self.failed_steps.get(interaction, 0) + steps

    def _skill_obs_batch(self, indices: list[int]) -> np.ndarray:
        """(B, 4, 7, 7) each environment's skill input: its view and its target
        (:func:`~kix_registry.policy.encode_observation`), stacked."""
        return encode_observations(
            [self.obs[i]["image"] for i in indices],
            [self.obs[i]["object_ids"] for i in indices],
            [self.attempts[i].decision.target_id for i in indices],
        )

    def _start(self, i: int, decision: Decision) -> None:
        if self._grids is None:
            target = self.envs[i].object_of(decision.target_id)
        else:
            target = self._grids.object_id(i, decision.target_id)
        interaction = self.interactions[decision.interaction]
        phases = [interaction]
        state = None
        if self.variant == "kix-r":
            state = self._state(i, target)
            if isinstance(state, InteractionState):
                reached = state.target_in_front or state.target_carried
            else:
                reached = state[self._row_in_front] == 1 or state[self._row_carried] == 1
            if not reached:
                phases.insert(0, "reach")
        attempt = Attempt(decision=decision, target=target, phases=phases)
        self.attempts[i] = attempt
        self._begin_phase(i, state)

    def _begin_phase(self, i: int, now: InteractionState | np.ndarray | None = None) -> None:
        """Start the attempt's current phase; ``now``: the target's snapshot taken
        at this very moment (no step since), which is what the phase starts from."""
        attempt = self.attempts[i]
        name = attempt.phases[attempt.phase]
        state = now if now is not None else self._state(i, attempt.target)
        if isinstance(state, InteractionState):
            attempt.before = state
        else:
            attempt.before_row = state
        attempt.steps = 0
        attempt.segment = Segment(name, record=self.record_segments(name), env=i)
        self.skill_attempts[name] += 1

    # ---------------------------------------------------------------- stepping
    def _advance(
        self, i: int, action: int, result: TickResult
    ) -> Steps[tuple[float, bool, bool, dict[str, Any]]]:
        """One low-level step (``envs[i].step(action)``, taken by whoever drives
        :meth:`steps`) and its bookkeeping; the caller ends the episode."""
        outcome = yield (i, action)
        return self._stepped(i, action, outcome, result)

    def _stepped(
        self, i: int, action: int, outcome: StepOutcome, result: TickResult
    ) -> tuple[float, bool, bool, dict[str, Any]]:
        """:meth:`_advance`'s bookkeeping once its step is taken. ``obs[i]`` is still
        the observation the step started from: each environment has one job a tick,
        and only its own job changes it."""
        obs, reward, terminated, truncated, info = outcome
        if self.maps[i] is not None:
            self.maps[i].step(self.obs[i]["image"], action, obs["image"])
        self.obs[i] = obs
        self._remember(i)
        self._episode_return[i] += reward
        self._length[i] += 1
        result.frames += 1
        return reward, terminated, truncated, info

    def _step(
        self, i: int, action: int, result: TickResult
    ) -> Steps[tuple[float, bool, bool, dict[str, Any]]]:
        """One step; outside an attempt an episode that ends here is closed at once."""
        reward, terminated, truncated, info = yield from self._advance(i, action, result)
        if (terminated or truncated) and self.attempts[i] is None:
            self._end_episode(i, bool(terminated and reward > 0), result)
        return reward, terminated, truncated, info

    def _judged_by_skill(
        self,
        skill: Skill,
        attempt: Attempt,
        before: InteractionState,
        after: InteractionState,
        ended: bool,
    ) -> tuple[bool, bool]:
        """(succeeded, failed) of a step by the skill's own methods."""
        succeeded = skill.succeeded(before, after, attempt.target)
        name = attempt.phases[attempt.phase]
        failed = not succeeded and (
            ended or skill.failed(before, after, attempt.target, attempt.steps, self._budget(name))
        )
        return succeeded, failed

    def _executed(self, i: int, action: int, outcome: StepOutcome, result: TickResult) -> None:
        """An executing skill's step, once taken (:data:`PlainSteps`): judge it, and
        end the phase, the attempt or the episode."""
        attempt = self.attempts[i]
        name = attempt.phases[attempt.phase]
        skill = self.skills[name]
        # (:meth:`_step` closes an episode that ends outside an attempt: this is in one)
        reward, terminated, truncated, _ = self._stepped(i, action, outcome, result)
        attempt.steps += 1
        attempt.total_steps += 1
        ended = terminated or truncated
        if self._grids is None:
            after = InteractionState.from_env(self.envs[i], attempt.target, previous=attempt.before)
            succeeded, failed = self._judged_by_skill(skill, attempt, attempt.before, after, ended)
            # A snapshot depends on the previous one only through the target's last
            # known cell, once it has left the grid: with the target in the grid,
            # ``after`` is the fresh snapshot the next phase starts from.
            next_before = after if after.target_pos is not None else None
        else:
            row, succeeded, gone = self._after.pop(i)
            if self._judge_kinds[name]:  # Skill.failed's tests, on the compiled ones
                failed = not succeeded and (ended or gone or attempt.steps >= self._budget(name))
            else:  # the skill's own methods, on the rows as InteractionState objects
                before, after = self._grids.states_of(np.stack([attempt.before_row, row]))
                succeeded, failed = self._judged_by_skill(skill, attempt, before, after, ended)
            next_before = row if row[self._row_target_x] >= 0 else None
        segment = attempt.segment
        if segment.record:
            segment.rewards.append(1.0 if succeeded else 0.0)
        if not (succeeded or failed):
            return
        segment.success = succeeded
        result.segments.append(segment)
        if succeeded:
            self.skill_successes[name] += 1
        if succeeded and attempt.phase + 1 < len(attempt.phases) and not ended:
            attempt.phase += 1
            self._begin_phase(i, next_before)
            return
        # The attempt is over: hand its status to the meta level.
        interaction = attempt.phases[-1]
        success = succeeded and attempt.phase == len(attempt.phases) - 1
        meta_reward = -self.interaction_cost
        if not success:
            self._count_failure(interaction, attempt.total_steps)
            meta_reward -= self.failure_cost
        if success:
            key = (attempt.decision.target_id, interaction)
            if self.reward_repeats or key not in self._succeeded[i]:
                meta_reward += self.interaction_reward
            self._succeeded[i].add(key)
        goal = bool(terminated and reward > 0)
        if goal:
            meta_reward += 1.0 + float(reward)
        self._meta_return[i] += meta_reward
        self._interactions[i] += 1
        self._conclude(
            i,
            MetaTransition(
                attempt.decision, meta_reward, ended, success, interaction, attempt.total_steps
            ),
            result,
        )
        self.attempts[i] = None
        if ended:
            self._end_episode(i, goal, result)

    def _reseed(self, i: int, seed: int | None) -> None:
        if self.per_episode and seed is not None:
            self.generators[i].manual_seed(seed)
            self.rngs[i] = np.random.default_rng(seed)

    def _next_seed(self, default: int | None) -> int | None:
        if self.episode_seeds is None:
            return default
        return next(self.episode_seeds, default)

    def _budget(self, name: str) -> int:
        skill = self.skills[name]
        return skill.budget(self.variant) if name != "reach" else skill.step_budget

    def _end_episode(self, i: int, success: bool, result: TickResult) -> None:
        result.episodes.append(
            EpisodeRecord(
                env_return=float(self._episode_return[i]),
                success=success,
                length=int(self._length[i]),
                meta_return=float(self._meta_return[i]),
                interactions=int(self._interactions[i]),
                seed=self.seed_of[i],
                env=i,
            )
        )
        self._episode_return[i] = 0.0
        self._meta_return[i] = 0.0
        self._length[i] = 0
        self._interactions[i] = 0
        self._succeeded[i].clear()
        self._history[i] = self._no_history()
        self.seed_of[i] = self._next_seed(None)
        if self.seed_of[i] is None and self.stop_after_seeds:
            # Reset all the same, so every per-environment field stays a valid
            # episode's; it is just never ticked again.
            self.stopped[i] = True
        if self._grids is not None and self.seed_of[i] is None:
            # An unseeded reset goes on with minigrid's generator: give it the draws
            # the compiled steps made (Task 3's move of the goal) before it resets.
            state = self._grids.rng_state(i)
            if state is not None:
                self.envs[i].unwrapped.np_random.bit_generator.state = state
        self.obs[i], _ = self.envs[i].reset(seed=self.seed_of[i])
        if self._grids is not None:
            self._grids.load(i, self.envs[i])
        if self.maps[i] is not None:
            self.maps[i].reset(self.obs[i]["image"])
        if self.memories[i] is not None:
            self.memories[i].reset()
            self._remember(i)
        self._reseed(i, self.seed_of[i])
        self.attempts[i] = None
        self.explorations[i] = None
