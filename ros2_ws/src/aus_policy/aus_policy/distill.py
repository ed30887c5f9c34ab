"""Distilling the student from the teacher's MCAP episodes (SPEC 3, Algorithm 1), pure torch.

`load_episode` turns one bag episode (graphs + the teacher's `TeacherStep`s) into a
`StudentEpisode`: the student's observations of every state (rebuilt from the graph
snapshots), the teacher's distribution over the same candidates and the teacher's z_t.
`EpisodeBuffer` holds them and replaces a fraction with fresh episodes. `distillation_loss`
is lambda_KD KL(pi_T || pi_S) + lambda_PaC InfoNCE(c_S, c_T) on a batch of episodes (for
the shortlist head, lambda_KD also weighs its node scorer's cross-entropy against the
teacher's probability of acting on each node).

With `kd_target="support"` the KD term is instead the set likelihood
-log sum_{a: p_T(a) > 0} pi_S(a) (and the node scorer's -log of its mass on the teacher's
nodes): for a planner whose distribution is uniform over tied best actions, the student may
put its mass on any of them rather than spread it evenly.

[R] choices:
- The trajectory codes are the GRUs' last hidden states. c_S comes from the student's own
  GRU (the one it acts with); c_T from a GRU of the same size over the teacher's z_t,
  trained with the student (`TeacherCode`): the teacher itself has no recurrent part.
- InfoNCE is one-directional, student to teacher: cross-entropy of the cosine
  similarities / tau, the same trajectory's c_T the positive, the batch's others negatives.
- KL is averaged over the states of the batch.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from aus_msgs_py.bag import EpisodeRecord
from aus_sim.observation import Observation, observe, observe_later_choice
from aus_sim.snapshot import state_of

from .agent import Agent
from .baselines import greedy_order, lookahead, next_step_features
from .batching import collate
from .distributions import ActionLogProbs
from .episode_log import EpisodeError, Progress, episode_name, from_bags


class LaterChoice(NamedTuple):
    """A choice after the first of a step with an action budget B > 1: the state the step's
    earlier actions left (`observe_later_choice`: its pairs, previews and repair features,
    the step's node embeddings and context, as at decision time) and the target over
    [no-op] + its pairs."""

    step: int
    obs: Observation
    probs: np.ndarray


@dataclass
class StudentEpisode:
    observations: list[Observation]
    teacher_probs: list[np.ndarray]  # per step (M + 1,), the no-op first
    teacher_codes: np.ndarray  # (T, K * D) z_t of the teacher: e_k masked by the active meta-path
    R: float
    source: str
    later: list[LaterChoice] = field(
        default_factory=list
    )  # behaviour cloning with B > 1: every choice after a step's first


def load_episode(record: EpisodeRecord, student: Agent, encoder: Agent | None = None) -> StudentEpisode:
    """A bag episode as the student trains on it; EpisodeError if it lacks what KL needs.

    With /aus/teacher the targets are the teacher's distributions (one per step: of its first
    choice). Without it and with an `encoder`, the episode is behaviour cloning of its own
    actions: the target of each choice of each step's list is that action (`_demonstrated`;
    the no-op after a list shorter than the budget), the later choices on the states the earlier ones left,
    and the encoder's meta-path embeddings give PaC's teacher codes (e.g. Greedy-B's
    demonstrations, whose lists are the teacher's own)."""
    where = episode_name(record)
    if not record.complete:
        raise EpisodeError(f"{where}: incomplete ({record.gaps or 'a damaged file'})")
    graphs = {g.step: g for g in record.graphs}
    horizon = record.graphs[0].horizon
    if not record.teacher:
        if encoder is None:
            raise EpisodeError(
                f"{where}: no teacher distributions (/aus/teacher); usable for behaviour cloning only (give an encoder)"
            )
        return _cloned_episode(record, student, encoder, graphs, horizon, where)
    teacher = {step.step: step for step in record.teacher}
    observations, probs, codes = [], [], []
    for step in range(horizon):
        if step not in graphs or step + 1 not in teacher:
            raise EpisodeError(f"{where}: step {step} has no graph or no teacher output")
        t = teacher[step + 1]
        state = state_of(graphs[step])
        obs = observe(state, horizon, student.config)
        if not (np.array_equal(obs.pv, t.pv) and np.array_equal(obs.pu, t.pu)):
            raise EpisodeError(f"{where}: step {step}: the teacher's candidates are not this state's feasible pairs")
        target = np.asarray(t.probs, np.float32)
        if student.config.rerank:
            obs, target = _reranked(obs, target, state, student.config.rerank, f"{where}: step {step}")
        observations.append(obs)
        probs.append(target)
        codes.append(masked_path_code(t.path_embeddings, t.active_path))
    return StudentEpisode(observations, probs, np.stack(codes), _summary_R(record), where)


def _reranked(obs: Observation, probs: np.ndarray, state, k: int, where: str) -> tuple[Observation, np.ndarray]:
    """A reranking student's view of one teacher state (`AgentConfig.rerank`): the observation
    with Greedy's top k pairs only (best first), the teacher's distribution over [no-op] + them,
    renormalised; EpisodeError if the teacher puts no mass there."""
    looked = lookahead(state)  # lists the pairs as `observe` does: sorted by (v, u)
    rows = greedy_order(looked, k)
    target = np.concatenate([probs[:1], probs[1:][rows]])
    if target.sum() <= 0:
        raise EpisodeError(
            f"{where}: the teacher puts no probability on the no-op or Greedy's top {k} actions: distil a planner's bags with rerank >= its K"
        )
    obs = obs.with_pairs(rows)
    obs.features = np.concatenate([obs.features, next_step_features(state, looked, rows)], axis=1)
    return obs, target / target.sum()


def _cloned_episode(
    record: EpisodeRecord, student: Agent, encoder: Agent, graphs: dict, horizon: int, where: str
) -> StudentEpisode:
    """`load_episode` without /aus/teacher: behaviour cloning of the bag's action lists. A
    reranking student clones each step's action exactly (its pairs carry the next-step
    features that may tell pairs of one preview apart: greedy2's tie-break), among Greedy's
    top K (`_reranked`), one action per step."""
    rerank = student.config.rerank
    answers: dict[int, list] = {}
    for answer in (
        record.applied_answers
    ):  # the graph of step s asks for s + 1; what was applied (old bags: the first answer sent)
        answers.setdefault(answer.step, answer.actions)
    observations, probs, codes, later = [], [], [], []
    for step in range(horizon):
        if step not in graphs:
            raise EpisodeError(f"{where}: step {step} has no graph")
        state, budget, actions = state_of(graphs[step]), graphs[step].budget, answers.get(step + 1, [])
        obs = observe(state, horizon, student.config)
        with torch.no_grad():
            out = encoder.embed(collate([observe(state, horizon, encoder.config, previews=False, pairs=False)]))
        target = _demonstrated(obs, actions[0] if actions else None, where, step, exact=bool(rerank))
        if rerank:
            if budget > 1:
                raise EpisodeError(f"{where}: budget {budget}: a reranking student clones one action per step only")
            obs, target = _reranked(obs, target, state, rerank, f"{where}: step {step}")
        observations.append(obs)
        probs.append(target)
        codes.append(masked_path_code(out.path_states[0].numpy(), int(out.beta[0].argmax())))
        if actions and budget > 1:
            virtual = state.copy()
            for k in range(1, min(len(actions) + 1, budget)):
                virtual.apply(*actions[k - 1])
                choice = observe_later_choice(virtual, obs, student.config)
                later.append(
                    LaterChoice(
                        step, choice, _demonstrated(choice, actions[k] if k < len(actions) else None, where, step)
                    )
                )
    return StudentEpisode(observations, probs, np.stack(codes), _summary_R(record), where, later)


def _demonstrated(obs: Observation, action, where: str, step: int, exact: bool = False) -> np.ndarray:
    """The target of one demonstrated choice over [no-op] + obs's pairs: the no-op, or
    uniform over the pairs whose one-step previews equal the action's (the action among
    them), or with `exact` the action alone. A demonstrator's choice among pairs with the
    same preview is its tie-break (the lowest (v, u) for Greedy), not something a policy of
    the state should learn, unless the policy reads more than the preview."""
    p = np.zeros(obs.n_pairs + 1, np.float32)
    if action is None:
        p[0] = 1.0
        return p
    hit = np.flatnonzero((obs.pv == action[0]) & (obs.pu == action[1]))
    if len(hit) != 1:
        raise EpisodeError(
            f"{where}: step {step}: the action {action} is not a feasible pair of its state (rejected?): not a demonstration"
        )
    same = np.all(obs.features == obs.features[hit[0]], axis=1) if not exact else np.arange(obs.n_pairs) == hit[0]
    p[1:][same] = 1.0 / same.sum()
    return p


def masked_path_code(path_embeddings: np.ndarray, active_path: int) -> np.ndarray:
    """z_t: the meta-path embeddings e_k (K, D) with all but the active one zeroed, flattened."""
    active = np.zeros((len(path_embeddings), 1), np.float32)
    active[active_path] = 1.0
    return (path_embeddings * active).ravel()


def _summary_R(record: EpisodeRecord) -> float:
    return record.summary.R if record.summary is not None else float("nan")


class EpisodeBuffer:
    """The distillation buffer: a fixed capacity of episodes, oldest out first."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"buffer capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self.episodes: deque[StudentEpisode] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self.episodes)

    def add(self, episodes: list[StudentEpisode]) -> None:
        self.episodes.extend(episodes)

    def replacement_count(self, fraction: float = 0.25) -> int:
        """How many fresh episodes replace `fraction` of a full buffer."""
        return max(1, round(self.capacity * fraction))

    def batches(self, size: int, rng: np.random.Generator) -> list[list[StudentEpisode]]:
        order = rng.permutation(len(self.episodes))
        return [[self.episodes[i] for i in order[k : k + size]] for k in range(0, len(order), size)]


class TeacherCode(nn.Module):
    """c_T: a GRU over the teacher's z_t sequence (trained during distillation only)."""

    def __init__(self, input_dim: int, hidden: int = 128):
        super().__init__()
        self.gru = nn.GRU(input_dim, hidden, batch_first=True)

    def forward(self, codes: torch.Tensor) -> torch.Tensor:
        """(B, T, input_dim) -> (B, hidden)."""
        return self.gru(codes)[1][0]


KD_TARGETS = ("distribution", "support")


@dataclass(frozen=True)
class DistillConfig:
    lambda_kd: float = 1.0
    lambda_pac: float = 0.5  # lambda_KD = 2 lambda_PaC, the paper's best
    temperature: float = 0.1
    kd_target: str = "distribution"  # KL to p_T, or "support": the set likelihood of p_T's support

    def __post_init__(self) -> None:
        if self.kd_target not in KD_TARGETS:
            raise ValueError(f"kd_target must be one of {', '.join(KD_TARGETS)}, got {self.kd_target!r}")


class Rollout(NamedTuple):
    log_probs: ActionLogProbs  # the student's policy on every state, step-major
    code: torch.Tensor  # (B, gru_hidden) the trajectory codes c_S
    shortlist: tuple[torch.Tensor, torch.Tensor] | None  # the shortlist head's node scorer (Agent.shortlist_log_probs)


def student_rollout(student: Agent, episodes: list[StudentEpisode]) -> Rollout:
    """The student on every state of `episodes` (equal lengths): one encoder pass, then the
    GRU step by step. The distributions are step-major, then the episodes' later choices
    (in episode order), scored with their step's embeddings and context."""
    steps = len(episodes[0].observations)
    if any(len(e.observations) != steps for e in episodes):
        raise ValueError("a batch's episodes must have the same number of steps")
    batch = collate([obs for t in range(steps) for obs in (e.observations[t] for e in episodes)])  # step-major
    z, out = student.encode(batch)
    inputs = student.path_code_input(out).view(steps, len(episodes), -1)
    code = inputs.new_zeros(len(episodes), student.config.gru_hidden)
    codes = []
    for t in range(steps):
        code = student.gru(inputs[t], code)
        codes.append(code)
    context = student.contexts(batch, out.state, torch.cat(codes))
    log_probs = student.log_probs(batch, z, context)
    shortlist = student.shortlist_log_probs(batch, z, context) if student.config.head == "shortlist" else None
    later = [
        (c.step * len(episodes) + b, c.obs) for b, e in enumerate(episodes) for c in e.later
    ]  # (its step's graph, state)
    if later:
        graphs = torch.tensor([g for g, _ in later])
        sizes = torch.bincount(batch.graph, minlength=batch.n_graphs)
        starts = torch.cumsum(sizes, 0) - sizes
        nodes = torch.cat([torch.arange(int(starts[g]), int(starts[g] + sizes[g])) for g in graphs])
        choices, z_later, context_later = (
            collate([obs for _, obs in later], encoder_inputs=False),
            z[nodes],
            context[graphs],
        )
        log_probs = log_probs.joined(student.log_probs(choices, z_later, context_later))
        if shortlist is not None:
            node_log_probs, node_of_pair = student.shortlist_log_probs(choices, z_later, context_later)
            shortlist = (
                torch.cat([shortlist[0], node_log_probs]),
                torch.cat([shortlist[1], node_of_pair + len(shortlist[0])]),
            )
    return Rollout(log_probs, code, shortlist)


def distillation_loss(
    student: Agent, teacher_code: TeacherCode, episodes: list[StudentEpisode], config: DistillConfig
) -> tuple[torch.Tensor, dict]:
    log_probs, c_student, shortlist = student_rollout(student, episodes)
    steps = len(episodes[0].observations)
    probs = [e.teacher_probs[t] for t in range(steps) for e in episodes] + [
        c.probs for e in episodes for c in e.later
    ]  # the rollout's order
    p_noop = torch.tensor([p[0] for p in probs])
    p_pairs = torch.from_numpy(np.concatenate([p[1:] for p in probs]))
    if config.kd_target == "support":
        states = torch.arange(len(probs))
        kd = support_nll(torch.cat([log_probs.noop, log_probs.pairs]), torch.cat([states, log_probs.pair_graph]),
                         torch.cat([p_noop > 0, p_pairs > 0]), len(probs))  # fmt: skip
    else:
        kl_terms = p_noop * (p_noop.clamp(min=1e-12).log() - log_probs.noop)
        pair_terms = p_pairs * (p_pairs.clamp(min=1e-12).log() - log_probs.pairs)
        kd = (kl_terms.sum() + pair_terms.sum()) / len(probs)
    node_ce, recall = torch.zeros(()), float("nan")
    if shortlist is not None:  # the node scorer learns where the teacher acts: sum_v p_T(v) (-log p(v))
        node_log_probs, node_of_pair = shortlist
        p_nodes = torch.zeros(len(node_log_probs)).index_add_(0, node_of_pair, p_pairs)
        if config.kd_target == "support":  # over the states where the teacher may act on a node
            node_graph = torch.zeros(len(node_log_probs), dtype=torch.long).scatter_(
                0, node_of_pair, log_probs.pair_graph
            )
            node_ce = support_nll(node_log_probs, node_graph, p_nodes > 0, len(probs))
        else:
            node_ce = -(p_nodes * node_log_probs).sum() / len(probs)
        recall = shortlist_recall(
            node_log_probs.detach().numpy(), node_of_pair.numpy(), log_probs, probs, student.config.shortlist
        )

    c_teacher = teacher_code(torch.from_numpy(np.stack([e.teacher_codes for e in episodes])))
    similarity = F.normalize(c_student, dim=1) @ F.normalize(c_teacher, dim=1).T / config.temperature
    info_nce = F.cross_entropy(similarity, torch.arange(len(episodes)))
    loss = config.lambda_kd * (kd + node_ce) + config.lambda_pac * info_nce
    mode = log_probs.mode(student.config.gated).numpy()
    agreement = float(np.mean([p[m] >= p.max() for p, m in zip(probs, mode)]))
    stats = {
        "loss": loss.item(),
        "kl": kd.item(),
        "node_ce": node_ce.item(),
        "info_nce": info_nce.item(),
        "agreement": agreement,
    }
    return loss, {**stats, "shortlist_recall": recall}


def support_nll(log_probs: torch.Tensor, group: torch.Tensor, member: torch.Tensor, n_groups: int) -> torch.Tensor:
    """-log of the probability mass on the member candidates of each group (a state),
    averaged over the groups with at least one member. `log_probs`, `group` and `member` are
    per candidate."""
    masked = torch.where(member, log_probs, torch.full_like(log_probs, -torch.inf))
    top = torch.full((n_groups,), -torch.inf).scatter_reduce(0, group, masked, reduce="amax").detach()
    has_member = torch.isfinite(top)
    top = torch.where(has_member, top, torch.zeros_like(top))
    mass = torch.zeros(n_groups).index_add(
        0, group, torch.where(member, (log_probs - top[group]).exp(), torch.zeros_like(log_probs))
    )
    nll = -(mass.clamp(min=1e-30).log() + top)
    return nll[has_member].sum() / max(int(has_member.sum()), 1)


def shortlist_recall(
    node_log_probs: np.ndarray, node_of_pair: np.ndarray, log_probs: ActionLogProbs, probs: list[np.ndarray], k: int
) -> float:
    """Of the states where the teacher's most likely action is a pair, the fraction whose
    node is among the k the node scorer ranks highest in that state (what the shortlist
    head needs to decide as the joint policy would)."""
    pair_graph = log_probs.pair_graph.numpy()
    node_graph = np.zeros(len(node_log_probs), np.int64)
    node_graph[node_of_pair] = pair_graph
    order = np.lexsort((-node_log_probs, node_graph))  # by graph, best first
    first_of_graph = np.searchsorted(node_graph[order], node_graph[order])
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order)) - first_of_graph
    starts = log_probs.pair_start.numpy()
    hits = [rank[node_of_pair[starts[b] + int(np.argmax(p)) - 1]] < k for b, p in enumerate(probs) if np.argmax(p) > 0]
    return float(np.mean(hits)) if hits else float("nan")


def bag_episodes(
    path: Path | str, student: Agent, encoder: Agent | None = None, progress: Progress | None = None
) -> tuple[list[StudentEpisode], list[str]]:
    """Every distillable episode under `path` (a bag, an .mcap file or a folder of bags) and
    one line per episode or file that was skipped, saying why (`load_episode`: `encoder`
    lets episodes without /aus/teacher be cloned)."""
    return from_bags(path, lambda record: load_episode(record, student, encoder), progress)
