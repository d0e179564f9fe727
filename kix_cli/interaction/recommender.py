"""The recommender Upsilon: which visible object to activate, and for which interaction.

For every candidate object of the instance graph G_I it adds the ``activated``
relation agent -> object to the type graph G_K, and scores all candidates of all
environments in one batched forward pass of the meta-policy. Each activated graph
gets an activation score (by default an extra actor output; with
``activation_score=False`` the critic's value, as the paper words it); the object is
sampled from a softmax over the candidates' scores (divided by ``temperature``), and
the interaction from that object's actor distribution, masked to the skills that
apply to it.

The PPO ratio uses the joint probability p(object) * p(interaction | object). The
state value the meta level bootstraps from is the expected activation value
sum_k p(k) V_k; the value loss trains the chosen object's V_k towards the return.

Masking: an interaction applies to a candidate when the object's type is in the
skill's ``applies_to`` and the candidate respects the skill's ``carried`` rule
(``drop`` targets only the carried object, the other built-ins only objects in the
grid). With ``requires`` given, a skill's declared preconditions must also visibly
hold (``pickup`` needs empty hands, ``open`` a closed unlocked door, ``open-with-key``
a locked door and a carried key of its colour). :meth:`Recommender.preconditions_hold`
checks them for one decision whether or not they mask (the runner's fail-fast). A
candidate to which nothing applies is never chosen. With no candidate at all,
:meth:`Recommender.recommend` returns ``None`` for that environment and the caller
explores (see :mod:`kix_cli.execution.runner`).

The uniform meta-policy (``uniform=True``, the control of every results table): the
same masks, but the (object, interaction) pair is drawn uniformly from the pairs they
allow, whatever the network says. What an agent solves this way is what its masks,
helpers and skills solve without any learnt knowledge.

The explore option (not in the paper): when the meta-policy's interaction list ends
with :data:`EXPLORE`, the agent node itself is one more candidate, to which only
``explore`` applies (its activated graph has an ``activated`` self-loop on the
agent). Choosing it makes the runner take one exploration step, so the meta level
can look for an object it does not see (a door behind the agent) instead of having
to act on what it sees.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from kix_cli.interaction.draws import (
    ExponentialStream,
    exponential,
    exponential_each,
    generator_of,
)
from kix_cli.knowledge.graphs import (
    NODE_TYPES,
    STATES,
    GraphBatch,
    InstanceGraph,
    TypeGraph,
    activation_batches,
)
from kix_cli.knowledge.metapolicy import MetaPolicy
from kix_cli.knowledge.metapolicy_numpy import NumpyMetaPolicy
from kix_cli.knowledge.metapolicy_numpy import compatible as numpy_compatible

_NEG = -1e9

_CACHE_LIMIT = 100_000  # scored type graphs kept between weight changes
_TABLE_LIMIT = 20_000  # decision tables kept (about 1.5 kB each)

#: The meta level's built-in explore option: one exploration step, no skill.
EXPLORE = "explore"

#: One generator for all decisions, or one per decision (per-episode randomness).
Generators = torch.Generator | ExponentialStream | Sequence[torch.Generator | ExponentialStream]


@dataclass(frozen=True)
class Decision:
    """One recommendation, with what PPO needs to re-evaluate it later."""

    type_graph: TypeGraph
    candidates: np.ndarray  # (K,) node indices of the candidates
    mask: np.ndarray  # (K, P) bool: which interactions apply to each candidate
    choice: int  # index into candidates
    interaction: int  # index into the interaction types
    logprob: float  # log p(object) + log p(interaction | object) when sampled
    value: float  # sum_k p(k) V_k: the state value
    target_node: int  # the chosen node of G_I
    target_id: int  # the chosen object's identity
    # The feasibility head's chance that the chosen interaction succeeds (nan: none).
    feasibility: float = float("nan")


class _DecisionTable:
    """What sampling one decision reads, for one (activated graphs, mask) pair: the
    distributions of :meth:`Recommender._distributions` and the numbers drawn from
    them, each computed by the same torch operations as before, once.

    With fixed weights decisions repeat (the same room, the same candidates, the
    same mask: about one in four of an evaluation's), and each repeat then skips a
    dozen torch operations on few-element tensors. Rows are filled on first use,
    with the very operation on the very row the uncached path ran, so a cached
    decision is bit for bit the uncached one."""

    __slots__ = (
        "log_object",
        "log_interaction",
        "object_probs",
        "_probs",
        "_values",
        "_value",
        "_rows",
        "_log_object",
        "_log_interaction",
    )

    def __init__(
        self, log_object: torch.Tensor, log_interaction: torch.Tensor, values: torch.Tensor
    ) -> None:
        self.log_object = log_object
        self.log_interaction = log_interaction
        self._probs = log_object.exp()
        self.object_probs = self._probs.numpy()
        self._values = values
        self._value: float | None = None
        self._rows: dict[int, np.ndarray] = {}
        # numpy views for logprob: a float32 sum of two numpy scalars rounds as the
        # torch one does, without two tensor indexings and a tensor add
        self._log_object = log_object.numpy()
        self._log_interaction = log_interaction.numpy()

    @property
    def value(self) -> float:
        """The expected activation value sum_k p(k) V_k (on first use: an evaluation
        never asks)."""
        if self._value is None:
            self._value = float((self._probs * self._values).sum())
        return self._value

    def interaction_probs(self, k: int) -> np.ndarray:
        """(P,) p(interaction | candidate k)."""
        row = self._rows.get(k)
        if row is None:
            row = self._rows[k] = self.log_interaction[k].exp().numpy()
        return row

    def logprob(self, k: int, p: int) -> float:
        return float(self._log_object[k] + self._log_interaction[k, p])


class Recommender:
    """Scores activated type graphs with a :class:`MetaPolicy` and samples decisions."""

    def __init__(
        self,
        policy: MetaPolicy,
        applies_to: Sequence[Sequence[str]],
        carried_rules: Sequence[str],
        temperature: float = 1.0,
        requires: Sequence[Sequence[str]] | None = None,
        preconditions: Sequence[Sequence[str]] | None = None,
        uniform: bool = False,
    ) -> None:
        interactions = policy.config.interactions
        # Draw every decision uniformly among the pairs the masks allow (the control).
        self.uniform = uniform
        self.explore = bool(interactions) and interactions[-1] == EXPLORE
        if preconditions is None:
            preconditions = requires if requires is not None else [()] * len(applies_to)
        if self.explore:
            # explore applies to the agent node alone, and to nothing else
            applies_to = [*applies_to, ("agent",)]
            carried_rules = [*carried_rules, "no"]
            requires = [*requires, ()] if requires is not None else None
            preconditions = [*preconditions, ()]
        if len(applies_to) != len(interactions):
            raise ValueError("one applies_to entry per interaction type is needed")
        self.policy = policy
        self._feasibility = bool(policy.config.feasibility_head)
        self._feasibility_on_objects = bool(policy.config.feasibility_object_bias)
        self.temperature = float(temperature)
        n_types = len(NODE_TYPES)
        # (node type, interaction) -> applicable by type; carried rules per interaction.
        self._by_type = np.zeros((n_types, len(applies_to)), dtype=bool)
        for p, types in enumerate(applies_to):
            for t in types:
                self._by_type[NODE_TYPES.index(t), p] = True
        # Preconditions per interaction (None: not checked, as the paper's agent).
        self._requires = [tuple(r) for r in requires] if requires is not None else None
        # The declared preconditions, for preconditions_hold whether or not they mask.
        self._preconditions = [tuple(r) for r in preconditions]
        rules = np.asarray(carried_rules)
        self._carried_ok = np.isin(rules, ("only", "any"))
        self._grid_ok = np.isin(rules, ("no", "any"))
        self._cache: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}
        # (score key, mask) -> the decision's distributions; emptied with _cache.
        self._tables: dict[tuple[bytes, bytes], _DecisionTable] = {}
        self._cache_version: tuple[int, ...] | None = None
        # The Parameter objects stay the same for the module's life (optimiser steps and
        # load_state_dict change their data, not them): walking
        # policy.parameters() for every decision's version check cost 20x more.
        self._params = list(policy.parameters())
        # Acting scores graphs in numpy (the same function, a few times faster on the
        # small batches of a decision); PPO's re-evaluation uses the torch module.
        self._acting = NumpyMetaPolicy(policy) if numpy_compatible(policy) else None

    @classmethod
    def for_skills(
        cls,
        policy: MetaPolicy,
        skills: Mapping[str, Any],
        temperature: float = 1.0,
        mask_preconditions: bool = False,
        uniform: bool = False,
    ) -> Recommender:
        """A recommender over the policy's interactions, with their skills' rules
        (``uniform``: the uniform meta-policy over the same masks)."""
        chosen = [skills[name] for name in policy.config.interactions if name != EXPLORE]
        return cls(
            policy,
            [s.applies_to for s in chosen],
            [s.carried for s in chosen],
            temperature=temperature,
            requires=[s.requires for s in chosen] if mask_preconditions else None,
            preconditions=[s.requires for s in chosen],
            uniform=uniform,
        )

    def candidates(self, graph: InstanceGraph) -> np.ndarray:
        """Node indices that may be activated: the objects, and the agent for explore."""
        if self.explore:
            return np.arange(graph.num_nodes, dtype=np.int64)
        return graph.candidates

    def _decides(self, mask: np.ndarray) -> bool:
        """Some object has an applicable interaction (explore alone is no decision:
        with nothing else to do, the runner explores without asking)."""
        objects = mask[1:] if self.explore else mask
        return bool(objects.size and objects.any())

    def mask(self, graph: InstanceGraph) -> np.ndarray:
        """(K, P) applicability of each interaction to each candidate of ``graph``."""
        return self.masks([graph])[0]

    def masks(self, graphs: Sequence[InstanceGraph]) -> list[np.ndarray]:
        """:meth:`mask` of each graph, computed over all their candidates at once
        (views into one array): the type and carried rules, the declared
        preconditions when they mask, and a remembered object's only option, looking."""
        if not graphs:
            return []
        first = 0 if self.explore else 1  # candidates are nodes first..N-1
        nodes = np.array([g.num_nodes for g in graphs], dtype=np.int64)
        counts = np.maximum(nodes - first, 0)
        offsets = np.cumsum(nodes) - nodes
        owner = np.repeat(np.arange(len(graphs)), counts)
        # each candidate's node index into the concatenated graphs
        rows = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
        rows += np.repeat(offsets, counts) + first
        types = np.concatenate([g.types for g in graphs])
        carried = np.array(
            [-1 if g.carried is None else g.carried + o for g, o in zip(graphs, offsets)],
            dtype=np.int64,
        )
        is_carried = rows == carried[owner]
        mask = self._by_type[types[rows]]
        mask &= np.where(is_carried[:, None], self._carried_ok, self._grid_ok)
        if self._requires is not None and any(self._requires):
            colors = np.concatenate([g.colors for g in graphs])
            states = np.concatenate([g.states for g in graphs])
            holding = carried >= 0
            held = carried[holding]
            key_colour = np.full(len(graphs), -1, dtype=np.int64)
            is_key = types[held] == _KEY
            key_colour[np.flatnonzero(holding)[is_key]] = colors[held[is_key]]
            for p, needs in enumerate(self._requires):
                if needs:
                    mask[:, p] &= _holds_rows(
                        needs, holding[owner], key_colour[owner], colors[rows], states[rows]
                    )
        if any(g.remembered is not None for g in graphs):
            remembered = np.concatenate(
                [
                    np.zeros(g.num_nodes, dtype=bool) if g.remembered is None else g.remembered
                    for g in graphs
                ]
            )[rows]
            # A remembered object out of view: the only thing to do is go and look.
            mask[remembered] = False
            if self.explore:
                mask[remembered, -1] = True
        return np.split(mask, np.cumsum(counts)[:-1])

    def preconditions_hold(self, graph: InstanceGraph, node: int, interaction: int) -> bool:
        """Do the declared preconditions of ``interaction`` visibly hold for ``node``?"""
        needs = self._preconditions[interaction]
        return not needs or bool(_holds(graph, np.array([node]), needs)[0])

    def _scores(
        self,
        graphs: Sequence[TypeGraph],
        candidates: Sequence[np.ndarray],
        acting: bool = False,
        batches: Sequence[GraphBatch] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        """Logits (sum K, P) and values (sum K,) of every activated graph, in one pass
        (``acting``: without gradients, in numpy when the network allows). ``batches``
        are the graphs' :func:`activation_batch` when the caller has them already."""
        if batches is None:
            batch, sizes = activation_batches(graphs, candidates)
            return self._forward(
                batch.x, batch.edge_index, batch.edge_attr, batch.batch, sizes, acting
            )
        x = np.concatenate([b.x for b in batches])
        sizes = [b.num_graphs for b in batches]
        node_counts = [b.x.shape[0] for b in batches]
        node_offsets = np.cumsum([0, *node_counts[:-1]])
        graph_offsets = np.cumsum([0, *sizes[:-1]])
        edge_index = np.concatenate([b.edge_index + o for b, o in zip(batches, node_offsets)], 1)
        edge_attr = np.concatenate([b.edge_attr for b in batches])
        batch = np.concatenate([b.batch + o for b, o in zip(batches, graph_offsets)])
        return self._forward(x, edge_index, edge_attr, batch, sizes, acting)

    def _forward(
        self,
        x: np.ndarray,
        edge_index: np.ndarray,
        edge_attr: np.ndarray,
        batch: np.ndarray,
        sizes: list[int],
        acting: bool,
    ) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        if acting and self._acting is not None:
            logits_np, values_np = self._acting(x, edge_index, edge_attr, batch, int(sum(sizes)))
            return torch.from_numpy(logits_np), torch.from_numpy(values_np), sizes
        logits, values = self.policy(
            torch.from_numpy(x),
            torch.from_numpy(edge_index),
            torch.from_numpy(edge_attr),
            torch.from_numpy(batch),
            int(sum(sizes)),
        )
        return logits, values, sizes

    def _heads(
        self, logits: torch.Tensor, values: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(object scores (K,), interaction logits (K, P)) of the candidates, with the
        feasibility head's log-chances added when the policy has one: log p(success)
        to each interaction, and (``feasibility_object_bias``) the best applicable
        one's to its object's score."""
        n = mask.shape[1]
        scores = logits[:, n] if logits.shape[1] > n else values
        scores = scores / self.temperature
        interaction = logits[:, :n]
        if self._feasibility:
            bias = feasibility_bias(logits, n, self.explore)
            interaction = interaction + bias
            if self._feasibility_on_objects:
                scores = scores + torch.where(mask, bias, _NEG).amax(dim=1)
        return scores, interaction

    def _distributions(
        self, logits: torch.Tensor, values: torch.Tensor, mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Log p(object) (K,) and log p(interaction | object) (K, P) for one decision."""
        usable = mask.any(dim=1)
        scores, logits = self._heads(logits, values, mask)
        object_logits = torch.where(usable, scores, torch.full_like(scores, _NEG))
        log_object = torch.log_softmax(object_logits, dim=0)
        masked = torch.where(mask, logits, torch.full_like(logits, _NEG))
        log_interaction = torch.log_softmax(masked, dim=1)
        return log_object, log_interaction

    @torch.no_grad()
    def recommend(
        self,
        graphs: Sequence[tuple[InstanceGraph, TypeGraph]],
        generator: Generators,
        greedy: bool = False,
        allowed: Sequence[np.ndarray | None] | None = None,
        values: bool = True,
    ) -> list[Decision | None]:
        """One decision per environment (``None`` where no candidate applies).

        ``generator`` may be one generator per environment (per-episode randomness,
        so a decision does not depend on which other environments are deciding),
        each a torch generator or an :class:`ExponentialStream` of one.
        ``allowed`` may rule candidates out per environment: a (K,) bool over
        :meth:`candidates` (the runner's affordances from the agent's own map).
        ``values=False`` leaves each decision's state value (what PPO bootstraps
        from) uncomputed, ``nan``: for an evaluation, which learns nothing from it.
        """
        own = not isinstance(generator, (torch.Generator, ExponentialStream))
        masks = self.masks([g for g, _ in graphs])
        if allowed is not None:
            masks = [m if a is None else m & a[:, None] for m, a in zip(masks, allowed)]
        active = [i for i, m in enumerate(masks) if self._decides(m)]
        candidates = [self.candidates(g) for g, _ in graphs]
        decisions: list[Decision | None] = [None] * len(graphs)
        if not active:
            return decisions
        if self.uniform:
            rngs = [generator[i] for i in active] if own else [generator] * len(active)
            for i, rng in zip(active, rngs):
                decisions[i] = self._uniform_decision(graphs[i], candidates[i], masks[i], rng)
            return decisions
        keys = [score_key(graphs[i][1], candidates[i]) for i in active]
        scored = self._cached_scores(
            [graphs[i][1] for i in active], [candidates[i] for i in active], keys
        )
        noise: list[tuple[np.ndarray, np.ndarray]] = []
        if not greedy:
            sizes = [(len(candidates[i]), masks[i].shape[1]) for i in active]
            rngs = [generator[i] for i in active] if own else generator
            noise = exponential_noise(sizes, rngs)
        tables = self._tables_for(keys, [masks[i] for i in active], scored)
        for j, (i, (logits, _)) in enumerate(zip(active, scored)):
            instance, types = graphs[i]
            table = tables[j]
            object_probs = table.object_probs
            if greedy:
                k = int(object_probs.argmax())
                p = int(table.log_interaction[k].argmax())
            else:  # torch.multinomial's draws, from noise drawn for all decisions at once
                object_noise, interaction_noise = noise[j]
                k = int(np.argmax(object_probs / object_noise))
                p = int(np.argmax(table.interaction_probs(k) / interaction_noise))
            node = int(candidates[i][k])
            n = masks[i].shape[1]
            feasible = float(torch.sigmoid(logits[k, n + 1 + p])) if self._feasibility else np.nan
            decisions[i] = Decision(
                type_graph=types,
                candidates=candidates[i],
                mask=masks[i],
                choice=k,
                interaction=p,
                logprob=table.logprob(k, p),
                value=table.value if values else np.nan,
                target_node=node,
                target_id=int(instance.ids[node]),
                feasibility=feasible,
            )
        return decisions

    def _tables_for(
        self,
        keys: Sequence[bytes],
        masks: Sequence[np.ndarray],
        scored: Sequence[tuple[torch.Tensor, torch.Tensor]],
    ) -> list[_DecisionTable]:
        """Each decision's table (:meth:`_table`), those not kept built together: the
        masks, heads and interaction softmaxes of all of them in one pass (row-wise
        operations, so each row is what its own decision's pass gives), the object
        softmax per decision. With the feasibility head, whose log-sigmoid is not
        promised to round alike at every position of a tensor, one by one."""
        table_keys = [(key, mask.tobytes()) for key, mask in zip(keys, masks)]
        missing: dict[tuple[bytes, bytes], int] = {}
        for j, table_key in enumerate(table_keys):
            if table_key not in self._tables and table_key not in missing:
                missing[table_key] = j
        if len(missing) == 1 or (missing and self._feasibility):
            for j in missing.values():
                self._table(keys[j], masks[j], *scored[j])
        elif missing:
            rows = list(missing.values())
            built = self._build_tables([masks[j] for j in rows], [scored[j] for j in rows])
            self._tables.update(zip(missing, built))
        return [self._tables[table_key] for table_key in table_keys]

    def _build_tables(
        self, masks: Sequence[np.ndarray], scored: Sequence[tuple[torch.Tensor, torch.Tensor]]
    ) -> list[_DecisionTable]:
        """:meth:`_distributions` of many decisions at once (no feasibility head)."""
        logits = torch.cat([s[0] for s in scored])
        values = torch.cat([s[1] for s in scored])
        mask = torch.from_numpy(np.concatenate(masks))
        usable = mask.any(dim=1)
        scores, interaction = self._heads(logits, values, mask)
        object_logits = torch.where(usable, scores, torch.full_like(scores, _NEG))
        masked = torch.where(mask, interaction, torch.full_like(interaction, _NEG))
        log_interaction = torch.log_softmax(masked, dim=1)
        tables = []
        start = 0
        for m in masks:
            end = start + m.shape[0]
            log_object = torch.log_softmax(object_logits[start:end], dim=0)
            tables.append(_DecisionTable(log_object, log_interaction[start:end], values[start:end]))
            start = end
        return tables

    def _table(
        self, key: bytes, mask: np.ndarray, logits: torch.Tensor, values: torch.Tensor
    ) -> _DecisionTable:
        """The decision table of these scores under ``mask``, built on first use.
        :meth:`_cached_scores`, just called, has emptied the tables if the weights
        changed."""
        table_key = (key, mask.tobytes())
        table = self._tables.get(table_key)
        if table is None:
            log_object, log_interaction = self._distributions(
                logits, values, torch.from_numpy(mask)
            )
            table = self._tables[table_key] = _DecisionTable(log_object, log_interaction, values)
        return table

    def _uniform_decision(
        self,
        graphs: tuple[InstanceGraph, TypeGraph],
        candidates: np.ndarray,
        mask: np.ndarray,
        generator: torch.Generator | ExponentialStream,
    ) -> Decision:
        """One (object, interaction) pair drawn uniformly among those ``mask`` allows."""
        instance, types = graphs
        pairs = np.flatnonzero(mask)
        pick = int(torch.randint(len(pairs), (1,), generator=generator_of(generator)))
        k, p = divmod(int(pairs[pick]), mask.shape[1])
        node = int(candidates[k])
        return Decision(
            type_graph=types,
            candidates=candidates,
            mask=mask,
            choice=k,
            interaction=p,
            logprob=-float(np.log(len(pairs))),
            value=0.0,
            target_node=node,
            target_id=int(instance.ids[node]),
        )

    def clear_cache(self) -> None:
        """Forget every cached score. A rollout process calls this before it collects:
        its trainer updates the shared weights in another process, which bumps no
        version counter here."""
        self._cache.clear()
        self._tables.clear()
        self._cache_version = None

    def _cached_scores(
        self,
        graphs: Sequence[TypeGraph],
        candidates: Sequence[np.ndarray],
        keys: Sequence[bytes] | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(logits, values) of each graph's activated copies, from one batched pass over
        the graphs not seen since the weights last changed.

        Type graphs repeat a lot (the same room seen again), and with fixed weights
        their scores do too. Any in-place change of a parameter (an optimiser step,
        ``load_state_dict``) bumps its version counter and empties the cache.
        """
        version = tuple(p._version for p in self._params)
        if version != self._cache_version or len(self._cache) > _CACHE_LIMIT:
            self._cache.clear()
            self._tables.clear()
            self._cache_version = version
        elif len(self._tables) > _TABLE_LIMIT:
            self._tables.clear()  # they are rebuilt from the cached scores
        if keys is None:
            keys = [score_key(g, c) for g, c in zip(graphs, candidates)]
        missing: dict[bytes, int] = {}
        for j, key in enumerate(keys):
            if key not in self._cache and key not in missing:
                missing[key] = j
        if missing:
            rows = list(missing.values())
            logits, values, sizes = self._scores(
                [graphs[j] for j in rows], [candidates[j] for j in rows], acting=True
            )
            start = 0
            for key, size in zip(missing, sizes):
                self._cache[key] = (logits[start : start + size], values[start : start + size])
                start += size
        return [self._cache[key] for key in keys]

    def feasibility_logits(
        self, decisions: Sequence[Decision], batches: Sequence[GraphBatch] | None = None
    ) -> torch.Tensor:
        """(B,) the feasibility head's logit for each decision's chosen object and
        interaction, with gradients (the head's training signal)."""
        logits, _, sizes = self._scores(
            [d.type_graph for d in decisions], [d.candidates for d in decisions], batches=batches
        )
        n = decisions[0].mask.shape[1]
        starts = np.cumsum([0, *sizes[:-1]])
        rows = torch.tensor([int(a) + d.choice for a, d in zip(starts, decisions)])
        columns = torch.tensor([n + 1 + d.interaction for d in decisions])
        return logits[rows, columns]

    def evaluate(
        self,
        decisions: Sequence[Decision],
        batches: Sequence[GraphBatch] | None = None,
        keys: Sequence[bytes] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(logprob, entropy, chosen V_k, state value) of each decision, with gradients.

        Vectorised over all candidates of all decisions: per-decision softmaxes are
        segment operations over the candidates' decision index. ``batches`` may give
        each decision's :func:`activation_batch` when the caller has them (without,
        the copies come from one compiled pass, which PPO's minibatches take).
        ``keys`` (:func:`score_key` of each decision) lets decisions
        on the same activated graphs share one forward pass: a third to a half of a
        batch repeats a graph on 1Dlhb and Task 0.
        """
        first: dict[bytes, int] = {}
        if keys is not None:
            for j, key in enumerate(keys):
                first.setdefault(key, j)
        if keys is None or len(first) == len(decisions):
            logits, values, sizes = self._scores(
                [d.type_graph for d in decisions],
                [d.candidates for d in decisions],
                batches=batches,
            )
        else:
            unique = list(first.values())
            logits, values, unique_sizes = self._scores(
                [decisions[j].type_graph for j in unique],
                [decisions[j].candidates for j in unique],
                batches=None if batches is None else [batches[j] for j in unique],
            )
            starts = np.cumsum([0, *unique_sizes[:-1]])
            where = {key: (int(starts[u]), unique_sizes[u]) for u, key in enumerate(first)}
            spans = [where[key] for key in keys]
            rows = torch.from_numpy(np.concatenate([np.arange(a, a + n) for a, n in spans]))
            logits, values = logits.index_select(0, rows), values.index_select(0, rows)
            sizes = [n for _, n in spans]
        count = len(decisions)
        group = torch.repeat_interleave(torch.arange(count), torch.tensor(sizes))
        mask = torch.from_numpy(np.concatenate([d.mask for d in decisions]))
        scores, interaction_logits = self._heads(logits, values, mask)
        scores = torch.where(mask.any(dim=1), scores, _NEG)
        # log-softmax of the object scores within each decision
        peak = torch.full((count,), _NEG).scatter_reduce(0, group, scores.detach(), "amax")
        shifted = (scores - peak[group]).exp()
        total = torch.zeros(count).index_add(0, group, shifted)
        log_object = scores - (peak + total.log())[group]
        log_interaction = torch.log_softmax(torch.where(mask, interaction_logits, _NEG), dim=1)
        p_object = log_object.exp()
        starts = torch.tensor(np.cumsum([0, *sizes[:-1]]), dtype=torch.long)
        chosen = starts + torch.tensor([d.choice for d in decisions])
        interaction = torch.tensor([d.interaction for d in decisions])
        logprob = log_object[chosen] + log_interaction[chosen, interaction]
        # Joint entropy: H(object) + E_object[H(interaction | object)].
        h_interaction = -(log_interaction.exp() * log_interaction).sum(dim=1)
        per_candidate = -p_object * log_object + p_object * h_interaction
        entropy = torch.zeros(count).index_add(0, group, per_candidate)
        state = torch.zeros(count).index_add(0, group, p_object.detach() * values)
        return logprob, entropy, values[chosen], state


def feasibility_bias(logits: torch.Tensor, n: int, explore: bool) -> torch.Tensor:
    """(K, P) log-chances of success from the feasibility columns of ``logits`` (after
    the P interaction logits and the activation score), without gradient: the head
    learns from outcomes alone, not from PPO. Explore gets none (nothing to fail)."""
    bias = torch.nn.functional.logsigmoid(logits[:, n + 1 : 2 * n + 1]).detach()
    if explore:
        bias = bias.clone()
        bias[:, -1] = 0.0
    return bias


def score_key(graph: TypeGraph, candidates: np.ndarray) -> bytes:
    """Bytes that are equal exactly when two decisions score the same activated graphs."""
    return b"".join(
        (
            np.array([*graph.x.shape, graph.edge_index.shape[1], len(candidates)]).tobytes(),
            graph.x.tobytes(),
            graph.edge_index.tobytes(),
            graph.edge_attr.tobytes(),
            np.asarray(candidates).tobytes(),
        )
    )


_KEY = NODE_TYPES.index("key")
_STATE_CLOSED = STATES.index("closed")
_STATE_LOCKED = STATES.index("locked")


def exponential_noise(
    sizes: Sequence[tuple[int, int]], generator: Generators
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Exp(1) noise for sampling decisions as ``torch.multinomial`` would, in fewer calls.

    For one sample, ``torch.multinomial(p, 1, generator=g)`` is ``argmax(p / q)`` with
    ``q = torch.empty_like(p).exponential_(1, generator=g)``, and consecutive
    ``exponential_`` calls on a generator give the same stream as one call of their
    total size. So one draw per generator gives every decision's two samples (object
    from K candidates, then interaction from P) exactly as the per-decision calls
    did. ``sizes`` are each decision's (K, P); ``generator`` is one shared generator
    or one per decision, each a torch generator or an :class:`ExponentialStream`
    (whose blocks drawn ahead give the same numbers). ``tests/test_interaction.py``
    checks the equivalence.
    """
    if isinstance(generator, (torch.Generator, ExponentialStream)):
        total = sum(k + p for k, p in sizes)
        flat = exponential(total, generator)
        streams = np.split(flat, np.cumsum([k + p for k, p in sizes])[:-1])
    else:
        streams = exponential_each([k + p for k, p in sizes], generator)
    return [(stream[:k], stream[k:]) for (k, _), stream in zip(sizes, streams)]


def _holds(graph: InstanceGraph, candidates: np.ndarray, needs: Sequence[str]) -> np.ndarray:
    """(K,) bool: the preconditions ``needs`` visibly hold for each candidate node."""
    holding = graph.carried is not None
    key = holding and int(graph.types[graph.carried]) == _KEY
    colour = int(graph.colors[graph.carried]) if key else -1
    return _holds_rows(
        needs,
        np.full(len(candidates), holding),
        colour,
        graph.colors[candidates],
        graph.states[candidates],
    )


def _holds_rows(
    needs: Sequence[str],
    holding: np.ndarray,
    key_colour: np.ndarray | int,
    colors: np.ndarray,
    states: np.ndarray,
) -> np.ndarray:
    """(K,) bool: ``needs`` hold for candidates of these colours and states, in graphs
    where the agent holds something (``holding``) and a key of ``key_colour`` (-1:
    none), per candidate."""
    ok = np.ones(len(colors), dtype=bool)
    if "empty-hands" in needs:
        ok &= ~holding
    if "matching-key" in needs:
        ok &= colors == key_colour
    if "closed-door" in needs:
        ok &= states == _STATE_CLOSED
    if "locked-door" in needs:
        ok &= states == _STATE_LOCKED
    return ok
