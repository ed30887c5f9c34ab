"""Action distributions over [no-op] + the feasible pairs of every graph of a batch, as
log-probabilities on flat tensors (a graph's pairs are a segment)."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch


def segment_logsumexp(values: torch.Tensor, index: torch.Tensor, n_segments: int) -> torch.Tensor:
    """log sum exp of `values` per group of `index` (-inf for empty groups)."""
    top = values.new_full((n_segments,), float("-inf")).scatter_reduce(0, index, values.detach(), reduce="amax")
    safe = torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    total = values.new_zeros(n_segments).index_add_(0, index, (values - safe[index]).exp())
    return total.log() + safe


class ActionLogProbs(NamedTuple):
    """Normalised log-probabilities over [no-op] + the feasible pairs of every graph of a batch.

    An action is a candidate index per graph: 0 the no-op, i >= 1 its i-th pair."""

    noop: torch.Tensor  # (B,)
    pairs: torch.Tensor  # (M_total,)
    pair_graph: torch.Tensor
    pair_start: torch.Tensor

    def log_prob(self, index: torch.Tensor) -> torch.Tensor:
        """(B,) candidate indices -> (B,) log-probabilities."""
        at = (self.pair_start + index - 1).clamp(min=0, max=max(len(self.pairs) - 1, 0))
        pair = self.pairs[at] if len(self.pairs) else self.noop.new_zeros(len(index))
        return torch.where(index == 0, self.noop, pair)

    def entropy(self) -> torch.Tensor:
        plogp = self.pairs.exp() * self.pairs
        pair_part = self.noop.new_zeros(len(self.noop)).index_add_(0, self.pair_graph, plogp.nan_to_num(0.0))
        return -(self.noop.exp() * self.noop + pair_part)

    def _best(self, noop: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
        """Per graph, the candidate index of the largest score (ties: the lowest index)."""
        b = len(noop)
        top = noop.clone().scatter_reduce(0, self.pair_graph, pairs, reduce="amax")
        local = torch.arange(len(pairs)) - self.pair_start[self.pair_graph] + 1
        hit = torch.where(pairs == top[self.pair_graph], local, torch.full_like(local, torch.iinfo(torch.long).max))
        first = torch.full((b,), torch.iinfo(torch.long).max).scatter_reduce(0, self.pair_graph, hit, reduce="amin")
        return torch.where(noop >= top, torch.zeros_like(first), first)

    def mode(self, gated: bool = False) -> torch.Tensor:
        """The most likely candidate of each graph; `gated`: the no-op iff p(no-op) >= 1/2,
        else the most likely pair (a no-op gate's decision, `AgentConfig.gated`)."""
        if gated:
            return self._best(torch.where(self.noop >= math.log(0.5), math.inf, -math.inf), self.pairs)
        return self._best(self.noop, self.pairs)

    def sample(self, generator: torch.Generator) -> torch.Tensor:
        """Gumbel-max: one candidate index per graph."""
        gumbel = -torch.empty(len(self.noop) + len(self.pairs)).exponential_(generator=generator).log()
        return self._best(self.noop + gumbel[: len(self.noop)], self.pairs + gumbel[len(self.noop) :])

    def joined(self, other: ActionLogProbs) -> ActionLogProbs:
        """The distributions of this batch's graphs, then `other`'s."""
        return ActionLogProbs(
            torch.cat([self.noop, other.noop]), torch.cat([self.pairs, other.pairs]),
            torch.cat([self.pair_graph, other.pair_graph + len(self.noop)]), torch.cat([self.pair_start, other.pair_start + len(self.pairs)]),
        )  # fmt: skip

    def probs_of(self, graph: int) -> torch.Tensor:
        """(M_b + 1,) probabilities of one graph, the no-op first."""
        start = int(self.pair_start[graph])
        count = int((self.pair_graph == graph).sum())
        return torch.cat([self.noop[graph : graph + 1], self.pairs[start : start + count]]).exp()


def normalise(
    noop: torch.Tensor, pairs: torch.Tensor, pair_graph: torch.Tensor, pair_start: torch.Tensor
) -> ActionLogProbs:
    b = len(noop)
    groups = torch.cat([torch.arange(b), pair_graph])
    log_z = segment_logsumexp(torch.cat([noop, pairs]), groups, b)
    return ActionLogProbs(noop - log_z, pairs - log_z[pair_graph], pair_graph, pair_start)
