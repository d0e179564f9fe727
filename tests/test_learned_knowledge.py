"""What the meta-policy learns against what is written in: the uniform meta-policy
(the control of every results table), the ``learned`` preset that declares no
knowledge of what works on what, and the learned feasibility head."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch
from kix_registry.manager import discover
from minigrid.core.world_object import Door, Key, Wall

from kix_cli.envs.fast_view import FastObservationWrapper
from kix_cli.execution.runner import KixRunner
from kix_cli.interaction.recommender import EXPLORE, Recommender
from kix_cli.knowledge.fast_graphs import fast_graphs
from kix_cli.knowledge.metapolicy import MetaPolicy, MetaPolicyConfig
from kix_cli.learning.config import make_config
from kix_cli.learning.kix import MetaLearner
from kix_cli.learning.ppo import PPOConfig
from kix_cli.training import meta_interactions
from tests.scenes import Scene


def _skills() -> tuple[list[str], dict]:
    registry = discover()
    names = meta_interactions(registry, "kix-r")
    return names, {n: registry.get(n).skill for n in names}


def _recommender(seed: int = 0, uniform: bool = False, feasibility: bool = False) -> Recommender:
    names, skills = _skills()
    torch.manual_seed(seed)
    config = MetaPolicyConfig(
        interactions=[*names, EXPLORE],
        relation_features=True,
        focus_readout=feasibility,
        feasibility_head=feasibility,
    )
    return Recommender.for_skills(MetaPolicy(config), skills, uniform=uniform)


def _door_and_key(env) -> None:
    """A locked red door ahead, a red key and a closed blue door in view."""
    env.grid.set(5, 6, Key("red"))
    env.grid.set(6, 5, Door("blue"))
    env.grid.set(4, 5, Door("red", is_locked=True))
    env.agent_pos, env.agent_dir = (5, 8), 3


def _graphs():
    env = FastObservationWrapper(Scene(_door_and_key))
    obs, _ = env.reset(seed=0)
    return fast_graphs(obs)


def test_uniform_meta_policy_draws_every_allowed_pair_equally_often() -> None:
    recommender = _recommender(uniform=True)
    graphs = _graphs()
    mask = recommender.mask(graphs[0])
    allowed = {(k, p) for k, p in zip(*np.nonzero(mask))}
    assert len(allowed) >= 5  # two doors x two interactions, the key, explore
    generator = torch.Generator().manual_seed(0)
    draws = 6000
    counts = Counter()
    for _ in range(draws):
        (decision,) = recommender.recommend([graphs], generator)
        counts[(decision.choice, decision.interaction)] += 1
        assert decision.logprob == pytest.approx(-np.log(len(allowed)))
    assert set(counts) == allowed
    expected = draws / len(allowed)
    # Each count is binomial: 5 standard deviations either side of its mean.
    sd = np.sqrt(draws * (1 / len(allowed)) * (1 - 1 / len(allowed)))
    assert all(abs(c - expected) < 5 * sd for c in counts.values()), counts


def test_uniform_meta_policy_ignores_the_network() -> None:
    """A network that all but always opens the closed door decides so when trained;
    the uniform control over the same network draws what it draws over another."""
    graphs = _graphs()

    def choices(recommender: Recommender) -> list[tuple[int, int]]:
        generator = torch.Generator().manual_seed(3)
        out = []
        for _ in range(60):
            (d,) = recommender.recommend([graphs], generator)
            out.append((d.choice, d.interaction))
        return out

    def opener(uniform: bool) -> Recommender:
        recommender = _recommender(0, uniform=uniform)
        names = recommender.policy.config.interactions
        with torch.no_grad():
            recommender.policy.actor[2].bias[names.index("open")] += 30.0
        return recommender

    names = opener(False).policy.config.interactions
    doors = {names.index("open"), names.index("open-with-key")}
    trained = [names[p] for _, p in choices(opener(False)) if p in doors]
    uniform = [names[p] for _, p in choices(opener(True)) if p in doors]
    assert trained and set(trained) == {"open"}
    assert uniform.count("open-with-key") >= 5
    assert choices(opener(True)) == choices(_recommender(1, uniform=True))


def test_learned_preset_declares_no_knowledge_of_what_works_on_what() -> None:
    learned, default = make_config("learned"), make_config("declared")
    assert not learned.mask_preconditions and not learned.fail_fast_preconditions
    assert learned.explore_mode in ("frontier", "revisit")  # no walk that knows keys
    assert learned.fail_fast and learned.mask_unreachable and learned.history_features
    # What works on what is learnt instead: the feasibility head and its fail-fast.
    assert learned.feasibility_head and learned.feasibility_fail_fast > 0
    assert not default.feasibility_head and default.feasibility_fail_fast == 0
    assert default.mask_preconditions and default.fail_fast_preconditions
    assert default.explore_mode == "directed"


def test_learned_is_the_default_and_the_old_default_is_called_declared(tmp_path) -> None:
    """``kix train`` without ``--preset`` trains the learned preset; a checkpoint or
    config file that says ``default`` means what is now ``declared``, and typing the
    old name says so in one line."""
    from kix_cli.learning.config import TrainConfig
    from tests.conftest import kix_in_process, one_line

    assert make_config() == make_config("learned")
    assert make_config().colour_relation and make_config().feasibility_head
    old = {**make_config("declared").to_dict(), "preset": "default"}
    restored = TrainConfig.from_dict(old)
    assert restored == make_config("declared")
    with pytest.raises(ValueError, match="now called 'declared'"):
        make_config("default")
    result = kix_in_process("train", "--preset", "default", "--out", str(tmp_path / "x.ckpt"))
    assert result.returncode == 2, result.stderr
    assert "now called 'declared'" in one_line(result)
    assert not (tmp_path / "x.ckpt").exists()


def test_feasibility_head_learns_what_fails_from_outcomes_alone() -> None:
    """Outcomes only (no rule): ``open`` works on the closed door and not on the locked
    one, ``pickup`` works on the key, ``open-with-key`` never (no key in hand). After
    some updates the head rates them so, and the policy opens the locked door less."""
    recommender = _recommender(feasibility=True)
    names = recommender.policy.config.interactions
    instance, types = _graphs()
    learner = MetaLearner(recommender, PPOConfig(lr=3e-3), n_envs=1, batch_decisions=64, seed=0)

    def works(decision) -> float:
        node = instance.node(decision.target_node)
        name = names[decision.interaction]
        if name == "open":
            return float(node["state"] == "closed")
        return float(name == "pickup")

    def chance(state: str, name: str) -> float:
        node = next(int(n) for n in instance.candidates if instance.node(int(n))["state"] == state)
        log_object, log_interaction = recommender._distributions(
            *recommender._cached_scores([types], [recommender.candidates(instance)])[0],
            torch.from_numpy(recommender.mask(instance)),
        )
        row = list(recommender.candidates(instance)).index(node)
        return float((log_object[row] + log_interaction[row, names.index(name)]).exp())

    before = chance("locked", "open")
    generator = torch.Generator().manual_seed(0)
    for _ in range(12):
        decisions = [d for d in recommender.recommend([(instance, types)] * 256, generator)]
        decisions = [d for d in decisions if names[d.interaction] != EXPLORE]
        outcomes = [works(d) for d in decisions]
        zeros = [0.0] * len(decisions)
        logs = learner.optimize([(decisions, zeros, zeros, outcomes)])
        recommender.clear_cache()
    assert logs["meta/feasibility/accuracy"] > 0.95
    probe = [d for d in decisions]
    logits = torch.sigmoid(recommender.feasibility_logits(probe)).detach()
    for d, p in zip(probe, logits):
        assert (p > 0.5) == bool(works(d)), (instance.node(d.target_node), names[d.interaction])
    assert chance("locked", "open") < before / 2


def test_the_colour_relation_joins_objects_of_one_colour_both_ways() -> None:
    """A red key, a locked red door and a closed blue door in view: the key and the
    red door are joined each way by ``same-colour``, the blue door by nothing new;
    every other edge keeps its relation, and the activated copies stay one-hot."""
    from kix_cli.knowledge.graphs import (
        ACTIVATED,
        RELATIONS,
        SAME_COLOUR,
        activation_batch,
        with_colour_relation,
    )

    instance, types = _graphs()
    coloured = with_colour_relation(types, instance.colors)
    e = types.edge_index.shape[1]
    np.testing.assert_array_equal(coloured.edge_index[:, :e], types.edge_index)
    np.testing.assert_array_equal(coloured.edge_attr[:e, : len(RELATIONS)], types.edge_attr)
    assert not coloured.edge_attr[:e, SAME_COLOUR].any()
    added = {(int(s), int(d)) for s, d in coloured.edge_index[:, e:].T}
    assert coloured.edge_attr[e:, SAME_COLOUR].all()
    assert coloured.edge_attr[e:].sum() == len(added)
    red = {i for i in range(instance.num_nodes) if instance.node(i)["color"] == "red"}
    assert len(red) == 2 and added == {(a, b) for a in red for b in red if a != b}
    batch = activation_batch(coloured, [1, 2])
    assert batch.edge_attr.shape[1] == len(RELATIONS) + 1
    np.testing.assert_array_equal(batch.edge_attr.sum(axis=1), 1.0)
    assert batch.edge_attr[:, ACTIVATED].sum() == 2
    with pytest.raises(ValueError, match="without it"):
        with_colour_relation(coloured, instance.colors)


def test_a_meta_policy_with_the_colour_relation_scores_alike_in_numpy_and_torch() -> None:
    """The acting path (numpy) and PPO's (torch) agree on graphs with five relations,
    and a network built for four refuses to be told it has five."""
    from kix_cli.knowledge.graphs import with_colour_relation
    from kix_cli.knowledge.metapolicy import edge_width

    names, skills = _skills()
    torch.manual_seed(0)
    config = MetaPolicyConfig(
        interactions=[*names, EXPLORE],
        relation_features=True,
        focus_readout=True,
        feasibility_head=True,
        colour_relation=True,
        edge_features=edge_width(True),
    )
    recommender = Recommender.for_skills(MetaPolicy(config), skills)
    assert recommender._acting is not None
    instance, types = _graphs()
    coloured = with_colour_relation(types, instance.colors)
    candidates = recommender.candidates(instance)
    acting, acting_values, _ = recommender._scores([coloured], [candidates], acting=True)
    with torch.no_grad():
        torch_logits, torch_values, _ = recommender._scores([coloured], [candidates])
    torch.testing.assert_close(acting, torch_logits, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(acting_values, torch_values, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="edge_features"):
        MetaPolicy(MetaPolicyConfig(interactions=names, colour_relation=True))


def test_without_the_object_bias_the_head_leans_the_interactions_alone() -> None:
    """``feasibility_object_bias=False``: a head sure that nothing works on one object
    leaves that object's chance as it was (the default takes it to almost nothing),
    and either way a hopeless interaction loses its share within its object."""
    names, skills = _skills()
    p = len(names) + 1
    torch.manual_seed(0)
    likely = torch.randn(3, 2 * p + 1)
    likely[:, p + 1 :] = 20.0  # the head: everything works (log-chances near 0)
    hopeless = likely.clone()
    hopeless[0, p + 1 :] = -20.0  # nothing works on object 0
    hopeless[1, p + 1] = -20.0  # the first interaction fails on object 1
    mask = torch.ones(3, p, dtype=torch.bool)
    mask[:, -1] = False  # no explore: its log-chance is 0 whatever the head says
    values = torch.zeros(3)
    for on_objects in (True, False):
        config = MetaPolicyConfig(
            interactions=[*names, EXPLORE],
            focus_readout=True,
            feasibility_head=True,
            feasibility_object_bias=on_objects,
        )
        recommender = Recommender.for_skills(MetaPolicy(config), skills)
        log_object, log_interaction = recommender._distributions(likely, values, mask)
        log_object_h, log_interaction_h = recommender._distributions(hopeless, values, mask)
        assert log_interaction_h[1, 0] < log_interaction[1, 0] - 10
        if on_objects:
            assert log_object_h[0] < log_object[0] - 10
        else:
            torch.testing.assert_close(log_object_h, log_object, rtol=0, atol=1e-6)


def test_learned_fail_fast_cuts_what_the_head_rates_hopeless_and_tries_some() -> None:
    """A head sure that ``open`` fails: most opens end after one step, judged (no
    outcome for the head to learn from); about one in five runs its budget anyway."""
    from tests.test_exploration import _skills_and_policies, locked_door_ahead, scene_runner

    skills, policies = _skills_and_policies()
    names, _ = _skills()
    torch.manual_seed(0)
    config = MetaPolicyConfig(interactions=names, focus_readout=True, feasibility_head=True)
    policy = MetaPolicy(config)
    with torch.no_grad():
        policy.feasibility[2].bias[:] = -20.0  # every interaction: hopeless
    recommender = Recommender.for_skills(policy, skills)
    runner = scene_runner(
        locked_door_ahead, recommender, skills, policies, feasibility_fail_fast=0.5
    )
    transitions = []
    while len(transitions) < 60:
        transitions += [t for _, t in runner.tick().transitions]
    judged = [t for t in transitions if t.judged]
    tried = [t for t in transitions if not t.judged]
    assert all(t.steps == 1 and not t.success for t in judged)
    assert all(t.steps > 1 for t in tried)
    assert 3 <= len(tried) <= 25  # about one in five of 60


def _key_behind(env) -> None:
    """A walled room: a key in view ahead, which turning round leaves behind."""
    for x in range(1, 10):
        for y in range(1, 10):
            if x in (1, 9) or y in (1, 9):
                env.grid.set(x, y, Wall())
    env.grid.set(5, 3, Key("yellow"))
    env.agent_pos, env.agent_dir = (5, 6), 3  # facing north, the key 3 cells ahead


def test_a_key_out_of_view_stays_a_remembered_node_offered_only_a_walk() -> None:
    from kix_cli.knowledge.egomap import EgoMap
    from kix_cli.knowledge.graphs import TYPE_FEATURES
    from kix_cli.knowledge.memory import ObjectMemory, with_memory

    env = FastObservationWrapper(Scene(_key_behind))
    obs, _ = env.reset(seed=0)
    ego, memory = EgoMap(11), ObjectMemory()
    ego.reset(obs["image"])
    memory.observe(ego, obs["object_ids"])
    key_id = int(fast_graphs(obs)[0].ids[1])
    for action in (0, 0):  # turn round: the key is behind the agent
        after, *_ = env.step(action)
        ego.step(obs["image"], action, after["image"])
        memory.observe(ego, after["object_ids"])
        obs = after
    instance, types = fast_graphs(obs)
    assert key_id not in instance.ids.tolist()
    grown, grown_types = with_memory(instance, types, memory, ego)
    node = grown.num_nodes - 1
    assert grown.ids[node] == key_id and grown.remembered[node]
    assert grown.node(node)["type"] == "key" and grown.node(node)["color"] == "yellow"
    assert grown.node(node)["position"] == (0, -3)  # three cells behind
    assert grown_types.x[node, TYPE_FEATURES] == 1.0 and grown_types.x[0, TYPE_FEATURES] == 0
    names = _recommender().policy.config.interactions
    mask = _recommender().mask(grown)
    row = list(_recommender().candidates(grown)).index(node)
    assert [names[p] for p in np.flatnonzero(mask[row])] == [EXPLORE]


def test_choosing_a_remembered_object_walks_until_it_is_in_view() -> None:
    from tests.test_exploration import _skills_and_policies

    skills, policies = _skills_and_policies()
    names, _ = _skills()
    torch.manual_seed(0)
    config = MetaPolicyConfig(interactions=[*names, EXPLORE], memory_features=True)
    recommender = Recommender.for_skills(MetaPolicy(config), skills, uniform=True)
    env = FastObservationWrapper(Scene(_key_behind))
    runner = KixRunner([env], recommender, skills, policies, "kix-r", seed=0, object_memory=True)
    from kix_cli.knowledge.graphs import TYPE_FEATURES

    recalls = 0
    for _ in range(400):
        for _, t in runner.tick().transitions:
            d = t.decision
            if d.type_graph.x[d.target_node, TYPE_FEATURES] == 1.0 and not t.done:
                recalls += 1
                assert t.steps > 1 or runner.fast_failures > 0
                if t.steps > 1:  # walked: the object is in view again
                    assert d.target_id in runner.obs[0]["object_ids"]
    assert recalls >= 1


def test_only_the_objects_seen_last_are_remembered_nodes() -> None:
    from kix_cli.knowledge.egomap import EgoMap
    from kix_cli.knowledge.memory import ObjectMemory

    ego = EgoMap(11)
    ego.cells[:, :] = (5, 1, 0)  # every cell holds a key (type 5) as far as the map knows
    memory = ObjectMemory(size=2)
    for identity in (1, 2, 3):  # seen one after another, each at its own cell
        view = np.zeros((7, 7), dtype=np.int64)
        view[identity, 2] = identity
        memory.observe(ego, view)
    kept = memory.remembered(ego, np.array([0]), carried=None)
    assert [identity for identity, _, _ in kept] == [2, 3]


def test_a_curriculum_plays_its_environments_first_then_the_task(tmp_path) -> None:
    import csv

    from kix_cli.checkpoint import load_checkpoint
    from tests.conftest import TINY, kix_in_process

    out = tmp_path / "c.ckpt"
    result = kix_in_process(
        "train", "--agent", "kix-r", "--env", "full", "--skills-from", "bundled",
        "--frames", "1400", "--set", "meta_exp_size=4", "--set", 'curriculum=["1dlhb:600"]',
        "--out", str(out), *TINY,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader(out.with_suffix(".csv").open()))
    stages = [row["stage"] for row in rows]
    first_task = stages.index("meta")
    # The curriculum's phase first, up to its frames, then the task to the end.
    assert set(stages[:first_task]) == {"meta:1dlhb"} and set(stages[first_task:]) == {"meta"}
    assert 600 <= int(rows[first_task - 1]["frames"]) < 1400  # it stopped at its end
    ckpt = load_checkpoint(out)
    assert ckpt.counters["stage_frames"]["meta"] >= 1400
    assert ckpt.config["curriculum"] == ["1dlhb:600"]
    assert ckpt.env == "KIX/ObstructedMaze-Full-Task0-v0"


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["1dlhb"], "curriculum takes ENV:FRAMES items"),
        (["1dlhb:0"], "curriculum takes ENV:FRAMES items"),
        (["1dlhb:5000"], "leave none of frames"),
        (["nowhere:10"], "unknown environment 'nowhere'"),
    ],
)
def test_a_bad_curriculum_is_one_line_before_anything_runs(tmp_path, items, message) -> None:
    import json

    from tests.conftest import kix_in_process

    out = tmp_path / "c.ckpt"
    result = kix_in_process(
        "train", "--agent", "kix-r", "--env", "full", "--skills-from", "bundled",
        "--frames", "1000", "--set", f"curriculum={json.dumps(items)}", "--out", str(out),
    )  # fmt: skip
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not out.exists()


@pytest.mark.parametrize("name", ["kix-r-task0-learned", "kix-a-task0-learned"])
def test_the_bundled_learned_agents_are_given_no_declared_knowledge(name) -> None:
    """The bundled learned agents were trained and play with nothing written in about
    what works on what: no precondition masks, no fail-fast on them, no directed walk
    (their exploration knows nothing of keys and doors); their feasibility is learnt."""
    from kix_cli.checkpoint import read_checkpoint_info
    from kix_cli.checkpoints import resolve_checkpoint

    config = read_checkpoint_info(resolve_checkpoint(name))["config"]
    assert config["preset"] == "learned"
    assert config["mask_preconditions"] is False
    assert config["fail_fast_preconditions"] is False
    assert config["explore_mode"] in ("frontier", "revisit")
    assert config["feasibility_head"] is True
