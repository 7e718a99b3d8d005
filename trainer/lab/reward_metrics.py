"""The reward bench's metrics: pure functions of arrays, hand-checked in tests/trainer/test_reward_bench.py.

Held-out preference accuracy, Spearman's rank correlation, the success AUC, the 95% Student-t interval over seeds,
and the labels a method needs to reach a target on its curve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def pair_accuracy(pred0: np.ndarray, pred1: np.ndarray, true0: np.ndarray, true1: np.ndarray) -> float:
    """Fraction of pairs with different true returns whose higher-return segment also has the higher predicted
    return; a predicted tie counts one half. NaN when every pair is a true tie."""
    strict = true0 != true1
    if not strict.any():
        return math.nan
    dp, dt = (pred1 - pred0)[strict], (true1 - true0)[strict]
    return float(np.mean(np.where(dp == 0, 0.5, (np.sign(dp) == np.sign(dt)).astype(np.float64))))


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties given the mean of the ranks they span."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x), np.float64)
    sx = x[order]
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and sx[j + 1] == sx[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2.0 + 1.0
        i = j + 1
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation: Pearson's correlation of the average ranks; NaN if either is constant."""
    ra, rb = average_ranks(a), average_ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = math.sqrt(float((ra * ra).sum() * (rb * rb).sum()))
    return math.nan if den == 0 else float((ra * rb).sum() / den)


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for ``positive`` against the rest: the probability that a random
    positive scores above a random negative, ties one half (Mann-Whitney U / (n+ n-)). NaN without both classes."""
    positive = np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = average_ranks(score)
    u = float(ranks[positive].sum()) - n_pos * (n_pos + 1) / 2.0
    return u / (n_pos * n_neg)


@dataclass
class Interval:
    n: int
    mean: float
    low: float
    high: float


def t_interval(values: list[float]) -> Interval:
    """Mean and two-sided 95% Student-t interval of the finite values (NaN bounds with fewer than two)."""
    from scipy.stats import t

    a = np.asarray([v for v in values if math.isfinite(v)], dtype=np.float64)
    n = len(a)
    if n == 0:
        return Interval(0, math.nan, math.nan, math.nan)
    m = float(a.mean())
    if n < 2:
        return Interval(n, m, math.nan, math.nan)
    half = float(t.ppf(0.975, n - 1) * a.std(ddof=1) / math.sqrt(n))
    return Interval(n, m, m - half, m + half)


def labels_to_reach(budgets: list[int], curve: list[float], target: float) -> float | None:
    """Labels at which the piecewise-linear ``curve`` (one value per budget) first reaches ``target``; None if it
    never does. Before the first budget nothing is measured: a first value at or above target gives budgets[0]."""
    for i, (b, v) in enumerate(zip(budgets, curve, strict=True)):
        if not math.isfinite(v):
            continue
        if v >= target:
            if i == 0 or not math.isfinite(curve[i - 1]):
                return float(b)
            b0, v0 = budgets[i - 1], curve[i - 1]
            return float(b0 + (target - v0) / (v - v0) * (b - b0))
    return None
