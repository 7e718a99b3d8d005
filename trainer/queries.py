"""Segment sampling and query selection: uniform, disagreement, entropy (Lee et al. 2021a; B-Pref).

Segments come from the episode window (the last 100 complete episodes): two episodes drawn uniformly with an
independent uniform start each. Disagreement and entropy draw ``candidates`` x the wanted pairs and keep the top.
"""

from __future__ import annotations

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
