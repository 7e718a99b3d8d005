"""Segment sampling and query selection: uniform, disagreement, entropy (Lee et al. 2021a; B-Pref).

Segments come from the episode window (the last 100 complete episodes): two episodes drawn uniformly with an
independent uniform start each. Disagreement and entropy draw ``candidates`` x the wanted pairs and keep the top.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
import torch

from trainer.buffer import EpisodeWindow, Segments

SAMPLINGS = ("uniform", "disagreement", "entropy")


class QueryPairs(NamedTuple):
    seg0: Segments
    seg1: Segments


class ProbModel(Protocol):
    def preference_probs(self, seg0: Segments, seg1: Segments) -> torch.Tensor: ...


def disagreement_scores(probs: torch.Tensor) -> torch.Tensor:
    """Std over members of P[sigma1 > sigma0]: probs [E, N] -> [N]."""
    return probs.std(dim=0, unbiased=False)


def entropy_scores(probs: torch.Tensor) -> torch.Tensor:
    """Mean over members of each member's binary entropy of P[sigma1 > sigma0]: [E, N] -> [N]."""
    p = probs.clamp(1e-7, 1 - 1e-7)
    return (-(p * p.log() + (1 - p) * (1 - p).log())).mean(0)


def take(segs: Segments, idx: np.ndarray) -> Segments:
    return Segments(*(a[idx] for a in segs))


def select_top(seg0: Segments, seg1: Segments, scores: torch.Tensor, n: int) -> QueryPairs:
    """Keep the ``n`` pairs with the highest scores (highest first)."""
    top = torch.topk(scores, k=min(n, scores.shape[0])).indices.numpy()
    return QueryPairs(take(seg0, top), take(seg1, top))


def select_queries(
    method: str,
    window: EpisodeWindow,
    n: int,
    length: int,
    rng: np.random.Generator,
    model: ProbModel | None = None,
    candidates: int = 10,
) -> QueryPairs:
    """``n`` query pairs of segments of ``length`` steps by ``method`` (one of :data:`SAMPLINGS`)."""
    if method not in SAMPLINGS:
        raise ValueError(f"unknown query sampling {method!r}; choose one of {', '.join(SAMPLINGS)}")
    if method == "uniform" or model is None:
        return QueryPairs(window.sample_segments(n, length, rng), window.sample_segments(n, length, rng))
    m = n * candidates
    seg0, seg1 = window.sample_segments(m, length, rng), window.sample_segments(m, length, rng)
    probs = model.preference_probs(seg0, seg1)
    scores = disagreement_scores(probs) if method == "disagreement" else entropy_scores(probs)
    return select_top(seg0, seg1, scores, n)


@dataclass
class QuerySession:
    """A feedback session asked of people: the pairs, with what it takes to render them, under stable ids."""

    index: int
    step: int
    sampling: str
    pairs: QueryPairs
    contexts: np.ndarray  # [M, 2, context_dim]
    states: np.ndarray  # [M, 2, H, state_dim]
    behaviour_contexts: np.ndarray  # [B, context_dim] recent episodes shown at the end of the session
    behaviour_states: np.ndarray  # [B, H, state_dim]: the last H steps of each
    behaviour_success: np.ndarray  # [B] 1.0 where that episode reached success at any step
    resumed: bool = False
    """Restored from a checkpoint: the worker that asked may have died before uploading every pair."""
    answered_step: int | None = None
    """The env step at which its last label arrived (pipelined loop; the asked step in the synchronous one)."""
    first_pair_up: threading.Event = field(default_factory=threading.Event, repr=False, compare=False)
    """Set by the teacher once the session's first pair can be answered (its clips uploaded)."""

    @staticmethod
    def segment_id(episode: int, start: int) -> str:
        return f"e{episode}:t{start}"

    def segment_ids(self) -> list[tuple[str, str]]:
        s0, s1 = self.pairs.seg0, self.pairs.seg1
        return [
            (self.segment_id(int(a), int(b)), self.segment_id(int(c), int(d)))
            for a, b, c, d in zip(s0.episode, s0.start, s1.episode, s1.start, strict=True)
        ]

    @classmethod
    def of(
        cls, index: int, step: int, sampling: str, pairs: QueryPairs, window: EpisodeWindow, behaviour: int = 2
    ) -> QuerySession:
        length = pairs.seg0.obs.shape[1]
        ctx, states = [], []
        for seg in (pairs.seg0, pairs.seg1):
            got = [window.states(int(e), int(s), length) for e, s in zip(seg.episode, seg.start, strict=True)]
            ctx.append(np.stack([g[0] for g in got]))
            states.append(np.stack([g[1] for g in got]))
        slots = window.recent_slots(behaviour)
        b_ctx = window.context[slots].copy()
        b_states = window.state[slots, window.T - length :].copy()
        b_success = (window.success[slots].max(axis=1) > 0).astype(np.float32)
        return cls(index, step, sampling, pairs, np.stack(ctx, 1), np.stack(states, 1), b_ctx, b_states, b_success)

    def state_dict(self) -> dict:
        return {
            "index": self.index,
            "step": self.step,
            "sampling": self.sampling,
            "seg0": self.pairs.seg0._asdict(),
            "seg1": self.pairs.seg1._asdict(),
            "contexts": self.contexts,
            "states": self.states,
            "behaviour_contexts": self.behaviour_contexts,
            "behaviour_states": self.behaviour_states,
            "behaviour_success": self.behaviour_success,
        }

    @classmethod
    def from_state_dict(cls, d: dict) -> QuerySession:
        pairs = QueryPairs(Segments(**d["seg0"]), Segments(**d["seg1"]))
        return cls(
            d["index"],
            d["step"],
            d["sampling"],
            pairs,
            d["contexts"],
            d["states"],
            d["behaviour_contexts"],
            d["behaviour_states"],
            d["behaviour_success"],
        )
