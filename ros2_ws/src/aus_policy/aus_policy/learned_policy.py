"""A trained `Agent` behind the `Policy` interface: decisions at inference time, single
actions and action lists (SPEC 2.7)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from aus_msgs_py.messages import TeacherStep
from aus_sim.budget import check_budget
from aus_sim.episode import Action, Actions, EpisodeSpec
from aus_sim.observation import Observation, features_of, observe, repair_features
from aus_sim.swarm import PreviewChange, Previews, SwarmState

from .agent import Agent, teacher_step
from .baselines import episode_rng, greedy_order, lookahead, next_step_features, update_lookahead
from .batching import collate
from .mge import MGEOutput
from .policy import Deadline, choices_start, in_time


class _View(NamedTuple):
    """What `LearnedPolicy` reads from one state: embeddings, context, encoder output and
    the observation (None: not built for this state)."""

    z: torch.Tensor
    context: torch.Tensor
    out: MGEOutput
    obs: Observation | None


class LearnedPolicy:
    """A trained `Agent` behind the `Policy` interface: the most likely action of its
    distribution (or a sample with `sample=True`), the GRU code carried through the episode.
    With a joint head, `output(episode, step, stamp_ns)` is the last decision's TeacherStep
    (what a live teacher publishes on /aus/teacher). `shortlist` decodes a shortlist head
    with that many nodes instead of its config's (the weights are the same). With a budget
    (`act_list`) the later choices of a step reuse its embeddings, or re-encode the state
    their predecessors left with `reencode=True`."""

    def __init__(
        self, agent: Agent, name: str = "learned", sample: bool = False, seed: int = 0, shortlist: int | None = None, reencode: bool = False,
    ):  # fmt: skip
        if shortlist is not None and (agent.config.head != "shortlist" or shortlist < 1):
            raise ValueError(
                f"shortlist={shortlist}: only a shortlist head takes one, and it must be at least 1 (this head: {agent.config.head})"
            )
        self.agent = agent.eval()
        self.name = name
        self.sample = sample
        self.seed = seed
        self.shortlist = agent.config.shortlist if shortlist is None else shortlist
        self.reencode = reencode
        self.horizon = 1
        self.code: torch.Tensor | None = None
        self.generator = torch.Generator().manual_seed(seed)
        self._last = None  # (observation, log-probabilities, encoder output, context) of the last joint decision
        self._node_parts = None  # (z, context, PairHead.node_parts) of the embeddings last scored

    def reset(self, spec: EpisodeSpec) -> None:
        self.horizon = spec.horizon
        c = self.agent.config
        self.code = torch.zeros(1, c.gru_hidden) if c.recurrent else None
        self.generator = torch.Generator().manual_seed(int(episode_rng(self.seed, spec, "learned").integers(2**62)))

    @torch.no_grad()
    def act(self, state: SwarmState) -> Action:
        chosen = self.act_list(state, 1)
        return chosen[0] if chosen else None

    @torch.no_grad()
    def act_list(self, state: SwarmState, budget: int, deadline: Deadline | None = None) -> Actions:
        """Up to `budget` actions (SPEC 2.7), an ordered choice without replacement.

        The state is encoded, and the GRU stepped, once per step. Each later choice is
        made on a copy with the earlier ones applied: its feasible candidates, their
        previews and the repair features are listed again there, so the head never
        chooses a pair an earlier choice made infeasible or pointless; the embeddings are
        re-encoded on the copy only with `reencode=True`. It stops at the first no-op, or
        when another choice would miss `deadline`.
        The log-probability of the set is the sum over its choices. With a joint head,
        `output` gives the distribution of the first choice."""
        budget = check_budget(budget)
        view = self._view(state, step_code=True)
        choices_start(deadline)
        self._last = None
        if self.agent.config.rerank:
            return self._reranked_list(state, view, budget, deadline)
        if self.agent.config.head == "shortlist" and not self.reencode:
            return self._shortlist_list(state, view, budget, deadline)
        chosen, virtual = [], state
        while len(chosen) < budget and (not chosen or in_time(deadline)):
            if chosen:
                virtual = state.copy() if virtual is state else virtual
                virtual.apply(*chosen[-1])  # feasible there: chosen among the copy's feasible pairs
                view = self._view(virtual, step_code=False) if self.reencode else view._replace(obs=None)
            action = self._choose(virtual, view, remember=not chosen)
            if action is None:
                break
            chosen.append(action)
        return chosen

    def _view(self, state: SwarmState, step_code: bool) -> _View:
        """The agent's reading of a state; `step_code` advances the GRU code (once per step:
        the later choices of a step read the code as it is)."""
        agent, config = self.agent, self.agent.config
        obs = observe(state, self.horizon, config, pairs=config.head == "joint" and not config.rerank)
        batch = collate([obs])
        z, out = agent.encode(batch)
        if config.recurrent and step_code:
            self.code = agent.gru(agent.path_code_input(out), self.code)
        return _View(z, agent.contexts(batch, out.state, self.code), out, obs)

    def _choose(self, state: SwarmState, view: _View, remember: bool) -> Action:
        """One choice on `state` with the view's embeddings and context. Without the view's
        observation (a later choice that is not re-encoded) the pairs (joint head) or the
        repair features (node stages) are read from `state`; `remember` keeps the joint
        head's distribution for `output`."""
        agent, config = self.agent, self.agent.config
        z, context = view.z, view.context
        if config.head != "joint":
            repair = torch.from_numpy(view.obs.repair if view.obs is not None else repair_features(state))
            act = self._act_factored if config.head == "factored" else self._act_shortlist
            return act(state, z, context, repair)
        obs = view.obs if view.obs is not None else observe(state, self.horizon, config)
        log_probs = agent.log_probs(collate([obs]), z, context)
        if remember:
            self._last = (obs, log_probs, view.out, context)
        index = self._pick(log_probs.noop, log_probs.pairs)  # one graph: (1,) and (M,)
        return None if index == 0 else (int(obs.pv[index - 1]), int(obs.pu[index - 1]))

    @property
    def has_distribution(self) -> bool:
        """Whether `output` gives a distribution over every feasible pair (joint heads only)."""
        return self.agent.config.head == "joint" and not self.agent.config.rerank

    @torch.no_grad()
    def output(self, episode: int, step: int, stamp_ns: int) -> TeacherStep | None:
        """The last decision as a TeacherStep (None before any, or with a node-stage head)."""
        if self._last is None:
            return None
        obs, log_probs, out, context = self._last
        value = float(self.agent.value(context)[0])
        return teacher_step(
            episode, step, stamp_ns, log_probs.probs_of(0), obs, out.path_states[0], out.beta[0], value, self.name
        )

    def _pick(self, noop: torch.Tensor, logits: torch.Tensor) -> int:
        """The candidate index of one graph's decision: 0 the no-op (`noop`, (1,)), i >= 1 the
        i-th of `logits`; `ActionLogProbs.mode` or `.sample` (the same Gumbel draws) of their
        distribution (with a no-op gate: the no-op iff p(no-op) >= 1/2, else the best pair).
        Log-probabilities or raw logits give the same choice (up to float ties), and raw
        logits skip the normalisation: about 0.3 ms per decision at 185 nodes."""
        if self.agent.config.gated and not self.sample:  # `ActionLogProbs.mode(gated=True)`
            return 0 if len(logits) == 0 or bool(noop[0] >= logits.logsumexp(0)) else 1 + int(logits.argmax())
        scores = torch.cat([noop, logits])
        if self.sample:
            scores = scores - torch.empty(len(scores)).exponential_(generator=self.generator).log()
        return int(scores.argmax())  # ties: the first, as in `mode`

    def _act_factored(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, repair: torch.Tensor) -> Action:
        """Choose v among the nodes with a feasible pair (or the no-op), then list, preview
        and score only v's candidates: the full pair list is never built."""
        agent = self.agent
        nodes = torch.from_numpy(state.feasible().acting_nodes())
        if len(nodes) == 0:
            return None
        one_graph = torch.zeros(len(z), dtype=torch.long)
        index = self._pick(agent.pairs.noop_logits(context), agent.node_logits(z, context, one_graph, nodes, repair))
        if index == 0:
            return None
        return self._act_among(state, z, context, nodes[index - 1 : index].numpy(), noop=None)

    def _act_shortlist(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, repair: torch.Tensor) -> Action:
        """Keep the `shortlist` nodes the node scorer ranks highest, then choose among their
        candidates and the no-op with the joint pair head."""
        pairs = self._candidates(state, z, context, self._ranked(state, z, context, repair)[: self.shortlist])
        if pairs is None:
            return None
        choice = self._pick(self._noop(context, pairs), pairs.logits)
        return None if choice == 0 else (int(pairs.pv[choice - 1]), int(pairs.pu[choice - 1]))

    def _shortlist_list(self, state: SwarmState, view: _View, budget: int, deadline: Deadline | None) -> Actions:
        """The shortlist head's action list, incrementally: the candidates of the shortlisted
        nodes are previewed and scored once; after each choice (applied to a copy) only the
        pairs it may have changed (`SwarmState.apply_tracked`) are previewed and scored again,
        and those it made infeasible drop out. After each choice the shortlist also grows by
        the next node in the node scorer's order: a choice mostly empties its failed node, so
        every choice keeps about the single decision's breadth, at the first shortlist's
        one-off cost (at 10,000 nodes, B = 55, a fixed 24 nodes had the pair head choose among
        ever fewer and the node scorer's order decide the rest; a shortlist as wide as the
        whole list from the start took too long for real time). When none of its nodes has a
        feasible pair left the node scorer ranks again on the copy. Its first choice is
        `_act_shortlist`'s."""
        z, context = view.z, view.context
        chosen, virtual = [], state
        ranked = self._ranked(state, z, context, torch.from_numpy(view.obs.repair))
        pairs, width = self._candidates(state, z, context, ranked[: self.shortlist]), self.shortlist
        choices_start(deadline)
        while pairs is not None and len(chosen) < budget:
            choice = self._pick(self._noop(context, pairs), pairs.logits)
            if choice == 0:
                break
            chosen.append((int(pairs.pv[choice - 1]), int(pairs.pu[choice - 1])))
            if len(chosen) == budget or not in_time(deadline):
                break
            virtual = state.copy() if virtual is state else virtual
            _, change = virtual.apply_tracked(*chosen[-1])  # feasible: one of the copy's feasible pairs
            pairs = self._rescored(virtual, z, context, pairs, change, ranked[width : width + 1])
            width = min(width + 1, len(ranked))
            if pairs is None:
                ranked = self._ranked(virtual, z, context, torch.from_numpy(repair_features(virtual)))
                pairs, width = self._candidates(virtual, z, context, ranked[: self.shortlist]), self.shortlist
        return chosen

    def _reranked_list(self, state: SwarmState, view: _View, budget: int, deadline: Deadline | None) -> Actions:
        """A reranking head's action list (`AgentConfig.rerank` = K): Greedy's top K pairs and
        the no-op, previewed and scored by the pair head; each later choice among Greedy's top
        K on a copy with the earlier ones applied (its lookahead updated, not redone: as
        Greedy-B). It stops at the first no-op."""
        looked, virtual, chosen = lookahead(state), state, []
        choices_start(deadline)
        while len(chosen) < budget and (not chosen or in_time(deadline)) and len((top := looked.feasible()).pv):
            rows = greedy_order(top, self.agent.config.rerank)
            extra = next_step_features(virtual, top, rows)
            pairs = self._scored(virtual, view.z, view.context, top.pv[rows], top.pu[rows], extra)
            noop, logits = self.agent.with_greedy_bias(
                self._noop(view.context, pairs),
                pairs.logits,
                pairs.features,
                torch.zeros(len(rows), dtype=torch.long),
                torch.zeros(1, dtype=torch.long),
            )
            choice = self._pick(noop, logits)
            if choice == 0:
                break
            chosen.append((int(pairs.pv[choice - 1]), int(pairs.pu[choice - 1])))
            if len(chosen) < budget:
                virtual = state.copy() if virtual is state else virtual
                looked = update_lookahead(virtual, chosen[-1], looked)
        return chosen

    def _noop(self, context: torch.Tensor, pairs: _Scored) -> torch.Tensor:
        """(1,) the no-op logit against the scored candidates `pairs` (a gate reads them)."""
        return self.agent.pairs.noop_logits(context, pairs.logits, pairs.features)

    def _ranked(self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, repair: torch.Tensor) -> np.ndarray:
        """The nodes with a feasible pair: the `shortlist` the node scorer ranks highest (in
        node order), then the others, its best first."""
        nodes = state.feasible().acting_nodes()
        if len(nodes) <= self.shortlist:
            return nodes
        scores = self.agent.node_logits(
            z, context, torch.zeros(len(z), dtype=torch.long), torch.from_numpy(nodes), repair
        )
        top = scores.topk(self.shortlist).indices.numpy()
        rest = np.ones(len(nodes), bool)
        rest[top] = False
        rest = np.flatnonzero(rest)
        return np.concatenate([np.sort(nodes[top]), nodes[rest[np.argsort(-scores[rest].numpy(), kind="stable")]]])

    def _candidates(
        self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, nodes: np.ndarray
    ) -> _Scored | None:
        """The feasible pairs of `nodes`, previewed and scored (None if they have none)."""
        pv, pu = state.feasible_of(nodes).pairs(nodes)
        return self._scored(state, z, context, pv, pu) if len(pv) else None

    def _scored(
        self,
        state: SwarmState,
        z: torch.Tensor,
        context: torch.Tensor,
        pv: np.ndarray,
        pu: np.ndarray,
        extra: np.ndarray | None = None,
        previews: Previews | None = None,
    ) -> _Scored:
        """The pairs previewed (unless their `previews` are given) and scored; `extra`: more
        feature columns (a reranking head's)."""
        p = state.previews_of(pv, pu) if previews is None else previews
        features = torch.from_numpy(
            features_of(p) if extra is None else np.concatenate([features_of(p), extra], axis=1)
        )
        if self._node_parts is None or self._node_parts[0] is not z or self._node_parts[1] is not context:
            self._node_parts = (z, context, self.agent.pairs.node_parts(z, context[0]))  # once per step's list
        logits = self.agent.pairs.pair_logits(
            z, context[0], torch.from_numpy(pv), torch.from_numpy(pu), features, self._node_parts[2]
        )
        return _Scored(pv, pu, logits, p.links, features)

    def _rescored(
        self,
        state: SwarmState,
        z: torch.Tensor,
        context: torch.Tensor,
        pairs: _Scored,
        change: PreviewChange,
        grow: np.ndarray,
    ) -> _Scored | None:
        """`pairs` after an action, updated in place: the stale ones previewed and scored again
        on `state`, the infeasible ones (no link to restore) left out, then the feasible pairs
        of the nodes `grow` (the stale and the new pairs in one preview); None if none is left."""
        emptied = change.emptied(pairs.pv)
        pairs.links[emptied] = 0
        stale = np.flatnonzero(change.stale(pairs.pv, pairs.pu) & ~emptied)
        new_v, new_u = state.feasible_of(grow).pairs(grow) if len(grow) else (stale[:0], stale[:0])
        k, added = len(stale), None
        if k + len(new_v):  # one preview of both; each scored as its own batch, as before (the same float rounding)
            previews = state.previews_of(
                np.concatenate([pairs.pv[stale], new_v]), np.concatenate([pairs.pu[stale], new_u])
            )
            if k:
                fresh = self._scored(state, z, context, pairs.pv[stale], pairs.pu[stale], previews=previews.rows(0, k))
                pairs.logits[stale], pairs.links[stale], pairs.features[stale] = (
                    fresh.logits,
                    fresh.links,
                    fresh.features,
                )
            if len(new_v):
                added = self._scored(state, z, context, new_v, new_u, previews=previews.rows(k, None))
        kept = np.flatnonzero(pairs.links > 0)  # an index: 3x faster than a boolean mask on the tensors
        if len(kept) < len(pairs.pv):
            rows = torch.from_numpy(kept)
            pairs = _Scored(
                pairs.pv[kept],
                pairs.pu[kept],
                pairs.logits.index_select(0, rows),
                pairs.links[kept],
                pairs.features.index_select(0, rows),
            ) if len(kept) else None  # fmt: skip
        return _joined(pairs, added)

    def _act_among(
        self, state: SwarmState, z: torch.Tensor, context: torch.Tensor, nodes: np.ndarray, noop: torch.Tensor | None
    ) -> Action:
        """List, preview and score the candidates of `nodes` only; choose one of them, or the
        no-op when its logit `noop` is given."""
        pv, pu = state.feasible().pairs(nodes)
        scored = self._scored(state, z, context, pv, pu)
        choice = self._pick(scored.logits.new_full((1,), float("-inf")) if noop is None else noop, scored.logits)
        return None if choice == 0 else (int(pv[choice - 1]), int(pu[choice - 1]))


def _joined(pairs: _Scored | None, more: _Scored | None) -> _Scored | None:
    """Scored pairs followed by more (None: none)."""
    if pairs is None or more is None:
        return more if pairs is None else pairs
    return _Scored(
        np.concatenate([pairs.pv, more.pv]),
        np.concatenate([pairs.pu, more.pu]),
        torch.cat([pairs.logits, more.logits]),
        np.concatenate([pairs.links, more.links]),
        torch.cat([pairs.features, more.features]),
    )


class _Scored(NamedTuple):
    """Candidate pairs with their logits, the links each restores (0: infeasible) and their
    preview features."""

    pv: np.ndarray
    pu: np.ndarray
    logits: torch.Tensor
    links: np.ndarray
    features: torch.Tensor
