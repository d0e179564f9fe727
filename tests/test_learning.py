"""The learning core: GAE, the PPO update, the recommender and the KIX runner."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from kix_registry.manager import discover
from minigrid.core.world_object import Ball, Box, Door, Key

from kix_cli.envs.fast_view import FastObservationWrapper
from kix_cli.execution.runner import KixRunner
from kix_cli.interaction.recommender import Recommender
from kix_cli.knowledge.fast_graphs import fast_graphs
from kix_cli.knowledge.metapolicy import MetaPolicy, MetaPolicyConfig
from kix_cli.learning.ppo import PPOConfig, compute_gae, explained_variance, ppo_update
from kix_cli.training import meta_interactions
from tests.scenes import FixedAction, Scene

# ------------------------------------------------------------------------ GAE / PPO


def test_gae_matches_a_hand_computation() -> None:
    rewards = np.array([[1.0], [0.0], [2.0]], dtype=np.float32)
    values = np.array([[0.5], [0.4], [0.3]], dtype=np.float32)
    dones = np.array([[0.0], [1.0], [0.0]], dtype=np.float32)
    gamma, lam = 0.9, 0.8
    adv, ret = compute_gae(rewards, values, dones, np.array([0.7], np.float32), gamma, lam)
    d2 = 2.0 + gamma * 0.7 - 0.3
    d1 = 0.0 - 0.4  # done after step 1: no bootstrap
    d0 = 1.0 + gamma * 0.4 - 0.5
    expected = np.array([d0 + gamma * lam * d1, d1, d2], dtype=np.float32)
    np.testing.assert_allclose(adv[:, 0], expected, rtol=1e-6)
    np.testing.assert_allclose(ret, adv + values, rtol=1e-6)


def test_explained_variance() -> None:
    target = torch.tensor([1.0, 2.0, 3.0])
    assert explained_variance(target, target) == pytest.approx(1.0)
    assert explained_variance(torch.zeros(3), target) == pytest.approx(1.0 - 1.0)
    assert np.isnan(explained_variance(target, torch.ones(3)))


def test_ppo_update_raises_the_probability_of_advantaged_actions() -> None:
    torch.manual_seed(0)
    logits = torch.nn.Parameter(torch.zeros(4, 3))
    actions = torch.tensor([0, 1, 2, 0])
    advantages = torch.tensor([1.0, -1.0, -1.0, 1.0])
    optimizer = torch.optim.Adam([logits], lr=0.05)

    def evaluate(idx: torch.Tensor):
        dist = torch.distributions.Categorical(logits=logits[idx])
        return dist.log_prob(actions[idx]), dist.entropy(), torch.zeros(len(idx))

    old = torch.distributions.Categorical(logits=logits.detach()).log_prob(actions)
    config = PPOConfig(epochs=4, minibatch_size=4, entropy_coef=0.0)
    logs = ppo_update(
        evaluate, optimizer, [logits], old, advantages, torch.zeros(4), config, torch.Generator()
    )
    new = torch.distributions.Categorical(logits=logits.detach()).log_prob(actions)
    assert new[0] > old[0] and new[3] > old[3]
    assert new[1] < old[1] and new[2] < old[2]
    assert logs["losses/approx_kl"] > 0
    assert 0.0 <= logs["losses/clipfrac"] <= 1.0


# ------------------------------------------------------------------ recommender


def _recommender(variant: str = "kix-r", temperature: float = 1.0) -> Recommender:
    registry = discover()
    names = meta_interactions(registry, variant)
    skills = [registry.get(n).skill for n in names]
    torch.manual_seed(0)
    policy = MetaPolicy(MetaPolicyConfig(interactions=names))
    return Recommender(
        policy, [s.applies_to for s in skills], [s.carried for s in skills], temperature
    )


def _room(build, carrying=None):
    env = FastObservationWrapper(Scene(build))

    def reset_with_carry():
        obs, _ = env.reset(seed=0)
        if carrying is not None:
            env.unwrapped.carrying = carrying
            env.resync()
            obs = env.observation()
        return obs

    return env, reset_with_carry()


def test_reach_is_not_a_meta_action_and_kix_a_has_no_reach() -> None:
    registry = discover()
    assert "reach" not in meta_interactions(registry, "kix-r")
    assert meta_interactions(registry, "kix-r") == meta_interactions(registry, "kix-a")


def test_mask_follows_object_types_and_the_carried_rule() -> None:
    def build(env):
        env.agent_pos, env.agent_dir = (5, 8), 3  # facing north
        env.grid.set(5, 6, Key("red"))
        env.grid.set(4, 5, Box("grey"))
        env.grid.set(6, 5, Door("blue", is_locked=True))
        env.grid.set(3, 6, Ball("green"))

    recommender = _recommender()
    names = recommender.policy.config.interactions
    env, obs = _room(build, carrying=Key("yellow"))
    graph, _ = fast_graphs(obs)
    mask = recommender.mask(graph)
    for row, node in enumerate(graph.candidates):
        kind = graph.node(int(node))["type"]
        allowed = {names[p] for p in np.flatnonzero(mask[row])}
        if node == graph.carried:
            assert allowed == {"drop"}, kind
        elif kind == "door":
            assert allowed == {"open", "open-with-key"}
        elif kind == "box":
            assert allowed == {"reveal", "pickup"}
        else:
            assert allowed == {"pickup"}, kind


def test_recommendation_logprob_is_reproduced_by_evaluate() -> None:
    """PPO's ratio starts at exactly 1: evaluate() rebuilds what recommend() sampled."""
    from kix_cli.envs.catalog import make_env

    recommender = _recommender(temperature=0.5)
    graphs = []
    for seed in range(6):
        env = FastObservationWrapper(make_env("full"))
        obs, _ = env.reset(seed=seed)
        graphs.append(fast_graphs(obs))
    decisions = recommender.recommend(graphs, torch.Generator().manual_seed(1))
    decisions = [d for d in decisions if d is not None]
    assert decisions
    logprob, entropy, chosen, state = recommender.evaluate(decisions)
    np.testing.assert_allclose(logprob.detach().numpy(), [d.logprob for d in decisions], atol=1e-5)
    np.testing.assert_allclose(state.detach().numpy(), [d.value for d in decisions], atol=1e-5)
    assert torch.all(entropy > 0)
    for d in decisions:
        assert d.mask[d.choice, d.interaction]  # never an inapplicable pair
    # The joint entropy equals a brute-force sum over every (object, interaction) pair.
    for row, d in enumerate(decisions):
        joint = []
        for k in range(len(d.candidates)):
            for p in range(d.mask.shape[1]):
                if d.mask[k, p]:
                    other = dataclasses.replace(d, choice=k, interaction=p)
                    joint.append(float(recommender.evaluate([other])[0][0].detach().exp()))
        joint = np.array(joint)
        assert joint.sum() == pytest.approx(1.0, abs=1e-5)
        brute = -(joint * np.log(np.maximum(joint, 1e-30))).sum()
        assert float(entropy[row].detach()) == pytest.approx(brute, abs=1e-4)


def test_decisions_without_values_are_the_same_decisions() -> None:
    """``values=False`` (an evaluation) samples exactly what the default samples,
    from the same draws, and leaves only the state value uncomputed; a value asked
    for afterwards, from the cached tables, is the one computed at once."""
    from kix_cli.envs.catalog import make_env

    graphs = []
    for seed in range(6):
        env = FastObservationWrapper(make_env("full"))
        obs, _ = env.reset(seed=seed)
        graphs.append(fast_graphs(obs))
    cached = _recommender(temperature=0.5)
    without = cached.recommend(graphs, torch.Generator().manual_seed(1), values=False)
    again = cached.recommend(graphs, torch.Generator().manual_seed(1))  # the cached tables
    fresh = _recommender(temperature=0.5).recommend(graphs, torch.Generator().manual_seed(1))
    assert any(d is not None for d in fresh)
    for a, b, c in zip(without, again, fresh):
        assert (a is None) == (b is None) == (c is None)
        if c is None:
            continue
        assert (a.choice, a.interaction, a.logprob) == (c.choice, c.interaction, c.logprob)
        assert np.isnan(a.value) and np.isfinite(c.value)
        assert b.value == c.value


def test_evaluate_shares_one_pass_between_repeated_graphs() -> None:
    """Decisions on the same activated graphs (keys equal) are scored once: the
    outputs and the gradients equal those of scoring each decision on its own."""
    from kix_cli.envs.catalog import make_env
    from kix_cli.interaction.recommender import score_key
    from kix_cli.knowledge.graphs import activation_batch

    recommender = _recommender(temperature=0.5)
    graphs = []
    for seed in (0, 1, 0, 2, 1, 0):  # repeats, as rooms seen again give
        env = FastObservationWrapper(make_env("full"))
        obs, _ = env.reset(seed=seed)
        graphs.append(fast_graphs(obs))
    sampled = recommender.recommend(graphs, torch.Generator().manual_seed(3))
    decisions = [d for d in sampled if d is not None]
    keys = [score_key(d.type_graph, d.candidates) for d in decisions]
    assert len(set(keys)) < len(keys)
    batches = [activation_batch(d.type_graph, d.candidates) for d in decisions]
    results = []
    for shared in (False, True):
        recommender.policy.zero_grad()
        out = recommender.evaluate(decisions, batches, keys if shared else None)
        sum(t.sum() for t in out).backward()
        grads = [p.grad.clone() for p in recommender.policy.parameters()]
        results.append(([t.detach() for t in out], grads))
    for plain, shared in zip(results[0][0] + results[0][1], results[1][0] + results[1][1]):
        torch.testing.assert_close(shared, plain, rtol=1e-5, atol=1e-6)


def test_no_candidate_means_no_decision() -> None:
    env, obs = _room(lambda env: setattr(env, "agent_pos", (5, 5)) or setattr(env, "agent_dir", 0))
    graph = fast_graphs(obs)
    assert graph[0].num_nodes == 1
    assert _recommender().recommend([graph], torch.Generator()) == [None]


# ------------------------------------------------------------------------ runner


def _key_runner(reward_repeats: bool, pickup_action: int = 3) -> KixRunner:
    def build(env):
        env.agent_pos, env.agent_dir = (5, 5), 0
        env.grid.set(6, 5, Key("red"))  # right in front of the agent

    registry = discover()
    names = registry.interaction_names("kix-r")
    skills = {n: registry.get(n).skill for n in names}
    policies = {n: FixedAction(6) for n in names}  # "done": does nothing
    policies["pickup"], policies["drop"] = FixedAction(pickup_action), FixedAction(4)
    env = FastObservationWrapper(Scene(build))
    return KixRunner(
        [env], _recommender(), skills, policies, "kix-r", seed=0, reward_repeats=reward_repeats
    )


@pytest.mark.parametrize("repeats", [False, True])
def test_meta_reward_for_interactions(repeats: bool) -> None:
    """Only pickup (key on the floor) and drop (key in hand) apply, so the agent
    alternates them; each succeeds in one step. The paper rewards every success with
    0.1; the default rewards only the first success of each (object, interaction)."""
    runner = _key_runner(repeats)
    transitions = []
    for _ in range(12):
        transitions += [t for _, t in runner.tick().transitions]
    kinds = [t.interaction for t in transitions]
    assert kinds[:4] == ["pickup", "drop", "pickup", "drop"]
    assert all(t.success and t.steps == 1 for t in transitions)
    rewards = [t.reward for t in transitions]
    if repeats:
        assert rewards == pytest.approx([0.1] * len(rewards))
    else:
        assert rewards[:2] == pytest.approx([0.1, 0.1])
        assert rewards[2:] == pytest.approx([0.0] * (len(rewards) - 2))
    assert runner.skill_successes["pickup"] >= 2 and runner.skill_attempts["reach"] == 0


def test_goal_reward_is_one_plus_the_env_return() -> None:
    from kix_cli.envs.catalog import make_env
    from kix_cli.envs.planner import PrivilegedPlanner

    # Walk the planner up to the blue ball, then let the runner pick it up.
    env = FastObservationWrapper(make_env("1dlhb"))
    registry = discover()
    names = registry.interaction_names("kix-r")
    skills = {n: registry.get(n).skill for n in names}
    policies = {n: FixedAction(6) for n in names}
    policies["pickup"] = FixedAction(3)
    runner = KixRunner([env], _recommender(), skills, policies, "kix-r", seed=0)
    planner = PrivilegedPlanner(env)
    planner.reset()
    base = env.unwrapped
    while True:
        action = planner.act()
        front = base.grid.get(*base.front_pos)
        if action == 3 and front is not None and front.type == "ball" and front.color == "blue":
            break
        runner.obs[0], *_ = env.step(action)
        runner._length[0] += 1
    env.unwrapped.carrying = None
    env.resync()
    runner.obs[0] = env.observation()
    # Force the recommendation "pickup the blue ball" by masking everything else.
    graph, types = fast_graphs(runner.obs[0])
    ball = next(
        int(n)
        for n in graph.candidates
        if graph.node(int(n))["type"] == "ball" and graph.node(int(n))["color"] == "blue"
    )
    decision = runner.recommender.recommend([(graph, types)], torch.Generator())[0]
    decision = dataclasses.replace(
        decision,
        choice=int(np.flatnonzero(graph.candidates == ball)[0]),
        interaction=runner.interactions.index("pickup"),
        target_node=ball,
        target_id=int(graph.ids[ball]),
    )
    runner._start(0, decision)
    result = runner.tick()
    ((_, transition),) = result.transitions
    assert transition.success and transition.done
    (episode,) = result.episodes
    assert episode.success and episode.env_return > 0
    assert transition.reward == pytest.approx(0.1 + 1.0 + episode.env_return)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, frames, overlap",
    [("open", 40_960, False), ("pickup", 40_960, False), ("open", 40_960, True)],
)
def test_pretraining_learns_a_toggle_skill(name: str, frames: int, overlap: bool) -> None:
    """A real learning check: the default preset teaches a one-action skill quickly,
    with synchronous PPO and with overlapped rollouts (one update of policy lag)."""
    from kix_cli.envs.scenes import SkillSceneEnv
    from kix_cli.learning.config import make_config
    from kix_cli.learning.flat import FlatPPO
    from kix_cli.training import evaluate_skill, seed_everything

    config = make_config()
    seed_everything(0)
    skill = discover().get(name).skill
    policy = skill.policy.build()
    envs = [SkillSceneEnv(skill, "kix-r") for _ in range(16)]
    untrained = evaluate_skill(policy, skill, "kix-r", 100, seed=1)
    if overlap:  # a Ray actor builds the same 16 scenes and collects while we update
        from kix_cli.learning.ray_rollouts import OverlappedRayRollouts
        from kix_cli.training.stages import ray_flat_share

        spec = skill.policy
        share = {
            "config": config.to_dict(),
            "specs": {f"skill/{name}": {"arch": spec.arch, "config": spec.resolved_config()}},
            "module": f"skill/{name}",
            "count": len(envs),
            "first_env": 0,
            "stream": 0,
            "seed": 0,
        }
        rollouts = OverlappedRayRollouts({f"skill/{name}": policy}, ray_flat_share, [share])
        trainer = FlatPPO([], policy, config.skill_ppo, config.exp_size, 0, rollouts=rollouts)
    else:
        trainer = FlatPPO(envs, policy, config.skill_ppo, config.exp_size, seed=0)
    try:
        while trainer.frames < frames:
            trainer.train_iteration()
    finally:
        trainer.close()
        if overlap:  # the Ray this test started: later tests start their own
            import ray

            ray.shutdown()
    trained = evaluate_skill(policy, skill, "kix-r", 100, seed=1)
    assert trained >= 0.9 and trained > untrained + 0.3, (untrained, trained)


def test_wilson_interval_on_known_inputs() -> None:
    from kix_cli.evaluate import Evaluation

    half = Evaluation("x", "kix-r", "env", seeds=list(range(10)), successes=[True, False] * 5)
    low, high = half.wilson_interval()
    assert (round(low, 4), round(high, 4)) == (0.2366, 0.7634)
    none = Evaluation("x", "kix-r", "env", seeds=list(range(20)), successes=[False] * 20)
    assert none.wilson_interval()[0] == 0.0 and round(none.wilson_interval()[1], 4) == 0.1611


def test_gae_with_per_step_discounts() -> None:
    """SMDP discounting: step t discounts by its own gamma_t."""
    rewards = np.array([[0.1], [1.0]], dtype=np.float32)
    values = np.array([[0.2], [0.5]], dtype=np.float32)
    gammas = np.array([[0.5], [0.25]], dtype=np.float32)
    adv, _ = compute_gae(rewards, values, np.zeros((2, 1)), np.array([0.4]), gammas, 1.0)
    d1 = 1.0 + 0.25 * 0.4 - 0.5
    d0 = 0.1 + 0.5 * 0.5 - 0.2
    np.testing.assert_allclose(adv[:, 0], [d0 + 0.5 * d1, d1], rtol=1e-6)


@pytest.mark.parametrize("explore", [False, True])
def test_batched_masks_are_each_graphs_mask(explore: bool) -> None:
    """``Recommender.masks`` over a tick's graphs against ``mask`` graph by graph, on
    graphs from the planner's play on Task 0 (keys carried, doors of every state),
    with and without the declared preconditions, with remembered objects in some."""
    from kix_cli.envs.catalog import make_env
    from kix_cli.envs.planner import PrivilegedPlanner
    from kix_cli.interaction.recommender import EXPLORE

    registry = discover()
    names = meta_interactions(registry, "kix-r")
    skills = [registry.get(n).skill for n in names]
    policy = MetaPolicy(MetaPolicyConfig(interactions=[*names, EXPLORE] if explore else names))
    rules = [s.applies_to for s in skills], [s.carried for s in skills]
    recommenders = [
        Recommender(policy, *rules),
        Recommender(policy, *rules, requires=[s.requires for s in skills]),
    ]
    env = FastObservationWrapper(make_env(0))
    obs, _ = env.reset(seed=3)
    planner = PrivilegedPlanner(env)
    rng = np.random.default_rng(0)
    graphs = []
    for t in range(600):
        graph, _ = fast_graphs(obs)
        if t % 3 == 0:
            remembered = rng.random(graph.num_nodes) < 0.3
            remembered[0] = False
            graph = dataclasses.replace(graph, remembered=remembered)
        graphs.append(graph)
        obs, _, terminated, truncated, _ = env.step(planner.act())
        if terminated or truncated:
            obs, _ = env.reset(seed=4 + t)
    assert any(g.carried is not None for g in graphs)
    for recommender in recommenders:
        for start in range(0, len(graphs), 37):
            chunk = graphs[start : start + 1 + start % 23]
            got = recommender.masks(chunk)
            assert len(got) == len(chunk)
            for mask, graph in zip(got, chunk):
                expected = recommender.mask(graph)
                assert mask.dtype == expected.dtype and np.array_equal(mask, expected)
    assert recommenders[0].masks([]) == []


def test_precondition_masks_follow_what_the_agent_carries() -> None:
    registry = discover()
    names = meta_interactions(registry, "kix-r")
    skills = [registry.get(n).skill for n in names]
    policy = MetaPolicy(MetaPolicyConfig(interactions=names))
    plain = Recommender(policy, [s.applies_to for s in skills], [s.carried for s in skills])
    checked = Recommender(
        policy,
        [s.applies_to for s in skills],
        [s.carried for s in skills],
        requires=[s.requires for s in skills],
    )

    def build(env):
        env.agent_pos, env.agent_dir = (5, 8), 3
        env.grid.set(5, 6, Key("red"))
        env.grid.set(6, 5, Door("blue", is_locked=True))
        env.grid.set(4, 5, Door("red", is_locked=True))
        env.grid.set(5, 4, Door("green"))  # closed, not locked

    def allowed(recommender, carrying):
        _, obs = _room(build, carrying=carrying)
        graph, _ = fast_graphs(obs)
        mask = recommender.mask(graph)
        out = {}
        for row, node in enumerate(graph.candidates):
            info = graph.node(int(node))
            label = f"{info['color']} {info['type']}" + (
                " (carried)" if node == graph.carried else ""
            )
            out[label] = {names[p] for p in np.flatnonzero(mask[row])}
        return out

    assert allowed(checked, None)["red key"] == {"pickup"}
    assert "open-with-key" not in allowed(checked, None)["blue door"]
    holding = allowed(checked, Key("blue"))
    assert holding["red key"] == set()  # hands full: no pickup
    assert holding["blue door"] == {"open-with-key"}  # the key fits; open needs unlocked
    assert holding["red door"] == set()  # the wrong colour, and locked
    assert holding["green door"] == {"open"}  # closed, unlocked: no key needed
    assert holding["blue key (carried)"] == {"drop"}
    assert allowed(plain, Key("blue"))["red key"] == {"pickup"}  # unchecked: type rules only


def test_topk_returns_are_the_best_first() -> None:
    from kix_cli.evaluate import Evaluation

    result = Evaluation("x", "kix-r", "env", seeds=[1, 2, 3, 4], returns=[0.2, 0.9, 0.0, 0.5])
    assert result.topk_returns(2) == [0.9, 0.5]
    assert result.topk_returns(10) == [0.9, 0.5, 0.2, 0.0]


def test_interaction_cost_is_charged_for_every_recommendation() -> None:
    runner = _key_runner(reward_repeats=False)
    runner.interaction_cost = 0.01
    transitions = []
    for _ in range(8):
        transitions += [t for _, t in runner.tick().transitions]
    rewards = [t.reward for t in transitions]
    assert rewards[:2] == pytest.approx([0.09, 0.09])
    assert rewards[2:] == pytest.approx([-0.01] * (len(rewards) - 2))


def test_failure_cost_is_charged_only_for_failed_interactions() -> None:
    """Pickup's policy does nothing here, so every pickup fails (its budget runs out)
    and pays the failure cost; drop is never reached. With the cost off the same
    failures are free."""

    def rewards(cost: float) -> list[tuple[bool, float]]:
        runner = _key_runner(reward_repeats=False, pickup_action=6)  # "done"
        runner.failure_cost = cost
        out = []
        for _ in range(60):
            out += [(t.success, t.reward) for _, t in runner.tick().transitions]
        return out

    charged, free = rewards(0.05), rewards(0.0)
    assert charged and all(not ok for ok, _ in charged)
    assert [r for _, r in charged] == pytest.approx([-0.05] * len(charged))
    assert [r for _, r in free] == pytest.approx([0.0] * len(free))
    # A success is not charged: the pickup-and-drop cycle keeps its rewards.
    runner = _key_runner(reward_repeats=False)
    runner.failure_cost = 0.05
    transitions = [t for _ in range(8) for _, t in runner.tick().transitions]
    assert all(t.success for t in transitions)
    assert [t.reward for t in transitions][:2] == pytest.approx([0.1, 0.1])


def test_relation_features_count_each_nodes_relations() -> None:
    from kix_cli.knowledge.metapolicy import _relation_counts

    # agent 0 -> 1 carrying, agent 0 -> 2 visible, 0 -> 2 activated, 2 <-> 0 adjacent
    edge_index = torch.tensor([[0, 0, 0, 2, 0], [1, 2, 2, 0, 2]])
    relation = torch.tensor([2, 0, 3, 1, 1])
    incoming, outgoing = _relation_counts(3, edge_index, torch.eye(4)[relation])
    assert incoming.tolist() == [[0, 1, 0, 0], [0, 0, 1, 0], [1, 1, 0, 1]]
    assert outgoing.tolist() == [[1, 1, 1, 1], [0, 0, 0, 0], [0, 1, 0, 0]]


def test_relation_features_widen_only_the_first_layer_and_default_off() -> None:
    names = ["open", "pickup"]
    legacy = MetaPolicy(MetaPolicyConfig(**{"interactions": names}))  # a stored old config
    assert not legacy.config.relation_features
    wide = MetaPolicy(MetaPolicyConfig(interactions=names, relation_features=True))
    width = legacy.config.node_features + 2 * legacy.config.edge_features
    assert wide.gat1.in_channels == width
    assert legacy.gat1.in_channels == legacy.config.node_features
    x = torch.zeros(3, legacy.config.node_features)
    x[:, 0] = 1.0  # three nodes with identical type features
    edge_index = torch.tensor([[0, 0], [1, 2]])
    attr = torch.eye(4)[torch.tensor([2, 0])]  # 1 is carried, 2 only visible
    batch = torch.zeros(3, dtype=torch.long)
    both_visible = torch.eye(4)[torch.tensor([0, 0])]
    # Nodes with equal features send equal messages, and GATv2 uses edge attributes
    # only in the attention weights: the plain network cannot see what is carried.
    assert torch.allclose(
        legacy(x, edge_index, attr, batch, 1)[0], legacy(x, edge_index, both_visible, batch, 1)[0]
    )
    carried, _ = wide(x, edge_index, attr, batch, 1)
    assert not torch.allclose(carried, wide(x, edge_index, both_visible, batch, 1)[0])


def _explore_recommender() -> Recommender:
    from kix_cli.interaction.recommender import EXPLORE

    registry = discover()
    names = meta_interactions(registry, "kix-r")
    skills = {n: registry.get(n).skill for n in names}
    torch.manual_seed(0)
    policy = MetaPolicy(MetaPolicyConfig(interactions=[*names, EXPLORE]))
    return Recommender.for_skills(policy, skills)


def test_explore_applies_to_the_agent_alone() -> None:
    def build(env):
        env.agent_pos, env.agent_dir = (5, 5), 0
        env.grid.set(6, 5, Key("red"))

    _, obs = _room(build)
    recommender = _explore_recommender()
    instance, _ = fast_graphs(obs)
    mask = recommender.mask(instance)
    assert mask.shape == (instance.num_nodes, len(recommender.policy.config.interactions))
    assert mask[0].tolist() == [False] * (mask.shape[1] - 1) + [True]  # the agent: explore
    assert not mask[1:, -1].any() and mask[1:].any()  # objects: never explore
    chosen = set()
    for seed in range(40):
        (d,) = recommender.recommend([fast_graphs(obs)], torch.Generator().manual_seed(seed))
        chosen.add((d.target_node, recommender.policy.config.interactions[d.interaction]))
    assert (0, "explore") in chosen and any(node != 0 for node, _ in chosen)
    # Nothing visible: explore alone is not a decision; the runner explores by itself.
    _, empty = _room(lambda env: setattr(env, "agent_pos", (5, 5)) or setattr(env, "agent_dir", 0))
    assert recommender.recommend([fast_graphs(empty)], torch.Generator()) == [None]


def test_explore_is_a_one_step_meta_decision() -> None:
    from kix_cli.interaction.recommender import EXPLORE

    def build(env):
        env.agent_pos, env.agent_dir = (5, 5), 0
        env.grid.set(6, 5, Key("red"))

    registry = discover()
    names = registry.interaction_names("kix-r")
    skills = {n: registry.get(n).skill for n in names}
    policies = {n: FixedAction(6) for n in names}
    recommender = _explore_recommender()
    explore = recommender.policy.config.interactions.index(EXPLORE)
    env = FastObservationWrapper(Scene(build))
    runner = KixRunner([env], recommender, skills, policies, "kix-r", seed=0, interaction_cost=0.01)
    seen = 0
    for _ in range(200):
        before = runner.attempts[0]
        out = runner.tick()
        for _, t in out.transitions:
            if t.interaction == EXPLORE:
                assert before is None  # decided and explored in the same tick
                assert t.decision.interaction == explore and t.decision.target_node == 0
                assert t.steps == 1 and not t.success and t.reward == pytest.approx(-0.01)
                assert out.frames == 1 and not out.segments
                seen += 1
    assert seen > 0


def test_recommend_reuses_scores_until_the_weights_change(monkeypatch) -> None:
    from kix_cli.envs.catalog import make_env

    recommender = _recommender()
    graphs = []
    for seed in range(4):
        env = FastObservationWrapper(make_env("1dlhb"))
        graphs.append(fast_graphs(env.reset(seed=seed)[0]))
    passes = []
    original = recommender._scores
    monkeypatch.setattr(
        recommender,
        "_scores",
        lambda g, c, acting=False: passes.append(len(g)) or original(g, c, acting),
    )
    first = recommender.recommend(graphs, torch.Generator().manual_seed(3))
    again = recommender.recommend(graphs, torch.Generator().manual_seed(3))
    assert len(passes) == 1 and all(d is not None for d in first)  # one pass for both calls
    assert [(d.choice, d.interaction, d.logprob) for d in first] == [
        (d.choice, d.interaction, d.logprob) for d in again
    ]
    with torch.no_grad():  # an optimiser step changes parameters in place
        next(recommender.policy.parameters()).add_(0.5)
    changed = recommender.recommend(graphs, torch.Generator().manual_seed(3))
    assert len(passes) == 2
    assert any(a.logprob != b.logprob for a, b in zip(first, changed))


def test_configs_stored_before_an_option_existed_keep_it_off() -> None:
    from kix_cli.learning.config import ADDED_FIELDS, TrainConfig, make_config

    stored = make_config().to_dict()
    for key in ADDED_FIELDS:
        stored.pop(key)
    old = TrainConfig.from_dict(stored)
    assert not old.explore_option and not old.relation_features and not old.mask_preconditions
    new = make_config()
    assert new.explore_option and new.relation_features  # today's default preset
    assert not make_config("paper").explore_option


def scaled_meta_policy(seed: int, **options) -> MetaPolicy:
    """A KIX-R meta-policy (explore included) made after ``torch.manual_seed(seed)``,
    its weights tripled: larger than at initialisation, so differences show."""
    names = meta_interactions(discover(), "kix-r")
    torch.manual_seed(seed)
    policy = MetaPolicy(MetaPolicyConfig(interactions=[*names, "explore"], **options))
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(3.0)
    return policy


@pytest.mark.parametrize(
    ("relation_features", "focus", "feasibility_head"),
    [(False, False, False), (True, False, False), (True, True, True)],
)
def test_numpy_meta_policy_matches_torch_on_real_graphs(
    relation_features: bool, focus: bool, feasibility_head: bool
) -> None:
    from kix_cli.envs.catalog import make_env
    from kix_cli.knowledge.graphs import activation_batch
    from kix_cli.knowledge.metapolicy_numpy import NumpyMetaPolicy, compatible

    policy = scaled_meta_policy(
        1,
        relation_features=relation_features,
        focus_readout=focus,
        feasibility_head=feasibility_head,
    )
    assert compatible(policy)
    policy.fused = False  # compare with torch-geometric's own GATv2Conv (reference_gatv2)
    acting = NumpyMetaPolicy(policy)
    env = FastObservationWrapper(make_env("full"))
    obs, _ = env.reset(seed=5)
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(200):
        obs, *_ = env.step(int(rng.choice([0, 1, 2, 2, 3, 4, 5])))
        graph, types = fast_graphs(obs)
        b = activation_batch(types, np.arange(graph.num_nodes))  # node 0: explore's self-loop
        logits, values = acting(b.x, b.edge_index, b.edge_attr, b.batch, b.num_graphs)
        with torch.no_grad():
            expected = policy(*b.to_torch(), b.num_graphs)
        np.testing.assert_allclose(logits, expected[0].numpy(), atol=1e-4, rtol=1e-4)
        np.testing.assert_allclose(values, expected[1].numpy(), atol=1e-4, rtol=1e-4)
        checked += b.num_graphs
    assert checked > 200


def _real_activated_graphs(seed: int, steps: int) -> list:
    """Activated copies of every node of the type graphs along a random walk on Task 0."""
    from kix_cli.envs.catalog import make_env
    from kix_cli.knowledge.graphs import activation_batch

    env = FastObservationWrapper(make_env("full"))
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    batches = []
    for _ in range(steps):
        obs, *_ = env.step(int(rng.choice([0, 1, 2, 2, 3, 4, 5])))
        graph, types = fast_graphs(obs)
        batches.append(activation_batch(types, np.arange(graph.num_nodes)))
    return batches


def _outputs_and_gradients(policy: MetaPolicy, batches: list, dtype: torch.dtype) -> list:
    """Logits, values and every parameter's gradient of a fixed loss over ``batches``."""
    policy.to(dtype)
    policy.zero_grad()
    outputs = []
    for b in batches:
        x, edge_index, edge_attr, batch = b.to_torch()
        outputs.append(policy(x.to(dtype), edge_index, edge_attr.to(dtype), batch, b.num_graphs))
    logits = torch.cat([out[0] for out in outputs])
    values = torch.cat([out[1] for out in outputs])
    (logits.square().sum() + values.sum()).backward()
    return [logits.detach(), values.detach(), *(p.grad.clone() for p in policy.parameters())]


@pytest.mark.parametrize("relation_features", [False, True])
def test_compiled_gatv2_matches_torch_geometric_to_float32_rounding(
    relation_features: bool,
) -> None:
    """The compiled kernels' layers (the default) against torch-geometric's GATv2Conv
    in float64, outputs and every parameter's gradient, on real activated graphs:
    within float32 rounding of the exact figures, as torch's own float32 layers are.
    (They add in another order than torch's, so they are not held to torch's float32
    bits; both sit within a few millionths of each tensor's largest entry.)"""
    batches = _real_activated_graphs(7, 60)
    policy = scaled_meta_policy(2, relation_features=relation_features)
    policy.fused = False
    exact = _outputs_and_gradients(policy, batches, torch.float64)
    policy.fused, policy.compiled = True, True
    compiled = _outputs_and_gradients(policy, batches, torch.float32)
    policy.compiled = False
    torch_float32 = _outputs_and_gradients(policy, batches, torch.float32)
    for reference, ours, theirs in zip(exact, compiled, torch_float32):
        scale = float(reference.abs().max())
        error = float((ours.double() - reference).abs().max())
        torch_error = float((theirs.double() - reference).abs().max())
        assert error <= 2e-5 * scale, (error, scale)
        assert error <= 3 * torch_error + 1e-7 * scale, (error, torch_error)


@pytest.mark.parametrize("relation_features", [False, True])
def test_fused_gatv2_matches_torch_geometric_with_gradients(relation_features: bool) -> None:
    """torch's fused layers (``compiled = False``): outputs and every parameter's
    gradient equal torch-geometric's GATv2Conv on real activated graphs (explore's
    self-loop on the agent included), both in float32, the same sums."""
    policy = scaled_meta_policy(2, relation_features=relation_features)
    policy.compiled = False
    batches = _real_activated_graphs(7, 60)
    results = []
    for fused in (False, True):
        policy.fused = fused
        results.append(_outputs_and_gradients(policy, batches, torch.float32))
    for reference, fused in zip(*results):
        torch.testing.assert_close(fused, reference, rtol=1e-4, atol=1e-4)


def test_every_setting_has_one_help_string() -> None:
    """--print-config documents each setting from the docstring under its field."""
    from kix_cli.learning.config import TrainConfig
    from kix_cli.learning.ppo import PPOConfig
    from kix_cli.learning.settings import field_docs, setting_names, to_toml

    docs = {**field_docs(TrainConfig), **{f"ppo.{k}": v for k, v in field_docs(PPOConfig).items()}}
    for name in setting_names():
        key = f"ppo.{name.split('.', 1)[1]}" if "." in name else name
        assert docs.get(key), name
    assert to_toml(TrainConfig()).count("\n# ") >= len(setting_names()) - 2


def test_an_agent_keeps_the_acting_settings_and_no_training_one() -> None:
    """KixAgent's config is an AgentConfig: what the recommender and the runner read,
    taken from the run's TrainConfig, with none of the training settings."""
    from dataclasses import fields

    from kix_cli.agent import KixAgent
    from kix_cli.checkpoint import load_checkpoint
    from kix_cli.checkpoints import resolve_checkpoint
    from kix_cli.learning.config import AgentConfig, TrainConfig

    acting = {f.name for f in fields(AgentConfig)}
    training = {f.name for f in fields(TrainConfig)} - acting
    assert {"explore_mode", "mask_preconditions", "fail_fast", "env"} <= acting
    assert {"frames", "seed", "meta_ppo", "finetune_skills", "curriculum"} <= training
    ckpt = load_checkpoint(resolve_checkpoint("kix-r-task0"), map_optimizers=False)
    agent = KixAgent.from_checkpoint(ckpt, fail_fast=False)
    assert type(agent.config) is AgentConfig
    stored = TrainConfig.from_dict(ckpt.config)
    for name in acting - {"fail_fast"}:
        assert getattr(agent.config, name) == getattr(stored, name), name
    assert stored.fail_fast and not agent.config.fail_fast  # the override reached it
    # Every runner keyword comes from the acting part alone.
    assert set(agent.config.runner_options()) <= acting
