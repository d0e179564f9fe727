"""Training configuration and presets; a checkpoint stores the whole config as JSON.

``learned``, the default, writes in no knowledge of which interaction works on which
object in which state: the meta-policy has to learn it, with the help of a learnt
feasibility head, the ``same-colour`` relation (what two objects look like), and the
knowledge-free helpers (exploration and fail-fast on the agent's own map, its
decision history). ``declared`` (called ``default`` before ``learned`` was) adds what
learns fastest with that knowledge given: precondition masks (and fail-fast on them)
that say which interaction works on what, and the directed walk that carries a key
to its door. ``paper`` is Table 2 of the paper. docs/training.md has what each preset
sets, docs/knowledge.md and docs/results.md the comparisons.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Annotated, Any

from kix_cli.learning.choices import (
    DEFAULT_PRESET,
    PRESETS,
    current_preset_name,
    renamed_hint,
)
from kix_cli.learning.ppo_config import PPOConfig
from kix_cli.learning.ranges import MAX_SEED, above, at_least, between


@dataclass
class AgentConfig:
    """What acting needs: which agent plays which task, how the recommender masks, how
    the runner executes and rewards its decisions. The networks' shapes are not here but
    in their specs (a checkpoint's ``modules``). :class:`TrainConfig` holds these fields
    beside the training ones, so a checkpoint's config stays one flat table;
    :class:`~kix_cli.agent.KixAgent` keeps only this part (:meth:`TrainConfig.acting`)."""

    agent: str = "kix-r"
    """kix-r (separate reach skill), kix-a (reaching inside every skill) or base."""
    env: str = "KIX/ObstructedMaze-1Dlhb-v0"
    """Gymnasium ID of the task the meta level (or BASE) trains on."""
    interaction_reward: Annotated[float, at_least(0)] = 0.1
    """Meta reward of a successful interaction (the paper's 0.1)."""
    interaction_cost: Annotated[float, at_least(0)] = 0.0
    """Meta reward subtracted for every recommendation, successful or not (not in the
    paper). Meant against pickup-and-drop cycles; off by default, as the 1Dlhb run
    with 0.01 learnt slower (see docs/results.md)."""
    failure_cost: Annotated[float, at_least(0)] = 0.0
    """Meta reward subtracted for every interaction that fails (its reach or skill
    failed, or it failed fast), on top of ``interaction_cost``; exploring is not
    charged (not in the paper). The interaction's own success signal, so a futile
    attempt costs the meta level something under a per-decision discount; 0 is off."""
    reward_repeats: bool = False
    """Reward every successful interaction, as the paper does; by default only the first
    success of each (object, interaction) in an episode earns it."""
    mask_preconditions: bool = False
    """Mask interactions whose declared preconditions visibly fail (pickup with full
    hands, open on a locked door, open-with-key without a key of the door's colour),
    instead of leaving the meta-policy to learn them. On in the declared preset since
    it, frontier exploration and fail-fast lifted Task 0; off in the paper preset (on
    1Dlhb alone, without the other two, it learnt slower: see docs/results.md)."""
    explore_mode: str = "step"
    """How exploring moves (see :mod:`kix_cli.execution.exploration`): "step", one uniformly
    random turn-or-forward step; "frontier", a walk to the nearest cell the agent has
    never seen, planned on its own dead-reckoned map (not in the paper); "revisit",
    frontier, and with nothing left unseen a walk back to the cell seen longest ago."""
    fail_fast: bool = False
    """End an interaction that visibly cannot succeed at once, after one no-op step,
    instead of running its reach and skill budget (not in the paper): its target has
    no free cell beside it that the agent's own map knows a way to, or (with
    ``fail_fast_preconditions``) its declared preconditions visibly fail."""
    fail_fast_preconditions: bool = True
    """With ``fail_fast``, also fail fast on the skills' declared preconditions (a key
    of the door's colour, a closed door, empty hands). False leaves only the agent's
    own map as the test, so no written rule about objects decides (the learned
    preset)."""
    mask_unreachable: bool = False
    """Do not offer interactions with targets that have no free cell beside them the
    agent's own map knows a way to (a door behind its blocking ball); not in the
    paper."""
    object_memory: bool = False
    """Objects seen earlier in the episode and out of view now stay in the knowledge
    graphs as remembered nodes (their last known type, colour and state, read off the
    agent's own map); the meta level may choose to walk back to one, with the
    explore option (see :mod:`kix_cli.knowledge.memory`; not in the paper)."""
    feasibility_fail_fast: Annotated[float, between(0, 1)] = 0.0
    """With the feasibility head, an interaction it rates below this chance of success
    fails at once, after one no-op step (a learned fail-fast); one in five runs
    anyway, so the head keeps learning from real outcomes. 0 turns it off."""
    object_temperature: Annotated[float, above(0)] = 1.0
    """Temperature of the softmax over candidate activation values."""
    reference_obs: bool = False
    """Use minigrid's own observations and the reference Phi/Psi (slow, for checks)."""

    def runner_options(self) -> dict[str, Any]:
        """The :class:`~kix_cli.execution.runner.KixRunner` keywords this config sets, so
        training, evaluation and replays build the same agent."""
        return {
            "interaction_reward": self.interaction_reward,
            "reward_repeats": self.reward_repeats,
            "interaction_cost": self.interaction_cost,
            "failure_cost": self.failure_cost,
            "explore_mode": self.explore_mode,
            "fail_fast": self.fail_fast,
            "fail_fast_preconditions": self.fail_fast_preconditions,
            "feasibility_fail_fast": self.feasibility_fail_fast,
            "object_memory": self.object_memory,
            "mask_unreachable": self.mask_unreachable,
        }


@dataclass
class TrainConfig(AgentConfig):
    """Everything a training run depends on (besides the installed skills): the acting
    settings of :class:`AgentConfig`, then how the run learns."""

    frames: Annotated[int, at_least(1)] = 1_000_000
    """Environment frames of the meta stage (BASE: of the whole run)."""
    envs: Annotated[int, at_least(1)] = 16
    """Environments stepped in lockstep."""
    rollout_workers: Annotated[int, at_least(1)] = 1
    """Collectors of experience: the environments are shared out among the trainer's
    process and N - 1 Ray actors (see :mod:`kix_cli.learning.ray_rollouts`). The same
    seed with the same count reproduces a run; another count samples other streams."""
    overlap_rollouts: bool = False
    """Ray actors collect the next batch while the trainer updates on the last
    (asynchronous PPO: each batch comes from the weights one update back)."""
    seed: Annotated[int, between(0, MAX_SEED)] = 0
    """Seeds every generator: networks, environments, sampling."""
    preset: str = DEFAULT_PRESET
    """learned (nothing written says what works on what), declared (declared
    preconditions and directed walks) or paper (the paper's Table 2); the fields a
    preset sets are the starting point that settings given explicitly override."""
    stage: str = "all"
    """all: skill pretraining then the meta stage; skills or meta: that stage alone."""
    pretrain_frames: Annotated[int, at_least(0)] = 1_000_000
    """Most frames of skill pretraining per skill."""
    pretrain_target: Annotated[float, at_least(0)] = 0.97
    """Stop a skill's pretraining early once its success rate over the last 200 scene
    episodes reaches this (1.0 or more: always use all ``pretrain_frames``)."""
    pretrain_eval_episodes: Annotated[int, at_least(0)] = 200
    """Scene episodes that measure each skill's success after pretraining."""
    pretrain_only: list[str] = field(default_factory=list)
    """Pretrain only these skills (``kix train --skill``; empty: every installed one).
    The others keep the weights they start with: adopted, or untrained."""
    finetune_skills: bool = False
    """Keep training the skills during the meta stage (else they are frozen)."""
    meta_discount: str = "steps"
    """How the meta level discounts: "steps" (gamma to the power of the low-level steps
    an interaction took, SMDP-style) or "decision" (gamma per recommendation)."""
    explore_option: bool = True
    """Let the meta level choose one exploration step while objects are visible (the
    agent node becomes a candidate; see :mod:`kix_cli.interaction.recommender`). On by
    default (not in the paper, whose preset turns it off): on 1Dlhb it learnt faster
    (see docs/results.md)."""
    relation_features: bool = True
    """Give the meta-policy's nodes counts of their incoming and outgoing relations
    (see :class:`~kix_cli.knowledge.metapolicy.MetaPolicyConfig`). On by default with
    the explore option, the pair measured best; off in the paper preset."""
    history_features: bool = False
    """Give each node of the meta-policy's type graph the agent's own record of this
    episode: how often each interaction failed and succeeded on that object (see
    :class:`~kix_cli.knowledge.metapolicy.MetaPolicyConfig`; not in the paper)."""
    curriculum: list[str] = field(default_factory=list)
    """Environments the meta stage plays first, in order, each ``"ENV:FRAMES"`` (a
    short name or gymnasium ID and its meta frames, say ``"1dlhb:1000000"``), before
    ``env`` for the rest of ``frames``: a curriculum over the ObstructedMaze family
    (not in the paper). Their frames count in ``frames``; one process only (no Ray
    collectors)."""
    focus_readout: bool = False
    """The meta-policy's heads read the activated object's own embedding beside the
    pooled graph, so they can tell which of two doors they score (see
    :class:`~kix_cli.knowledge.metapolicy.MetaPolicyConfig`; not in the paper)."""
    colour_relation: bool = False
    """Give the type graphs a ``same-colour`` relation between every two observed
    objects of one colour (what the agent sees, not what a key is for), so the
    meta-policy reads a key and a door alike off one edge (see
    :class:`~kix_cli.knowledge.metapolicy.MetaPolicyConfig`; not in the paper)."""
    feasibility_head: bool = False
    """Learn each interaction's chance of success on the activated object from the
    agent's own attempts (an auxiliary head of the meta-policy trained on every
    attempt's outcome), and lean the policy towards what is likely to work (see
    :class:`~kix_cli.knowledge.metapolicy.MetaPolicyConfig`; not in the paper)."""
    feasibility_object_bias: bool = True
    """With the feasibility head, also lean the choice of object towards the one whose
    best interaction is likely to work (False: the head biases the interactions only;
    see :class:`~kix_cli.knowledge.metapolicy.MetaPolicyConfig`)."""
    shaped_skill_reward: bool = False
    """Pretraining reward 1 - 0.9 * steps / budget instead of the paper's 1."""
    meta_exp_size: Annotated[int, at_least(1)] = 8
    """Meta decisions per environment per meta update ("meta exp size")."""
    exp_size: Annotated[int, at_least(1)] = 128
    """Low-level steps per environment per rollout ("exp size")."""
    meta_ppo: PPOConfig = field(default_factory=PPOConfig)
    skill_ppo: PPOConfig = field(default_factory=PPOConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Rebuild a stored config. Fields added after a checkpoint was written take
        the value that reproduces what that run did (:data:`ADDED_FIELDS`), not today's
        default."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}")
        values = {**ADDED_FIELDS, **data}
        if "preset" in values:
            values["preset"] = current_preset_name(values["preset"])
        for key in ("meta_ppo", "skill_ppo"):
            if key in values and isinstance(values[key], dict):
                values[key] = PPOConfig(**values[key])
        return cls(**values)

    @property
    def variant(self) -> str | None:
        return self.agent if self.agent in ("kix-a", "kix-r") else None

    def acting(self) -> AgentConfig:
        """The part of this config an agent acts on, without the training settings."""
        return AgentConfig(**{f.name: getattr(self, f.name) for f in fields(AgentConfig)})


# Behaviour of runs whose stored config predates a field.
ADDED_FIELDS: dict[str, Any] = {
    "rollout_workers": 1,
    "overlap_rollouts": False,
    "mask_preconditions": False,
    "interaction_cost": 0.0,
    "failure_cost": 0.0,
    "relation_features": False,
    "explore_option": False,
    "explore_mode": "step",
    "fail_fast": False,
    "fail_fast_preconditions": True,
    "mask_unreachable": False,
    "history_features": False,
    "focus_readout": False,
    "object_memory": False,
    "feasibility_head": False,
    "feasibility_fail_fast": 0.0,
    "colour_relation": False,
    "feasibility_object_bias": True,
}


def preset(name: str) -> dict[str, Any]:
    """The config fields a preset sets."""
    if name == "paper":
        meta = PPOConfig(lr=1e-5, entropy_coef=1e-4, value_coef=1.0, minibatch_size=64)
        skill = PPOConfig(lr=1e-5, entropy_coef=1e-4, value_coef=1.0, minibatch_size=64)
        return {
            "meta_ppo": meta,
            "skill_ppo": skill,
            "meta_exp_size": 8,
            "exp_size": 64,
            "meta_discount": "decision",
            "mask_preconditions": False,
            "interaction_cost": 0.0,
            "explore_option": False,
            "relation_features": False,
            "history_features": False,
            "explore_mode": "step",
            "fail_fast": False,
            "fail_fast_preconditions": True,
            "mask_unreachable": False,
        }
    if name == "declared":
        meta = PPOConfig(lr=3e-4, entropy_coef=0.01, value_coef=0.5, minibatch_size=64)
        skill = PPOConfig(lr=2.5e-4, entropy_coef=0.01, value_coef=0.5, minibatch_size=256)
        return {
            "meta_ppo": meta,
            "skill_ppo": skill,
            "meta_exp_size": 8,
            "exp_size": 128,
            "meta_discount": "steps",
            "explore_option": True,
            "relation_features": True,
            # Measured on ObstructedMaze-Full (docs/results.md, Task 0 ablation): frontier took
            # training success from 11% to 28% at 0.77M meta frames; directed (frontier,
            # revisits, walks to the carried key's door) took the bundled KIX-R from
            # 89.0% to 97.4% on 500 validation episodes with no retraining, and left
            # 1Dlhb at 99.0%.
            "explore_mode": "directed",
            "fail_fast": True,
            "fail_fast_preconditions": True,
            "mask_preconditions": True,
        }
    if name == "learned":
        # Nothing written says which interaction works on which object in which state:
        # no precondition masks, no fail-fast on them, no walk that knows what a key is
        # for. Kept: what applies to which object type, exploration on the agent's own
        # map (revisit), fail-fast and the mask on that map's reachability, the
        # agent's own decision history. What works on what is learnt: each
        # interaction's chance of success from the agent's own attempts (the
        # feasibility head), and a fail-fast on that learnt chance; and the same-colour
        # relation in the type graph (what two objects look like, not what a key opens).
        # Measured on Task 0 (docs/knowledge.md), three seeds each: the head alone
        # 92.5/91.8/91.5% at 5.1M meta frames, 44-50 points over the uniform control;
        # with the colour relation 96.2/96.5/98.2% at 3.5M, 60-67 points over it.
        # The declared preset's learning settings.
        return {
            **preset("declared"),
            "meta_discount": "decision",
            "history_features": True,
            "focus_readout": True,
            "feasibility_head": True,
            "feasibility_fail_fast": 0.1,
            "explore_mode": "revisit",
            "fail_fast_preconditions": False,
            "mask_preconditions": False,
            "mask_unreachable": True,
            "colour_relation": True,
        }
    known = ", ".join(PRESETS)
    raise ValueError(f"unknown preset {name!r} (known: {known}){renamed_hint('preset', name)}")


def make_config(preset_name: str = DEFAULT_PRESET, **overrides: Any) -> TrainConfig:
    """A config from a preset with explicit overrides on top."""
    config = replace(TrainConfig(preset=preset_name), **preset(preset_name))
    return replace(config, **{k: v for k, v in overrides.items() if v is not None})
