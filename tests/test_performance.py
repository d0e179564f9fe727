"""The faster paths compute exactly what they replace.

Each speed-up of docs/performance.md that claims to be bit-identical is checked here
against the code it replaced (kept below as a reference), on real environments and
fixed seeds. Speed itself is ``kix bench``'s business, never asserted here.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
from kix_registry.manager import discover

from kix_cli.envs.catalog import make_env
from kix_cli.envs.fast_view import FastObservationWrapper
from kix_cli.interaction.draws import ExponentialStream, generator_of
from kix_cli.knowledge.fast_graphs import fast_graphs
from kix_cli.knowledge.graphs import activation_batch
from kix_cli.knowledge.metapolicy import MetaPolicy, MetaPolicyConfig
from kix_cli.knowledge.metapolicy_numpy import NumpyMetaPolicy, Segments, _target_rows
from kix_cli.training import meta_interactions
from tests.compiled_play import tick_stepwise
from tests.test_learning import scaled_meta_policy

# ------------------------------------------------------------- thread counts


def _blas_threads_in_child(env: dict[str, str]) -> tuple[str, str]:
    """(OPENBLAS_NUM_THREADS, OpenBLAS's own thread count) in a fresh ``import kix_cli``."""
    code = (
        "import kix_cli, os, ctypes, glob, numpy\n"
        "libs = glob.glob(os.path.join(os.path.dirname(os.path.dirname(numpy.__file__)),"
        " 'numpy.libs', '*openblas*.so'))\n"
        "get = getattr(ctypes.CDLL(libs[0]), 'scipy_openblas_get_num_threads64_', None)"
        " if libs else None\n"
        "print(os.environ.get('OPENBLAS_NUM_THREADS'), get() if get else 'unknown')\n"
    )
    base = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run(
        [sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    variable, threads = out.stdout.split()
    return variable, threads


def test_importing_kix_limits_openblas_to_one_thread() -> None:
    variable, threads = _blas_threads_in_child({})
    assert variable == "1"
    assert threads in ("1", "unknown")  # "unknown": a numpy without its bundled OpenBLAS


def test_an_explicit_openblas_thread_count_is_kept() -> None:
    variable, threads = _blas_threads_in_child({"OPENBLAS_NUM_THREADS": "2"})
    assert variable == "2"
    assert threads in ("2", "unknown")


def test_a_training_run_builds_its_networks_on_one_thread(tmp_path) -> None:
    """The initial weights do not depend on --threads (nor on the machine's cores)."""
    from kix_cli.learning.config import make_config
    from kix_cli.training import TrainingRun

    before = torch.get_num_threads()
    try:
        weights = []
        for threads in (1, 2):
            torch.set_num_threads(2)
            config = make_config(agent="base", seed=4)
            run = TrainingRun(config, tmp_path / "a.ckpt", threads=threads)
            assert torch.get_num_threads() == 1
            weights.append(run.modules["base"].state_dict())
    finally:
        torch.set_num_threads(before)
    for key, tensor in weights[0].items():
        assert torch.equal(tensor, weights[1][key]), key


# ------------------------------------------------------- the numpy GATv2's sums


@pytest.mark.parametrize("trailing", [(), (1,), (4,), (4, 16)])
def test_segment_sums_are_np_add_at_bit_for_bit(trailing: tuple[int, ...]) -> None:
    rng = np.random.default_rng(len(trailing))
    for _ in range(200):
        n = int(rng.integers(1, 30))
        count = int(rng.integers(0, 200))
        index = rng.integers(0, n, count)
        index[rng.random(count) < 0.3] = 0  # a hub: one long segment
        scale = 10.0 ** rng.uniform(-4, 4, (count, *[1] * len(trailing)))
        values = (rng.standard_normal((count, *trailing)) * scale).astype(np.float32)
        values[rng.random(count) < 0.05] = -0.0
        expected = np.zeros((n, *trailing), dtype=np.float32)
        np.add.at(expected, index, values)
        got = Segments(index, n).sum(values)
        assert got.dtype == expected.dtype
        assert np.array_equal(got, expected)
        assert not np.signbit(got[got == 0]).any()  # no -0.0 where np.add.at has +0.0


def _elu_test_values() -> np.ndarray:
    """Every scale, signed zeros, NaN and the infinities, a stride through all 2**32
    float32 bit patterns, and each side of glibc's ``expm1f`` range boundaries (the
    kernel selects between its ranges' results)."""
    rng = np.random.default_rng(11)
    scale = 10.0 ** rng.uniform(-40, 2, (3000, 1))
    spread = (rng.standard_normal((3000, 16)) * scale).astype(np.float32).ravel()
    edges = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, -1e-45], dtype=np.float32)
    sweep = np.arange(0, 2**32, 4093, dtype=np.uint64).astype(np.uint32)
    bounds = np.array([0x33000000, 0x3EB17218, 0x3F851592, 0x4195B844, 0x42B17218])
    near = (bounds[:, None] + np.arange(-300, 301)).ravel().astype(np.uint32)
    patterns = np.concatenate([sweep, near, near | np.uint32(0x80000000)]).view(np.float32)
    return np.concatenate([edges, spread, patterns])


def _same_bits(got: np.ndarray, expected: np.ndarray) -> bool:
    """Equal bit for bit, any NaN matching any NaN (glibc's and numpy's NaN payloads
    are both ``x + x``, but the test need not depend on it)."""
    nan = np.isnan(expected)
    return bool(
        np.array_equal(np.isnan(got), nan)
        and np.array_equal(got[~nan].view(np.int32), expected[~nan].view(np.int32))
    )


@pytest.mark.skipif(
    platform.libc_ver()[0] != "glibc" or platform.machine() != "x86_64",
    reason="the kernel is glibc's x86-64 expm1f (built without FMA)",
)
def test_compiled_elu_is_glibcs_expm1f_bit_for_bit() -> None:
    """The acting paths' ELU against the C library's own ``expm1f`` (called through
    ctypes) on each negative value, on every machine: numpy's ``np.expm1`` is not the
    reference, since its AVX-512 loops round differently."""
    import ctypes
    import ctypes.util

    from kix_cli.knowledge.numeric import _elu_float32, elu

    libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
    expm1f = libm.expm1f
    expm1f.restype, expm1f.argtypes = ctypes.c_float, [ctypes.c_float]
    x = _elu_test_values()
    negative = np.minimum(x, 0.0)  # -0.0 becomes +0.0, NaN stays NaN
    expected = x.copy()
    todo = ~(x > 0)
    expected[todo] = np.array([expm1f(float(v)) for v in negative[todo]], dtype=np.float32)
    assert _same_bits(elu(x), expected)
    assert not np.signbit(elu(np.array([-0.0], dtype=np.float32))[0])
    out = np.empty_like(x)
    _elu_float32(x, out)
    assert _same_bits(out, expected)


def test_elu_is_numpys_wherever_numpy_calls_the_c_library() -> None:
    """The float32 kernel against ``np.where(x > 0, x, np.expm1(np.minimum(x, 0)))``
    where numpy's ``expm1`` is the C library's (no AVX-512 loops of its own); other
    dtypes go through numpy, and strided arrays give their contiguous copy's bits."""
    from numpy._core._multiarray_umath import __cpu_features__

    from kix_cli.knowledge.numeric import elu, numpy_elu

    x = _elu_test_values()
    wide = x[: 3000 * 16].reshape(3000, 16)
    assert np.array_equal(elu(wide.astype(np.float64)), numpy_elu(wide.astype(np.float64)), True)
    assert np.array_equal(
        elu(wide[:, ::2]).view(np.int32), elu(np.ascontiguousarray(wide[:, ::2])).view(np.int32)
    )
    if platform.libc_ver()[0] != "glibc" or __cpu_features__.get("AVX512_SKX", False):
        pytest.skip("numpy's expm1 here is not glibc's expm1f")
    with np.errstate(invalid="ignore"):
        assert _same_bits(elu(x), numpy_elu(x))


def test_focus_rows_are_np_add_at_bit_for_bit() -> None:
    """``_target_rows`` (the focus readout's rows) as it was with ``np.add.at``, on
    graphs where some have no marked edge and some several."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        nodes, graphs, edges = (
            int(rng.integers(1, 40)),
            int(rng.integers(1, 6)),
            int(rng.integers(0, 80)),
        )
        h = (rng.standard_normal((nodes, 8)) * 10.0 ** rng.uniform(-3, 3, (nodes, 1))).astype(
            np.float32
        )
        edge_index = rng.integers(0, nodes, (2, edges))
        edge_attr = (rng.random((edges, 3)) < 0.3).astype(np.float32)
        batch = np.sort(rng.integers(0, graphs, nodes))
        targets = edge_index[1][edge_attr[:, 1] > 0]
        expected = np.zeros((graphs, 8), dtype=np.float32)
        np.add.at(expected, batch[targets], h[targets])
        got = _target_rows(h, edge_index, edge_attr, batch, graphs, 1)
        assert got.dtype == np.float32
        assert np.array_equal(got, expected)


def _reference_forward(acting: NumpyMetaPolicy, x, edge_index, edge_attr, batch, num_graphs):
    """The numpy GATv2 as it was with ``np.add.at`` (the reference for bit-identity)."""
    w = acting._weights()
    config = acting.config
    heads, dim = config.heads, config.head_dim
    n = x.shape[0]
    src, dst = edge_index[0], edge_index[1]
    attr = edge_attr.astype(np.float32, copy=False)
    if config.relation_features:
        incoming = np.zeros((n, attr.shape[1]), dtype=np.float32)
        outgoing = np.zeros((n, attr.shape[1]), dtype=np.float32)
        np.add.at(incoming, dst, attr)
        np.add.at(outgoing, src, attr)
        x = np.concatenate([x, incoming, outgoing], axis=1)
    keep = src != dst
    src, dst, attr = src[keep], dst[keep], attr[keep]
    counts = np.bincount(dst, minlength=n).astype(np.float32)
    loop_attr = np.zeros((n, attr.shape[1]), dtype=np.float32)
    np.add.at(loop_attr, dst, attr)
    loop_attr /= np.maximum(counts, 1.0)[:, None]
    nodes = np.arange(n)
    src = np.concatenate([src, nodes])
    dst = np.concatenate([dst, nodes])
    attr = np.concatenate([attr, loop_attr])

    def gat(name, x, slope):
        h = (x @ w[f"{name}.lin_l.weight"].T + w[f"{name}.lin_l.bias"]).reshape(n, heads, dim)
        edge = (attr @ w[f"{name}.lin_edge.weight"].T).reshape(-1, heads, dim)
        m = h[src] + h[dst] + edge
        m = np.where(m > 0, m, slope * m)
        score = (m * w[f"{name}.att"].reshape(1, heads, dim)).sum(-1)
        peak = np.full((n, heads), -np.inf, dtype=score.dtype)
        np.maximum.at(peak, dst, score)
        e = np.exp(score - peak[dst])
        total = np.zeros((n, heads), dtype=score.dtype)
        np.add.at(total, dst, e)
        alpha = e / (total[dst] + 1e-16)
        out = np.zeros((n, heads, dim), dtype=h.dtype)
        np.add.at(out, dst, h[src] * alpha[:, :, None])
        return out.reshape(n, heads * dim) + w[f"{name}.bias"]

    from kix_cli.knowledge.numeric import elu  # glibc's expm1f, tested on its own

    module = acting.module
    h = elu(gat("gat1", x.astype(np.float32, copy=False), float(module.gat1.negative_slope)))
    h = elu(gat("gat2", h, float(module.gat2.negative_slope)))
    pooled = np.zeros((num_graphs, h.shape[1]), dtype=h.dtype)
    np.add.at(pooled, batch, h)
    a = np.tanh(pooled @ w["actor.0.weight"].T + w["actor.0.bias"])
    logits = a @ w["actor.2.weight"].T + w["actor.2.bias"]
    c = np.tanh(pooled @ w["critic.0.weight"].T + w["critic.0.bias"])
    values = (c @ w["critic.2.weight"].T + w["critic.2.bias"])[:, 0]
    return logits, values


def _tick_batches(
    env_names: tuple[str, ...], seed: int, steps: int, rng_seed: int, colour_relation: bool = False
):
    """A tick's worth of real activated graphs per step: every environment takes a
    random step, and their activation batches are joined into the forward's arguments
    ``(x, edge_index, edge_attr, batch, num_graphs)``, as the recommender joins them."""
    from kix_cli.knowledge.graphs import with_colour_relation

    envs = [FastObservationWrapper(make_env(env)) for env in env_names]
    observations = [env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]
    rng = np.random.default_rng(rng_seed)
    for _ in range(steps):
        parts = []
        for i, env in enumerate(envs):
            observations[i], *_ = env.step(int(rng.choice([0, 1, 2, 2, 3, 4, 5])))
            graph, types = fast_graphs(observations[i])
            if colour_relation:
                types = with_colour_relation(types, graph.colors)
            parts.append(activation_batch(types, np.arange(graph.num_nodes)))
        offsets = np.cumsum([0, *[b.x.shape[0] for b in parts[:-1]]])
        graph_offsets = np.cumsum([0, *[b.num_graphs for b in parts[:-1]]])
        yield (
            np.concatenate([b.x for b in parts]),
            np.concatenate([b.edge_index + o for b, o in zip(parts, offsets)], 1),
            np.concatenate([b.edge_attr for b in parts]),
            np.concatenate([b.batch + o for b, o in zip(parts, graph_offsets)]),
            sum(b.num_graphs for b in parts),
        )


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("relation_features", [False, True])
def test_numpy_meta_policy_is_its_add_at_version_bit_for_bit(
    relation_features: bool, compiled: bool
) -> None:
    """On a tick's worth of real activated graphs at once (several environments),
    with the layers' compiled kernels and with their numpy operations."""
    policy = scaled_meta_policy(3, relation_features=relation_features)
    acting = NumpyMetaPolicy(policy)
    acting.compiled = compiled
    for args in _tick_batches(("full", "1dlhb", "full"), seed=10, steps=60, rng_seed=7):
        for got, expected in zip(acting(*args), _reference_forward(acting, *args)):
            assert np.array_equal(got, expected)


@pytest.mark.parametrize("head_dim", [5, 8, 12, 20, 37])
def test_the_attention_kernels_sum_as_numpy_for_any_head_width(head_dim: int) -> None:
    """The attention score's sum over a head is numpy's pairwise sum of the row (one
    after another below 8 terms, eight lanes up to 128): head widths on each side
    of the lanes, and ones that leave a remainder after them."""
    policy = scaled_meta_policy(5, relation_features=True, heads=3, head_dim=head_dim)
    acting = NumpyMetaPolicy(policy)
    for args in _tick_batches(("full", "1dlhb"), seed=30, steps=15, rng_seed=11):
        for got, expected in zip(acting(*args), _reference_forward(acting, *args)):
            assert np.array_equal(got, expected)


@pytest.mark.parametrize("colour_relation", [False, True])
def test_compiled_and_numpy_layers_agree_bit_for_bit_with_every_readout(
    colour_relation: bool,
) -> None:
    """The kernels (self-loops, attention, aggregation, focus rows) against the numpy
    operations, with relation features, the focus readout and the feasibility head,
    on real activated graphs of several environments at once."""
    from kix_cli.knowledge.metapolicy import edge_width

    policy = scaled_meta_policy(
        4,
        relation_features=True,
        focus_readout=True,
        activation_score=True,
        feasibility_head=True,
        colour_relation=colour_relation,
        edge_features=edge_width(colour_relation),
    )
    compiled, plain = NumpyMetaPolicy(policy), NumpyMetaPolicy(policy)
    plain.compiled = False
    batches = _tick_batches(
        ("full", "1dlhb"), seed=20, steps=40, rng_seed=9, colour_relation=colour_relation
    )
    for args in batches:
        for got, expected in zip(compiled(*args), plain(*args)):
            assert np.array_equal(got, expected)


# ------------------------------------------------------- the recommender's cache


def test_the_score_cache_sees_a_change_to_any_parameter() -> None:
    """The cached parameter list is the module's, so every in-place write (any
    parameter's, the last one's too) still empties the cache."""
    from kix_cli.interaction.recommender import Recommender

    names = meta_interactions(discover(), "kix-r")
    torch.manual_seed(5)
    policy = MetaPolicy(MetaPolicyConfig(interactions=names))
    registry = discover()
    recommender = Recommender.for_skills(policy, {n: registry.get(n).skill for n in names})
    assert [id(p) for p in recommender._params] == [id(p) for p in policy.parameters()]
    env = FastObservationWrapper(make_env("full"))
    obs, _ = env.reset(seed=3)
    graphs = [fast_graphs(obs)]
    first = recommender.recommend(graphs, torch.Generator().manual_seed(1), greedy=True)
    assert first[0] is not None and len(recommender._cache) == 1
    version = recommender._cache_version
    with torch.no_grad():
        list(policy.parameters())[-1].add_(1.0)  # the critic's last bias
    again = recommender.recommend(graphs, torch.Generator().manual_seed(1), greedy=True)
    assert recommender._cache_version != version
    assert again[0] is not None and again[0].value != first[0].value


def _uncached_decision(recommender, graphs, mask, noise, greedy):
    """(choice, interaction, logprob, value, feasibility) as ``recommend`` computed
    them before decision tables: every torch operation on every decision."""
    from kix_cli.interaction.recommender import score_key

    instance, types = graphs
    candidates = recommender.candidates(instance)
    key = score_key(types, candidates)
    logits, values = recommender._cache[key]
    torch_mask = torch.from_numpy(mask)
    log_object, log_interaction = recommender._distributions(logits, values, torch_mask)
    object_probs = log_object.exp()
    value = float((object_probs * values).sum())
    if greedy:
        k = int(object_probs.argmax())
        p = int(log_interaction[k].argmax())
    else:
        k = int(np.argmax(object_probs.numpy() / noise[0]))
        p = int(np.argmax(log_interaction[k].exp().numpy() / noise[1]))
    n = mask.shape[1]
    feasible = float(torch.sigmoid(logits[k, n + 1 + p])) if recommender._feasibility else None
    return k, p, float(log_object[k] + log_interaction[k, p]), value, feasible


def _assert_uncached(recommender, decision, graphs, seed, greedy, feasibility_head) -> None:
    """``decision`` (drawn with a generator seeded ``seed``) is the one every torch
    operation would draw from the same noise."""
    from kix_cli.interaction.recommender import exponential_noise

    mask = decision.mask
    noise = exponential_noise([mask.shape], [torch.Generator().manual_seed(seed)])[0]
    expected = _uncached_decision(recommender, graphs, mask, noise, greedy)
    feasible = decision.feasibility if feasibility_head else None
    got = (decision.choice, decision.interaction, decision.logprob, decision.value, feasible)
    assert got == expected


@pytest.mark.parametrize("feasibility_head", [False, True])
def test_decision_tables_give_the_uncached_decisions_bit_for_bit(feasibility_head: bool) -> None:
    """Decisions drawn from cached tables (the same room seen again, one mask ruling a
    candidate out) equal those every torch operation would draw, to the last bit."""
    from kix_cli.interaction.recommender import Recommender

    names = meta_interactions(discover(), "kix-r")
    torch.manual_seed(4)
    config = MetaPolicyConfig(
        interactions=names, activation_score=feasibility_head, feasibility_head=feasibility_head
    )
    policy = MetaPolicy(config)
    registry = discover()
    recommender = Recommender.for_skills(policy, {n: registry.get(n).skill for n in names})
    env = FastObservationWrapper(make_env("full"))
    obs, _ = env.reset(seed=8)
    rng = np.random.default_rng(8)
    decisions = 0
    for step in range(120):
        obs, *_ = env.step(int(rng.choice([0, 1, 2, 2, 3, 4, 5])))
        graphs = fast_graphs(obs)
        candidates = recommender.candidates(graphs[0])
        allowed = np.ones(len(candidates), dtype=bool)
        if step % 3 == 0 and len(candidates) > 1:
            allowed[-1] = False  # the same graphs under another mask
        greedy = step % 5 == 0
        seed = 100 + step
        got = recommender.recommend(
            [graphs], [torch.Generator().manual_seed(seed)], greedy=greedy, allowed=[allowed]
        )[0]
        if got is None:
            continue
        _assert_uncached(recommender, got, graphs, seed, greedy, feasibility_head)
        decisions += 1
    assert decisions > 60
    assert len(recommender._tables) < decisions  # tables were reused, not only built


@pytest.mark.parametrize(
    ("activation_score", "feasibility_head"), [(False, False), (True, False), (True, True)]
)
def test_a_rounds_decision_tables_built_together_are_the_uncached_ones(
    activation_score: bool, feasibility_head: bool
) -> None:
    """Many environments deciding in one round: the tables built in one pass over all
    their decisions (repeats and another mask on the same graphs among them) give
    the decisions every torch operation would, to the last bit."""
    from kix_cli.interaction.recommender import Recommender

    names = meta_interactions(discover(), "kix-r")
    torch.manual_seed(5)
    config = MetaPolicyConfig(
        interactions=names, activation_score=activation_score, feasibility_head=feasibility_head
    )
    registry = discover()
    recommender = Recommender.for_skills(
        MetaPolicy(config), {n: registry.get(n).skill for n in names}, temperature=0.7
    )
    built = []
    build_tables = recommender._build_tables
    recommender._build_tables = lambda *args: built.append(len(args[0])) or build_tables(*args)
    env = FastObservationWrapper(make_env("full"))
    obs, _ = env.reset(seed=9)
    rng = np.random.default_rng(9)
    seen = []
    for _ in range(90):
        obs, *_ = env.step(int(rng.choice([0, 1, 2, 2, 3, 4, 5])))
        seen.append(fast_graphs(obs))
    decisions = 0
    for start in range(0, 90, 9):
        graphs = seen[start : start + 9] + seen[start : start + 2]  # two repeated
        allowed = [np.ones(len(recommender.candidates(g)), dtype=bool) for g, _ in graphs]
        if len(allowed[-1]) > 1:
            allowed[-1][0] = False  # the same graphs under another mask
        seeds = [1000 * start + j for j in range(len(graphs))]
        got = recommender.recommend(
            graphs, [torch.Generator().manual_seed(s) for s in seeds], allowed=allowed
        )
        for decision, graph, seed in zip(got, graphs, seeds):
            if decision is None:
                continue
            _assert_uncached(recommender, decision, graph, seed, False, feasibility_head)
            decisions += 1
    assert decisions > 60
    # built together, several to a pass, except with the feasibility head
    assert (max(built, default=0) > 3) != feasibility_head


def test_full_decision_tables_are_dropped_without_the_scores(monkeypatch) -> None:
    """Past their own limit the tables are emptied and rebuilt; the score cache,
    which costs forward passes to refill, stays."""
    from kix_cli.interaction import recommender as module

    names = meta_interactions(discover(), "kix-r")
    torch.manual_seed(6)
    policy = MetaPolicy(MetaPolicyConfig(interactions=names))
    registry = discover()
    recommender = module.Recommender.for_skills(policy, {n: registry.get(n).skill for n in names})
    built = []
    build_tables = recommender._build_tables
    recommender._build_tables = lambda *args: built.append(len(args[0])) or build_tables(*args)
    env = FastObservationWrapper(make_env("full"))
    obs, _ = env.reset(seed=9)
    graphs = [fast_graphs(obs)]
    first = recommender.recommend(graphs, [torch.Generator().manual_seed(2)])
    scores = dict(recommender._cache)
    (table,) = recommender._tables.values()
    monkeypatch.setattr(module, "_TABLE_LIMIT", 0)
    again = recommender.recommend(graphs, [torch.Generator().manual_seed(2)])
    fields = [(d.choice, d.interaction, d.logprob, d.value) for d in (*first, *again)]
    assert first[0] is not None and fields[0] == fields[1]
    assert recommender._cache.keys() == scores.keys()
    assert all(recommender._cache[k] is scores[k] for k in scores)
    (rebuilt,) = recommender._tables.values()  # emptied, then this decision's rebuilt
    assert rebuilt is not table


# ------------------------------------------------------ skill action sampling


def _multinomial_actions(runner, groups, logits):
    """The skill groups' actions as the runner drew them before: one
    ``torch.multinomial`` per group (or per row with episode generators)."""
    out = []
    for indices, group in zip(groups, logits):
        scores = torch.from_numpy(group)
        if runner.greedy:
            out.append(scores.argmax(-1).numpy())
            continue
        probs = scores.softmax(-1)
        if runner.per_episode:
            rows = [
                torch.multinomial(probs[row], 1, generator=generator_of(runner.generators[i]))
                for row, i in enumerate(indices)
            ]
            out.append(torch.cat(rows).numpy())
        else:
            out.append(torch.multinomial(probs, 1, generator=runner.generator).squeeze(-1).numpy())
    return out


def _played(runner, ticks: int) -> list:
    """Every step a runner asks for, and every transition's and segment's numbers."""
    played: list = []
    for _ in range(ticks):
        result, pairs = tick_stepwise(runner)
        played += pairs
        played += [(i, t.decision.logprob, t.reward, t.steps) for i, t in result.transitions]
        played += [(s.env, s.skill, tuple(s.actions), tuple(s.logprobs)) for s in result.segments]
    return played


@pytest.mark.parametrize("per_episode", [False, True])
def test_skill_actions_are_torch_multinomials_draws(per_episode: bool) -> None:
    """The bundled KIX-R on Task 0, four environments, as evaluation (episode
    generators) and as training (one generator, segments recorded) run it."""
    from kix_cli.agent import KixAgent
    from kix_cli.checkpoint import load_checkpoint
    from kix_cli.checkpoints import resolve_checkpoint
    from kix_cli.envs.catalog import make_task_envs

    agent = KixAgent.from_checkpoint(load_checkpoint(resolve_checkpoint("kix-r-task0")))
    runs = []
    for reference in (False, True):
        envs = make_task_envs(agent.config.env, 4, False)
        seeds = iter(range(500, 600)) if per_episode else None
        runner = agent.runner(envs, 7, episode_seeds=seeds, record_segments=lambda name: True)
        if reference:
            runner._skill_actions = types.MethodType(_multinomial_actions, runner)
        runs.append(_played(runner, 150))
    assert len(runs[0]) > 500
    assert runs[0] == runs[1]


# ------------------------------------------------------- InteractionState


def _reference_info(obj):
    """ObjectInfo.of as it was: a new description every time."""
    from kix_registry import ObjectInfo

    if obj is None:
        return None
    state = "none"
    if obj.type == "door":
        state = "open" if obj.is_open else ("locked" if obj.is_locked else "closed")
    contains = _reference_info(getattr(obj, "contains", None)) if obj.type == "box" else None
    return ObjectInfo(type=obj.type, color=obj.color, state=state, contains=contains)


def _reference_state(env, target, previous=None) -> dict:
    """The fields InteractionState.from_env gave as it was, through Grid.get
    (``previous`` is the reference's last snapshot of ``target``)."""
    vectors = ((1, 0), (0, 1), (-1, 0), (0, -1))
    base = env.unwrapped
    grid = base.grid
    ax, ay = (int(v) for v in base.agent_pos)
    direction = int(base.agent_dir)
    fx, fy = ax + vectors[direction][0], ay + vectors[direction][1]
    front = grid.get(fx, fy) if 0 <= fx < grid.width and 0 <= fy < grid.height else None
    target_pos = None
    known = getattr(target, "cur_pos", None)
    if (
        known is not None
        and 0 <= known[0] < grid.width
        and 0 <= known[1] < grid.height
        and grid.get(int(known[0]), int(known[1])) is target
    ):
        target_pos = (int(known[0]), int(known[1]))
    for index, obj in enumerate(grid.grid if target_pos is None else ()):
        if obj is target:
            target_pos = (index % grid.width, index // grid.width)
            break
    cell_pos = target_pos if target_pos is not None else (previous or {}).get("cell_pos")
    cell = _reference_info(grid.get(*cell_pos)) if cell_pos is not None else None
    around = [(fx + dx, fy + dy) for dx, dy in vectors]
    neighbours = [grid.get(x, y) for x, y in around if 0 <= x < grid.width and 0 <= y < grid.height]
    return {
        "agent_pos": (ax, ay),
        "agent_dir": direction,
        "front_pos": (fx, fy),
        "front": _reference_info(front),
        "carrying": _reference_info(base.carrying),
        "target": _reference_info(target),
        "target_pos": target_pos,
        "target_carried": base.carrying is target and target is not None,
        "target_in_front": front is target and target is not None,
        "cell_pos": cell_pos,
        "cell": cell,
        "front_next_to_door": any(n is not None and n.type == "door" for n in neighbours),
    }


def _interaction_states_match(steps: int) -> int:
    """Random play on every environment; every object's snapshot, chained through
    ``previous`` as a skill's are, equals the reference's. Returns the snapshots."""
    from kix_registry import InteractionState

    from kix_cli.envs.catalog import ENVS

    checked = 0
    for n, spec in enumerate(ENVS):
        env = make_env(spec.name)
        env.reset(seed=n)
        rng = np.random.default_rng(n)
        objects = [o for o in env.unwrapped.grid.grid if o is not None and o.type != "wall"]
        previous: dict[int, tuple] = {}
        for step in range(steps):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(0, 6)))
            if terminated or truncated:
                env.reset(seed=n + 1000 * step)
                objects = [o for o in env.unwrapped.grid.grid if o is not None and o.type != "wall"]
                previous = {}
            for target in objects:
                new_before, old_before = previous.get(id(target), (None, None))
                new = InteractionState.from_env(env, target, previous=new_before)
                old = _reference_state(env, target, previous=old_before)
                assert new == InteractionState(**old), (spec.name, step)
                previous[id(target)] = (new, old)
                checked += 1
    return checked


def test_interaction_state_is_the_reference_snapshot() -> None:
    assert _interaction_states_match(300) > 10_000


@pytest.mark.slow
def test_interaction_state_is_the_reference_snapshot_long() -> None:
    assert _interaction_states_match(5000) > 100_000


@pytest.mark.parametrize("per_episode", [False, True])
@pytest.mark.parametrize("dtypes", [("float32",), ("float64",), ("float32", "float64")])
def test_skill_actions_match_multinomial_for_any_logits_dtype(per_episode, dtypes) -> None:
    """A plugin's torch policy may act in float64: the draws follow its dtype too. The
    runner's episode generators are streams drawn a block ahead (as the runner has
    them); the reference draws from plain generators, tick after tick, across blocks."""
    from kix_cli.execution.runner import KixRunner

    def runner(seed: int, streams: bool):
        state = types.SimpleNamespace(greedy=False, per_episode=per_episode)
        state.generator = torch.Generator().manual_seed(seed)
        state.generators = [torch.Generator().manual_seed(seed + i) for i in range(12)]
        if streams:
            state.generators = [ExponentialStream(g) for g in state.generators]
        return state

    rng = np.random.default_rng(len(dtypes))
    for seed in range(30):
        ours, theirs = runner(seed, streams=True), runner(seed, streams=False)
        for _ in range(8):  # 8 ticks of up to 84 draws: past a 256-draw block
            groups = [[0, 1, 2], [3, 4, 5, 6], [7, 8, 9, 10, 11]][: int(rng.integers(1, 4))]
            logits = [
                (rng.standard_normal((len(g), 7)) * rng.uniform(0.1, 20)).astype(
                    dtypes[k % len(dtypes)]
                )
                for k, g in enumerate(groups)
            ]
            got = KixRunner._skill_actions(ours, groups, logits)
            expected = _multinomial_actions(theirs, groups, logits)
            assert all(np.array_equal(a, b) for a, b in zip(got, expected))
        assert torch.equal(ours.generator.get_state(), theirs.generator.get_state())
        for stream, plain in zip(ours.generators, theirs.generators):
            assert torch.equal(generator_of(stream).get_state(), plain.get_state())
