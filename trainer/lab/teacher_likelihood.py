"""The likelihood of B-Pref's scripted teacher and its maximum-likelihood fit with profile intervals.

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

The data come as :class:`Pairs`; ``prefstudy fit-teacher`` (:mod:`trainer.lab.fit_teacher`) builds them from a release
and writes the teacher file.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from trainer.teachers import TeacherParams, preference_probability, true_segment_returns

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
