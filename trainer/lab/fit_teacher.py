"""``prefstudy fit-teacher``: B-Pref teacher parameters fitted to each participant's labels by maximum likelihood.

The model is exactly the one :class:`trainer.teachers.ScriptedTeacher` samples from, for a pair with per-step true
rewards r0, r1 (H steps), undiscounted returns R0, R1, myopic returns G0, G1 (weights ``gamma ** (H - 1 - t)``) and
margin m:

1. skip (``eps_skip > 0``): skipped, with probability 1, unless ``max(R0, R1) > eps_skip * m``;
2. equal (``eps_equal > 0``): an answered pair with ``|R0 - R1| < eps_equal * m`` is labelled 0.5, probability 1;
3. otherwise ``p = P(sigma1 preferred) = sigmoid(beta (G1 - G0))``, or for ``beta = inf`` 1, 0 or 1/2 (a tie);
4. the drawn label is flipped with probability ``eps_mistake``: ``P(y = 1) = eps + (1 - 2 eps) p``.

The thresholds make the likelihood piecewise constant in them and zero for a label they cannot produce, so they are
fitted first, each over the candidate values the data allow (0, i.e. the rule off, and the midpoints of the sorted
statistics ``max(R0, R1) / m`` and ``|R0 - R1| / m``): the estimate is the smallest candidate that explains the most
labels (maximum likelihood when every label can be explained, and under the lapse rate below when not; the labels
no threshold explains are counted as ``inconsistent``). beta, eps_mistake and gamma are then fitted on the
answered, not-equal pairs: for each gamma of a grid and each beta of a log grid (and beta = inf), the likelihood is
concave in eps_mistake, which is maximised exactly; the best grid point is refined by L-BFGS-B.

95% intervals are profile-likelihood intervals: the values whose profile log-likelihood (the other parameters
maximised, on the grids and then continuously) is within ``chi2_1(0.95) / 2 = 1.92`` of the maximum. For a threshold
the likelihood is extended by a lapse rate per rule (each label of the rule flipped with a probability fitted to the
data), which keeps it finite when some labels no threshold explains: with every label explained the interval is the
hull of the values that explain them all, with inconsistent labels it widens with them. A threshold is a change
point, so its cut is chi2_2(0.95) / 2 = 3.00 (:data:`THRESHOLD_CUT`, calibrated by simulation), not 1.92. A threshold
whose estimate explains under half of its labels is reported as not identified.

The margin of a pair is ``--margin`` when given, else a ``margin`` column of the release where it has a value, else
the mean undiscounted return of the segments of the pair's feedback session (``run_id``, ``session``). That last one
is an estimate, and a biased one: the trainer's margin is the mean return of the last 10 training episodes scaled to a
segment, while a session's segments are chosen (by disagreement) from the last 100 episodes. The file then says so
(``margin_estimated``, ``warnings``) and so does the table. A margin is needed only where a threshold is fitted
(a participant with skip or equal labels).

The teacher file (JSON, ``format`` :data:`FORMAT`) holds, per participant (the release's salted hash) and pooled
(``all``), and with ``--by-arm`` per arm pooled (``arms``, keys ``all@<arm>``): ``teacher`` (the five
:class:`~trainer.teachers.TeacherParams` fields; beta may be the string "inf"), ``params`` (estimate, ``ci`` [lo, hi],
``identified``, ``note``, per parameter), counts, ``inconsistent`` labels, label statistics, the preference labels'
log-likelihood; and at the top the study version hash(es), the source, the margin rule (and whether it is
estimated), warnings and the interval method.
``prefstudy train --teacher fitted:FILE[#participant]`` reads it (:func:`trainer.teachers.load_fitted`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from trainer.teachers import FITTED_FORMAT, TeacherParams, preference_probability, true_segment_returns

FORMAT = FITTED_FORMAT
CHI2_HALF = 1.920729410347062
"""chi2 with one degree of freedom, 0.95 quantile, halved: the profile-likelihood drop of a 95% interval."""
THRESHOLD_CUT = math.log(20.0)
"""The profile drop of a threshold's 95% interval, chi2_2(0.95) / 2 = ln 20 = 3.00: a threshold is a change point, its
likelihood-ratio statistic is not chi2_1 (with 5% lapses, 600 labels, the chi2_1 cut covered the true threshold in
89% of 300 simulated replications, this one in 95%; tests/trainer/test_fit_teacher.py checks it)."""
GAMMAS = np.round(np.concatenate([np.arange(1.0, 0.495, -0.02), np.arange(0.45, 0.04, -0.05)]), 4)
"""The gamma grid, largest first (so a tie prefers the least myopic teacher)."""
BETA_DECADES = (-2.0, 3.0, 61)
"""The finite beta grid: logspace over these decades, divided by the median |G1 - G0| of the fitted pairs."""
EPS_GRID = np.linspace(0.0, 1.0, 101)
PARAMS = ("beta", "eps_mistake", "gamma", "eps_skip", "eps_equal")

FloatArray = npt.NDArray[np.float64]


@dataclass
class FitTeacherOptions:
    """``prefstudy fit-teacher``: fit B-Pref teachers (beta, eps_mistake, eps_skip, eps_equal, gamma) to each
    participant of a study release by maximum likelihood, with 95% profile-likelihood intervals."""

    release: str | None = None
    """A release directory (prefstudy release --out DIR) holding pairs.parquet; or the path of a Parquet file."""
    study: str | None = None
    """Study slug: build its release with `prefstudy release` into a temporary directory, then fit (the prefstudy
    dispatcher does this, from the server's database as export reads it)."""
    out: str = "teacher.json"
    """The teacher file written (JSON); also printed as a table. An existing file is refused without --force."""
    force: bool = False
    """Overwrite an existing --out (runs trained with the old file then refuse to resume: they record its sha256)."""
    margin: float = 0.0
    """Margin of the skip/equal thresholds for every pair (0: the release's margin column, else each session's mean
    segment return)."""
    by_arm: bool = False
    """Also fit each participant per arm (keys <participant>@<arm>) and each arm pooled (all@<arm>, under arms)."""


# =============================================================================================================
# Data
# =============================================================================================================


@dataclass
class Pairs:
    """Labelled pairs: per-step true rewards (left-padded with zeros to a common length), labels, margins."""

    rewards0: FloatArray
    """[n, H] per-step true rewards of segment 0 (zeros before a shorter segment's first step)."""
    rewards1: FloatArray
    y: FloatArray
    """[n] 0 = segment 0 preferred, 1 = segment 1, 0.5 = equal, NaN = skipped."""
    margin: FloatArray
    """[n] the margin the thresholds scale (positive)."""

    def __len__(self) -> int:
        return int(self.y.shape[0])

    def subset(self, mask: npt.NDArray[np.bool_]) -> Pairs:
        return Pairs(self.rewards0[mask], self.rewards1[mask], self.y[mask], self.margin[mask])


def pad_rewards(rows: list[Any], where: str) -> FloatArray:
    """Per-step rewards of each row (lists of floats, possibly of different lengths) as [n, H_max], left-padded with
    zeros: both the undiscounted and the myopic returns (the last step weighs 1) are unchanged by it."""
    arrays = []
    for i, r in enumerate(rows):
        a = np.asarray(r if r is not None else [], dtype=np.float64).reshape(-1)
        if a.size == 0:
            raise ValueError(f"{where}: row {i} has no per-step rewards")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: row {i} has non-finite rewards")
        arrays.append(a)
    h = max((a.size for a in arrays), default=1)
    out = np.zeros((len(arrays), h))
    for i, a in enumerate(arrays):
        out[i, h - a.size :] = a
    return out


REQUIRED = ("participant", "kind", "y", "privileged_reward0", "privileged_reward1")


def read_release(path: str | Path) -> tuple[Any, int]:
    """The query rows of a release's ``pairs.parquet`` that carry both segments' per-step rewards (a pandas
    DataFrame), and how many query rows were left out for lacking them (a pair uploaded without its segments);
    raises ValueError naming what is wrong."""
    import pandas as pd

    p = Path(path)
    f = p / "pairs.parquet" if p.is_dir() else p
    if not f.exists():
        raise ValueError(f"{f}: no such file (give --release a directory written by `prefstudy release`)")
    try:
        df = pd.read_parquet(f)
    except Exception as e:  # pyarrow raises its own types for a file that is not Parquet
        raise ValueError(f"{f}: not a readable Parquet file ({e})") from None
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise ValueError(f"{f}: missing column(s) {', '.join(missing)} (the release contract's {', '.join(REQUIRED)})")
    df = df[df["kind"] == "query"].reset_index(drop=True)
    if df.empty:
        raise ValueError(f"{f}: no query rows (kind == 'query') to fit")
    has = df["privileged_reward0"].map(has_values) & df["privileged_reward1"].map(has_values)
    dropped = int((~has).sum())
    df = df[has].reset_index(drop=True)
    if df.empty:
        raise ValueError(f"{f}: no query row has both segments' per-step rewards (privileged_reward0/1)")
    y = df["y"].to_numpy(dtype=np.float64, na_value=np.nan)
    bad = ~(np.isnan(y) | np.isin(y, (0.0, 0.5, 1.0)))
    if bad.any():
        raise ValueError(f"{f}: y must be 0, 1, 0.5 or null (skip); row {int(np.flatnonzero(bad)[0])} has {y[bad][0]}")
    return df, dropped


def has_values(cell: Any) -> bool:
    """A Parquet list cell holds at least one value (not null, not empty)."""
    return cell is not None and not (isinstance(cell, float) and math.isnan(cell)) and len(cell) > 0


def pairs_of(df: Any, margin: float = 0.0, where: str = "pairs") -> tuple[Pairs, str, int]:
    """The rows of ``df`` as :class:`Pairs`, with the margin rule used (see the module docstring) and how many pairs'
    margins are the session-mean estimate (a margin column's missing values are estimated too)."""
    r0 = pad_rewards(list(df["privileged_reward0"]), f"{where}: privileged_reward0")
    r1 = pad_rewards(list(df["privileged_reward1"]), f"{where}: privileged_reward1")
    if r0.shape != r1.shape:
        h = max(r0.shape[1], r1.shape[1])
        r0 = np.pad(r0, ((0, 0), (h - r0.shape[1], 0)))
        r1 = np.pad(r1, ((0, 0), (h - r1.shape[1], 0)))
    y = df["y"].to_numpy(dtype=np.float64, na_value=np.nan)
    seg = 0.5 * (r0.sum(axis=1) + r1.sum(axis=1))
    keys = [c for c in ("run_id", "session") if c in df.columns]
    if keys:
        est = df.assign(_seg=seg).groupby(keys, dropna=False)["_seg"].transform("mean").to_numpy(dtype=np.float64)
        est_rule = f"mean segment return per {' and '.join(keys)}"
    else:
        est, est_rule = np.full(len(df), float(seg.mean())), "mean segment return of all pairs"
    if margin > 0:
        return Pairs(r0, r1, y, np.full(len(df), float(margin))), f"constant {margin:g} (--margin)", 0
    if "margin" in df.columns:
        m = pd_floats(df["margin"])
        missing = ~np.isfinite(m)
        if not missing.any():
            return Pairs(r0, r1, y, m), "the release's margin column", 0
        rule = f"the release's margin column; {int(missing.sum())} pair(s) without one: {est_rule}"
        return Pairs(r0, r1, y, np.where(missing, est, m)), rule, int(missing.sum())
    return Pairs(r0, r1, y, est), est_rule, len(df)


def pd_floats(col: Any) -> FloatArray:
    """A pandas column as float64 with NaN for missing values (nullable dtypes included)."""
    return np.asarray(col.astype("Float64").to_numpy(dtype=np.float64, na_value=np.nan), dtype=np.float64)


# =============================================================================================================
# The likelihood
# =============================================================================================================


def returns(rewards: FloatArray, gamma: float) -> FloatArray:
    """``sum_t gamma ** (H - 1 - t) r_t`` per row: the teacher's own arithmetic (gamma 1 is the plain sum)."""
    return true_segment_returns(rewards, float(gamma))


def label_probabilities(pairs: Pairs, params: TeacherParams) -> FloatArray:
    """P(the observed label | the pair, params) under ScriptedTeacher's rules, per pair (0 where impossible)."""
    r0, r1 = returns(pairs.rewards0, 1.0), returns(pairs.rewards1, 1.0)
    skip_thr, equal_thr = params.eps_skip * pairs.margin, params.eps_equal * pairs.margin
    answered = np.maximum(r0, r1) > skip_thr if params.eps_skip > 0 else np.ones(len(pairs), dtype=bool)
    equal = np.abs(r0 - r1) < equal_thr if params.eps_equal > 0 else np.zeros(len(pairs), dtype=bool)
    g0, g1 = returns(pairs.rewards0, params.gamma), returns(pairs.rewards1, params.gamma)
    p1 = pref_probability(g1 - g0, params.beta)
    py1 = params.eps_mistake + (1.0 - 2.0 * params.eps_mistake) * p1
    y = pairs.y
    out = np.where(y == 1.0, py1, np.where(y == 0.0, 1.0 - py1, 0.0))
    out = np.where(equal, (y == 0.5).astype(np.float64), out)
    return np.where(answered, out, np.isnan(y).astype(np.float64))


def log_likelihood(pairs: Pairs, params: TeacherParams) -> float:
    """Sum of the log-probabilities of the observed labels (``-inf`` when one is impossible)."""
    with np.errstate(divide="ignore"):
        return float(np.log(label_probabilities(pairs, params)).sum())


def pref_probability(diff: FloatArray, beta: float) -> FloatArray:
    """P(sigma1 preferred) given ``G1 - G0``: Bradley-Terry for finite beta > 0, 1/0/0.5 for beta = inf."""
    if math.isinf(beta) or beta <= 0:
        return np.where(diff > 0, 1.0, np.where(diff < 0, 0.0, 0.5))
    return preference_probability(np.zeros_like(diff), diff, beta)


def best_eps(p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """For each row of ``p`` ([K, n]: P(observed label before a flip)), the eps in [0, 1] maximising
    ``sum log(p + eps (1 - 2p))`` (concave in eps) and that maximum. Safeguarded Newton on the derivative, on the
    rows not yet converged."""
    p = np.atleast_2d(p)
    a = 1.0 - 2.0 * p  # d/d eps of L = p + eps (1 - 2p)

    def grad(rows: npt.NDArray[np.intp], e: FloatArray) -> tuple[FloatArray, FloatArray]:
        ar = a[rows]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            q = np.where(ar == 0.0, 0.0, ar / (p[rows] + e[:, None] * ar))
            return q.sum(axis=1), -(q * q).sum(axis=1)

    k = p.shape[0]
    every = np.arange(k)
    g_lo, _ = grad(every, np.zeros(k))
    g_hi, _ = grad(every, np.ones(k))
    e = np.where(g_lo > 0, np.where(g_hi >= 0, 1.0, 0.5), 0.0)  # g_lo <= 0 (or nan: flat): eps 0
    active = np.flatnonzero((g_lo > 0) & (g_hi < 0))
    lo, hi = np.zeros(active.size), np.ones(active.size)
    x = np.full(active.size, 0.1)
    for _ in range(200):
        if active.size == 0:
            break
        g, h = grad(active, x)
        up = g > 0
        lo, hi = np.where(up, x, lo), np.where(up, hi, x)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = x - g / h
        nxt = np.where((step > lo) & (step < hi) & np.isfinite(step), step, 0.5 * (lo + hi))
        done = (np.abs(nxt - x) < 1e-12) | (hi - lo < 1e-12)
        x = nxt
        e[active[done]] = x[done]
        active, lo, hi, x = active[~done], lo[~done], hi[~done], x[~done]
    e[active] = x
    with np.errstate(divide="ignore"):
        return e, np.log(p + e[:, None] * a).sum(axis=1)


# =============================================================================================================
# Fitting
# =============================================================================================================


@dataclass
class Estimate:
    """One parameter's estimate, 95% interval and whether the data identify it."""

    value: float
    lo: float
    hi: float
    identified: bool
    note: str = ""

    def as_json(self) -> dict[str, Any]:
        return {"estimate": jnum(self.value), "ci": [jnum(self.lo), jnum(self.hi)], "identified": self.identified}


def jnum(x: float) -> float | str:
    """A float for JSON: inf as the string "inf" (JSON has no infinity)."""
    return "inf" if math.isinf(x) and x > 0 else float(x)


@dataclass
class Fit:
    """A fitted teacher: parameters with intervals, counts and label statistics."""

    params: TeacherParams
    estimates: dict[str, Estimate]
    n_labels: int
    n_skip: int
    n_equal: int
    n_preference: int
    inconsistent_skip: int
    inconsistent_equal: int
    no_margin: int
    """Pairs without a positive margin (and without a skip/equal label), left out of the threshold fits."""
    preference_log_likelihood: float
    """The log-likelihood at the estimate of the answered, not-equal labels the thresholds leave to the preference
    (beta, eps_mistake, gamma). The skip and equal labels the thresholds explain add log 1 = 0, so with no
    ``inconsistent`` label it is the log-likelihood of every label; with one the full likelihood is 0."""
    agreement: float
    """Fraction of the 0/1 labels that agree with the preference of the higher undiscounted return (ties: 1/2)."""

    def as_json(self) -> dict[str, Any]:
        p = self.params
        est = {}
        for name in PARAMS:
            e = self.estimates[name]
            est[name] = e.as_json() | ({"note": e.note} if e.note else {})
        return {
            "teacher": {
                "beta": jnum(p.beta),
                "gamma": p.gamma,
                "eps_mistake": p.eps_mistake,
                "eps_skip": p.eps_skip,
                "eps_equal": p.eps_equal,
            },
            "params": est,
            "n_labels": self.n_labels,
            "n_skip": self.n_skip,
            "n_equal": self.n_equal,
            "n_preference": self.n_preference,
            "inconsistent": {"skip": self.inconsistent_skip, "equal": self.inconsistent_equal},
            "no_margin": self.no_margin,
            "preference_log_likelihood": self.preference_log_likelihood,
            "stats": {
                "skip_rate": self.n_skip / self.n_labels,
                "equal_rate": self.n_equal / max(self.n_labels - self.n_skip, 1),
                "agreement": None if math.isnan(self.agreement) else self.agreement,
            },
        }


def lapse_profile(v: npt.NDArray[np.int_], n: int) -> FloatArray:
    """The log-likelihood of a threshold that leaves ``v`` of ``n`` labels unexplained, maximised over a lapse rate
    ``lam`` in [0, 1/2] (each label of the rule flipped with probability ``lam``): ``v log lam + (n - v) log(1 - lam)``
    at ``lam = min(v / n, 1/2)`` (0 log 0 = 0). With every label explained it is 0, the threshold model's own."""
    lam = np.minimum(v / max(n, 1), 0.5)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(v > 0, v * np.log(lam), 0.0)
        b = np.where(n - v > 0, (n - v) * np.log1p(-lam), 0.0)
    return np.asarray(a + b, dtype=np.float64)


def fit_threshold(stat: FloatArray, positive: npt.NDArray[np.bool_], above: bool, name: str) -> tuple[Estimate, int]:
    """A threshold t in [0, 1] (0: the rule off) for the rule ``positive iff stat <= t`` (``above`` False: skip,
    answered iff stat > t) or ``positive iff stat < t`` (``above`` True: equal). Returns the estimate with its
    interval and the number of labels the estimate cannot explain.

    The estimate is the smallest candidate that explains the most labels. The interval is a 95% profile-likelihood
    interval under a lapse rate per rule (:func:`lapse_profile`): the candidates within :data:`THRESHOLD_CUT` of the
    best, widened to the neighbouring statistics. When every label is explained (and n >= 8) that is the hull of the
    values that explain them all; inconsistent labels widen it instead of shrinking it to a gap between two
    statistics.
    Not identified (``identified`` False, a note) when there are no labels of the rule's kind, when the interval
    spans [0, 1], or when the estimate explains fewer than half of the labels of its kind."""
    n = stat.size
    what = "skip" if name == "eps_skip" else "equal"
    if n == 0:
        return Estimate(0.0, 0.0, 1.0, False, f"no labels to fit {name}"), 0
    vals = np.unique(stat)
    mids = (vals[:-1] + vals[1:]) / 2 if vals.size > 1 else np.empty(0)
    cands = [0.0, *[float(m) for m in mids if 0.0 < m < 1.0], 1.0]
    if np.any(vals <= 0) and np.any((vals > 0) & (vals < 1)):
        cands.append(float(vals[vals > 0].min()) / 2)
    cands = sorted(set(cands))

    def predicted(t: float) -> npt.NDArray[np.bool_]:
        if t == 0.0:
            return np.zeros(n, dtype=bool)
        return stat < t if above else stat <= t

    v = np.array([int(np.count_nonzero(predicted(t) != positive)) for t in cands])
    best = int(v.min())
    t_hat = cands[int(np.flatnonzero(v == best)[0])]
    prof = lapse_profile(v, n)
    opt = [t for t, ok in zip(cands, prof >= prof.max() - THRESHOLD_CUT - 1e-9, strict=True) if ok]
    # the hull of the candidates inside: each stands for the values between its neighbouring statistics
    lo_c, hi_c = opt[0], opt[-1]
    below = vals[vals < lo_c] if above else vals[vals <= lo_c]
    lo = 0.0 if lo_c == 0.0 else float(max(below.max(), 0.0)) if below.size else 0.0
    over = vals[vals >= hi_c] if above else vals[vals > hi_c]
    hi = 1.0 if hi_c >= 1.0 else float(min(over.min(), 1.0)) if over.size else 1.0
    n_pos = int(positive.sum())
    if n_pos == 0:
        return Estimate(t_hat, 0.0, hi, False, f"no {what} labels: {name} is at most {hi:.4g}; fitted as 0 (off)"), 0
    explained = int(np.count_nonzero(predicted(t_hat) & positive))
    if 2 * explained < n_pos:
        note = (
            f"the estimate explains only {explained} of the {n_pos} {what} labels ({best} of {n} labels unexplained):"
            f" these {what} answers do not follow a threshold of the margin"
        )
        return Estimate(t_hat, lo, hi, False, note), best
    if lo <= 0.0 and hi >= 1.0:
        return Estimate(t_hat, lo, hi, False, f"the labels do not bound {name} (any value in [0, 1] fits)"), best
    note = f"{best} of {n} labels unexplained (lapse rate {best / n:.3g}; see inconsistent)" if best else ""
    return Estimate(t_hat, lo, hi, True, note), best


def interval(
    grid: FloatArray, prof: FloatArray, top: float, profile: Callable[[float], float], iters: int = 8
) -> tuple[float, float] | None:
    """The 95% profile interval from a profile on ``grid`` (increasing): the outermost grid points within CHI2_HALF
    of ``top``, each end then moved to where ``profile`` (the profile log-likelihood at a value) crosses the cut,
    by bisection between the last point inside and the first outside (the grid's ends bound it). None when no grid
    point clears the cut."""
    cut = top - CHI2_HALF
    inside = np.flatnonzero(prof >= cut - 1e-9)
    if inside.size == 0:
        return None
    i, j = int(inside[0]), int(inside[-1])
    # the grid's profile is a lower bound of the profile (the others maximised on grids): walk out while the
    # profile itself still clears the cut
    while i > 0 and profile(float(grid[i - 1])) >= cut - 1e-9:
        i -= 1
    while j < grid.size - 1 and profile(float(grid[j + 1])) >= cut - 1e-9:
        j += 1

    def cross(a: float, b: float) -> float:  # profile(a) >= cut > profile(b)
        for _ in range(iters):
            mid = 0.5 * (a + b)
            if profile(mid) >= cut - 1e-9:
                a = mid
            else:
                b = mid
        return 0.5 * (a + b)

    lo = float(grid[0]) if i == 0 else cross(float(grid[i]), float(grid[i - 1]))
    hi = float(grid[-1]) if j == grid.size - 1 else cross(float(grid[j]), float(grid[j + 1]))
    return lo, hi


def with_point(grid: FloatArray, prof: FloatArray, x: float, v: float) -> tuple[FloatArray, FloatArray]:
    """``grid`` and ``prof`` with the point (x, v) inserted in order (the refined maximum between grid points)."""
    k = int(np.searchsorted(grid, x))
    return np.insert(grid, k, x), np.insert(prof, k, v)


def fit_preferences(r0: FloatArray, r1: FloatArray, sign: FloatArray) -> tuple[dict[str, Estimate], float]:
    """beta, eps_mistake and gamma from the answered, not-equal pairs: per-step rewards ``r0``, ``r1`` and
    ``sign`` = +1 where sigma1 was chosen, -1 where sigma0 was. Returns the estimates and the log-likelihood.

    Profiles maximise over the other two parameters: on the grids (eps exactly), then continuously from the best
    grid point (log beta and gamma bounded by the grids' ends), so the interval ends are where the profile itself
    drops by 1.92."""
    n = sign.size
    if n == 0:
        none = "no answered, not-equal labels"
        return {
            "beta": Estimate(math.inf, 0.0, math.inf, False, none + ": fitted as inf (deterministic)"),
            "eps_mistake": Estimate(0.0, 0.0, 1.0, False, none + ": fitted as 0"),
            "gamma": Estimate(1.0, float(GAMMAS.min()), 1.0, False, none + ": fitted as 1"),
        }, 0.0

    def signed(g: float) -> FloatArray:
        return sign * (returns(r1, g) - returns(r0, g))

    d1 = signed(1.0)
    scale = float(np.median(np.abs(d1[d1 != 0]))) if np.any(d1 != 0) else 1.0
    betas = np.logspace(BETA_DECADES[0], BETA_DECADES[1], int(BETA_DECADES[2])) / scale
    grid_b = np.concatenate([[math.inf], betas])  # inf first: a tie prefers the deterministic teacher
    diffs = [signed(float(g)) for g in GAMMAS]
    ll = np.empty((GAMMAS.size, grid_b.size))
    eps = np.empty_like(ll)
    for k, d in enumerate(diffs):
        eps[k], ll[k] = best_eps(np.stack([pref_probability(d, b) for b in grid_b]))
    gi, bi = (int(i) for i in np.unravel_index(int(np.argmax(ll)), ll.shape))
    top = float(ll[gi, bi])
    beta_hat, gamma_hat, eps_hat = float(grid_b[bi]), float(GAMMAS[gi]), float(eps[gi, bi])
    if math.isfinite(beta_hat):
        beta_hat, gamma_hat, eps_hat, top = refine(r0, r1, sign, beta_hat, gamma_hat, eps_hat, top, betas)
    cut = top - CHI2_HALF

    g_min = float(GAMMAS.min())
    lb_lo, lb_hi = math.log(float(betas[0])), math.log(float(betas[-1]))

    def eps_max(d: FloatArray, b: float) -> float:
        return float(best_eps(pref_probability(d, b)[None])[1][0])

    def ll_fixed_eps(g: float, b: float, e: float) -> float:
        p = pref_probability(signed(g), b)
        with np.errstate(divide="ignore"):
            return float(np.log(p + e * (1.0 - 2.0 * p)).sum())

    # Profiles: the best grid point, then the others maximised continuously from it (log beta and gamma bounded by
    # the grids' ends; eps exactly), so an interval's end is where the true profile crosses the cut
    def prof_gamma(g: float) -> float:
        from scipy.optimize import minimize_scalar

        d = signed(g)
        vals = best_eps(np.stack([pref_probability(d, b) for b in grid_b]))[1]
        k = 1 + int(np.argmax(vals[1:]))  # the best finite beta (inf is vals[0])
        lo_k, hi_k = math.log(float(grid_b[max(k - 1, 1)])), math.log(float(grid_b[min(k + 1, grid_b.size - 1)]))
        res = minimize_scalar(lambda lb: -eps_max(d, math.exp(lb)), bounds=(lo_k, hi_k), method="bounded")
        return max(float(vals.max()), -float(res.fun))

    def prof_log_beta(lb: float) -> float:
        from scipy.optimize import minimize_scalar

        b = math.exp(lb)
        vals = best_eps(np.stack([pref_probability(d, b) for d in diffs]))[1]
        k = int(np.argmax(vals))
        g_lo, g_hi = float(GAMMAS[min(k + 1, GAMMAS.size - 1)]), float(GAMMAS[max(k - 1, 0)])
        res = minimize_scalar(lambda g: -eps_max(signed(g), b), bounds=(g_lo, g_hi), method="bounded")
        return max(float(vals.max()), -float(res.fun))

    # eps: only (gamma, beta) whose own profiles clear the cut can reach it (LL(g, b, e) <= max_e LL(g, b, e));
    # the refined maximum is one of them
    at = list(zip(*np.nonzero(ll >= cut - 1e-9), strict=True))
    cand_gb = [(float(GAMMAS[a]), float(grid_b[b])) for a, b in at] + [(gamma_hat, beta_hat)]
    p_top = np.stack(
        [*(pref_probability(diffs[a], float(grid_b[b])) for a, b in at), pref_probability(signed(gamma_hat), beta_hat)]
    )

    def prof_eps_grid(e: float) -> float:
        with np.errstate(divide="ignore"):
            return float(np.log(p_top + e * (1.0 - 2.0 * p_top)).sum(axis=1).max())

    def prof_eps(e: float) -> float:
        from scipy.optimize import minimize

        with np.errstate(divide="ignore"):
            vals = np.log(p_top + e * (1.0 - 2.0 * p_top)).sum(axis=1)
        k = int(np.argmax(vals))
        g0, b0 = cand_gb[k]
        if not math.isfinite(b0):
            return float(vals[k])

        def nll(x: FloatArray) -> float:
            v = -ll_fixed_eps(float(x[1]), math.exp(float(x[0])), e)
            return v if math.isfinite(v) else 1e300

        res = minimize(nll, np.array([math.log(b0), g0]), method="L-BFGS-B", bounds=[(lb_lo, lb_hi), (g_min, 1.0)])
        return max(float(vals[k]), -float(res.fun))

    # beta: the finite grid ascending (log scale), inf apart
    prof_inf = float(ll[:, 0].max())
    log_b, prof_b = np.log(betas), ll[:, 1:].max(axis=0)
    if math.isfinite(beta_hat):
        log_b, prof_b = with_point(log_b, prof_b, math.log(beta_hat), top)
    span = interval(log_b, prof_b, top, prof_log_beta)
    if span is None:  # only inf clears the cut
        beta_lo, beta_hi = float(betas[-1]), math.inf
    else:
        beta_lo = 0.0 if span[0] <= log_b[0] else math.exp(span[0])
        beta_hi = math.inf if prof_inf >= cut else math.exp(span[1])
    # gamma
    g_grid, prof_g = with_point(GAMMAS[::-1].copy(), ll.max(axis=1)[::-1].copy(), gamma_hat, top)
    g_span = interval(g_grid, prof_g, top, prof_gamma) or (gamma_hat, gamma_hat)
    # eps
    e_grid = np.union1d(EPS_GRID, [eps_hat])
    e_prof = np.array([prof_eps_grid(float(e)) for e in e_grid])
    e_span = interval(e_grid, e_prof, top, prof_eps) or (eps_hat, eps_hat)

    est = {
        "beta": Estimate(beta_hat, min(beta_lo, beta_hat), max(beta_hi, beta_hat), True),
        "eps_mistake": Estimate(eps_hat, min(e_span[0], eps_hat), max(e_span[1], eps_hat), True),
        "gamma": Estimate(gamma_hat, min(g_span[0], gamma_hat), max(g_span[1], gamma_hat), True),
    }
    if beta_lo == 0.0 and math.isinf(beta_hi):
        est["beta"].identified = False
        est["beta"].note = "the labels do not depend on the return difference enough to bound beta"
    elif math.isinf(beta_hi):
        est["beta"].note = f"at least {beta_lo:.4g}: the deterministic limit (inf) is inside the interval"
    if e_span[0] <= 0.0 and e_span[1] >= 1.0:
        est["eps_mistake"].identified = False
        est["eps_mistake"].note = "any mistake rate fits these labels"
    if g_span[0] <= float(GAMMAS.min()) and g_span[1] >= 1.0:
        est["gamma"].identified = False
        est["gamma"].note = "the labels do not tell myopic from far-sighted weighting"
    return est, top


def refine(
    r0: FloatArray,
    r1: FloatArray,
    sign: FloatArray,
    beta: float,
    gamma: float,
    eps: float,
    top: float,
    betas: FloatArray,
) -> tuple[float, float, float, float]:
    """L-BFGS-B from the best grid point over (log beta, eps, gamma), gamma within one grid step of it; kept when
    better. Returns beta, gamma, eps and the log-likelihood."""
    from scipy.optimize import minimize

    gi = int(np.argmin(np.abs(GAMMAS - gamma)))
    g_lo, g_hi = float(GAMMAS[min(gi + 1, GAMMAS.size - 1)]), float(GAMMAS[max(gi - 1, 0)])

    def nll(x: FloatArray) -> float:
        d = sign * (returns(r1, float(x[2])) - returns(r0, float(x[2])))
        p = pref_probability(d, math.exp(float(x[0])))
        with np.errstate(divide="ignore"):
            v = -float(np.log(p + float(x[1]) * (1.0 - 2.0 * p)).sum())
        return v if math.isfinite(v) else 1e300

    x0 = np.array([math.log(beta), min(max(eps, 1e-6), 1 - 1e-6), gamma])
    bounds = [(math.log(betas[0]), math.log(betas[-1])), (0.0, 1.0), (g_lo, g_hi)]
    res = minimize(nll, x0, method="L-BFGS-B", bounds=bounds)
    if -float(res.fun) > top:
        return math.exp(float(res.x[0])), float(res.x[2]), float(res.x[1]), -float(res.fun)
    return beta, gamma, eps, top


def fit(pairs: Pairs, describe: Callable[[int], str] | None = None) -> Fit:
    """Fit a B-Pref teacher to ``pairs`` (see the module docstring); raises ValueError for no pairs, or for a
    skipped or equal pair whose margin is not a positive number (the thresholds are fractions of the margin; other
    pairs without one are left out of the threshold fits, counted in ``no_margin``). ``describe(i)`` names pair i in
    that message (participant, run, session, pair id)."""
    n = len(pairs)
    if n == 0:
        raise ValueError("no labelled pairs to fit")
    r0, r1 = returns(pairs.rewards0, 1.0), returns(pairs.rewards1, 1.0)
    y = pairs.y
    skipped = np.isnan(y)
    ok = np.isfinite(pairs.margin) & (pairs.margin > 0)
    needs = ~ok & (skipped | (y == 0.5))
    if needs.any():
        bad = int(np.flatnonzero(needs)[0])
        where = describe(bad) if describe is not None else f"pair {bad}"
        what = "skipped" if skipped[bad] else "labelled equal"
        raise ValueError(
            f"the margin of {where} is {float(pairs.margin[bad])}, and the pair is {what}: the skip/equal "
            "thresholds need a positive margin (give --margin M, or a release with a margin column)"
        )
    # pairs without a margin and without a skip/equal label are left out of the threshold fits only
    safe_m = np.where(ok, pairs.margin, 1.0)
    skip_est, bad_skip = fit_threshold((np.maximum(r0, r1) / safe_m)[ok], skipped[ok], False, "eps_skip")
    s = skip_est.value
    answered_model = np.maximum(r0, r1) > s * pairs.margin if s > 0 else np.ones(n, dtype=bool)
    labelled = ~skipped
    b = np.abs(r0 - r1) / safe_m
    equal_est, bad_equal = fit_threshold(b[labelled & ok], y[labelled & ok] == 0.5, True, "eps_equal")
    q = equal_est.value
    equal_model = b < q if q > 0 else np.zeros(n, dtype=bool)
    pref = labelled & (y != 0.5) & answered_model & ~equal_model
    sign = np.where(y[pref] == 1.0, 1.0, -1.0)
    est, ll = fit_preferences(pairs.rewards0[pref], pairs.rewards1[pref], sign)
    est["eps_skip"], est["eps_equal"] = skip_est, equal_est
    params = TeacherParams(
        beta=est["beta"].value,
        gamma=est["gamma"].value,
        eps_mistake=float(np.clip(est["eps_mistake"].value, 0.0, 1.0)),
        eps_skip=s,
        eps_equal=q,
    )
    binary = labelled & (y != 0.5)
    truth = np.where(r1 > r0, 1.0, np.where(r0 > r1, 0.0, 0.5))[binary]
    agree = np.where(truth == 0.5, 0.5, (truth == y[binary]).astype(np.float64))
    return Fit(
        params=params,
        estimates=est,
        n_labels=n,
        n_skip=int(skipped.sum()),
        n_equal=int((y == 0.5).sum()),
        n_preference=int(pref.sum()),
        inconsistent_skip=bad_skip,
        inconsistent_equal=bad_equal,
        no_margin=int((~ok).sum()),
        preference_log_likelihood=ll,
        agreement=float(agree.mean()) if agree.size else float("nan"),
    )


# =============================================================================================================
# The command
# =============================================================================================================


def describer(df: Any, mask: npt.NDArray[np.bool_]) -> Callable[[int], str]:
    """Names pair i of ``df[mask]`` in a message: its participant, run_id, session and pair_id (those present)."""
    rows = np.flatnonzero(mask)

    def describe(i: int) -> str:
        row = df.iloc[int(rows[i])]
        parts = [f"{c} {row[c]}" for c in ("participant", "run_id", "session", "pair_id") if c in df.columns]
        return "the pair of " + ", ".join(parts) if parts else f"pair {int(rows[i])}"

    return describe


MARGIN_WARNING = (
    "the margin is estimated ({rule}), not the trainer's (the mean return of its last 10 training episodes, scaled "
    "to a segment, which a release without a margin column does not hold): the skip/equal thresholds are fractions "
    "of this estimate, biased by the ratio of the two margins. Give --margin M or a release with a margin column."
)


def fit_release(df: Any, opts: FitTeacherOptions, source: str) -> dict[str, Any]:
    """The teacher file's content for the query rows ``df`` of a release."""
    pairs, rule, n_estimated = pairs_of(df, opts.margin, source)
    parts = df["participant"].astype(str).to_numpy()
    groups: dict[str, npt.NDArray[np.bool_]] = {p: parts == p for p in sorted(set(parts))}
    arm_groups: dict[str, npt.NDArray[np.bool_]] = {}
    if opts.by_arm:
        if "arm" not in df.columns:
            raise ValueError(f"{source}: --by-arm needs an arm column")
        arms = df["arm"].astype(str).to_numpy()
        for a in sorted(set(arms)):
            arm_groups[f"all@{a}"] = arms == a
            for p in sorted(set(parts[arms == a])):
                groups[f"{p}@{a}"] = (parts == p) & (arms == a)

    def fitted(mask: npt.NDArray[np.bool_]) -> dict[str, Any]:
        return fit(pairs.subset(mask), describer(df, mask)).as_json()

    fits = {k: fitted(m) for k, m in groups.items()}
    hashes: list[str] = []
    for col in ("study_version_hash", "definition_hash"):
        if col in df.columns:
            hashes = sorted({str(h) for h in df[col].dropna()})
            break
    estimated = n_estimated > 0
    return {
        "format": FORMAT,
        "source": source,
        "study_version_hash": hashes[0] if len(hashes) == 1 else None,
        "study_version_hashes": hashes,
        "margin": rule,
        "margin_estimated": estimated,
        "margin_estimated_pairs": n_estimated,
        "warnings": [MARGIN_WARNING.format(rule=rule)] if estimated else [],
        "interval_method": (
            "95% profile likelihood (drop of chi2_1(0.95)/2 = 1.92 from the maximum, the other parameters maximised); "
            "thresholds: the same under a lapse rate per rule (the hull of the values explaining as many labels as "
            "the estimate when every label is explained)"
        ),
        "participants": fits,
        "arms": {k: fitted(m) for k, m in arm_groups.items()},
        "all": fitted(np.ones(len(df), dtype=bool)),
    }


def fmt(e: dict[str, Any]) -> str:
    def f(x: Any) -> str:
        return "inf" if x == "inf" else f"{x:.3g}"

    mark = "" if e["identified"] else "?"
    return f"{f(e['estimate'])}{mark} [{f(e['ci'][0])}, {f(e['ci'][1])}]"


def table(doc: dict[str, Any]) -> str:
    """The teacher file as a printed table: one row per participant, per arm pooled, then ``all``; ? marks an
    unidentified value; the file's warnings (an estimated margin) follow."""
    head = ["participant", "labels", "skip", "equal", "inconsistent", *PARAMS]
    keyed = [*doc["participants"].items(), *doc.get("arms", {}).items(), ("all", doc["all"])]
    rows = [[k, *cells(v)] for k, v in keyed]
    widths = [max(len(str(r[i])) for r in [head, *rows]) for i in range(len(head))]
    line = "  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))
    body = ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    foot = [
        "estimate [95% interval]; ? = not identified (see the file's notes); inconsistent = skip/equal labels the "
        "fitted thresholds do not explain"
    ]
    foot += [f"WARNING: {w}" for w in doc.get("warnings", [])]
    return "\n".join([line, *body, *foot])


def cells(v: dict[str, Any]) -> list[str]:
    inc = v["inconsistent"]
    return [
        str(v["n_labels"]),
        str(v["n_skip"]),
        str(v["n_equal"]),
        f"{inc['skip']}/{inc['equal']}",
        *(fmt(v["params"][p]) for p in PARAMS),
    ]


def fit_teacher_command(opts: FitTeacherOptions) -> Path:
    """``prefstudy fit-teacher --release DIR``: fit, write the teacher file, print the table."""
    if opts.study and not opts.release:
        raise ValueError(
            "--study is handled by the prefstudy dispatcher (it builds the release first); run `prefstudy fit-teacher "
            "--study SLUG`, or give --release DIR"
        )
    if not opts.release:
        raise ValueError("give --release DIR (a directory written by `prefstudy release`) or --study SLUG")
    if opts.margin < 0 or not math.isfinite(opts.margin):
        raise ValueError(f"--margin must be a positive number (or 0 for the release's), got {opts.margin}")
    out = Path(opts.out)
    if out.exists() and not opts.force:
        raise ValueError(
            f"{out} exists: runs trained with it record its sha256 and refuse to resume once it changes; give "
            "another --out, or --force to overwrite it"
        )
    df, dropped = read_release(opts.release)
    source = f"study {opts.study} (its release)" if opts.study else str(opts.release)
    doc = fit_release(df, opts, source)
    doc["left_out_without_rewards"] = dropped
    if dropped:
        print(f"left out {dropped} query pair(s) without per-step rewards (uploaded without their segments)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(out)
    print(table(doc))
    return out
