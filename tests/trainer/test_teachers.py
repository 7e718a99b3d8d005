"""Scripted teachers: every rule checked against values computed by hand on small constructed segments.

Convention under test: a label is P(second segment preferred): 0 = first, 1 = second, 0.5 = equal,
NaN = skipped.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from trainer.teachers import (
    EQUAL,
    PREFER_FIRST,
    PREFER_SECOND,
    PRESETS,
    ScriptedTeacher,
    Teacher,
    TeacherAnswer,
    TeacherParams,
    make_teacher,
    preference_probability,
    teacher_from_name,
    true_segment_returns,
)


def _teacher(seed: int = 0, **params: float) -> ScriptedTeacher:
    return ScriptedTeacher(TeacherParams(**params), np.random.default_rng(seed))


def _arr(rows: list[list[float]]) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64)


def _nan_equal(actual: np.ndarray, expected: list[float]) -> None:
    np.testing.assert_array_equal(actual, np.asarray(expected, dtype=np.float32))


# --- convention and oracle ------------------------------------------------------------------------


def test_label_constants_name_the_convention() -> None:
    assert (PREFER_FIRST, PREFER_SECOND, EQUAL) == (0.0, 1.0, 0.5)


def test_oracle_picks_higher_return_second_better_is_one() -> None:
    r0 = _arr([[1, 2, 3], [3, 3, 3], [0, 0, -1]])  # R0 = 6, 9, -1
    r1 = _arr([[2, 2, 3], [1, 1, 1], [0, 0, 0]])  # R1 = 7, 3,  0
    ans = _teacher().label(r0, r1)
    # 7 > 6 -> second (1); 9 > 3 -> first (0); 0 > -1 -> second (1)
    _nan_equal(ans.labels, [PREFER_SECOND, PREFER_FIRST, PREFER_SECOND])
    assert ans.labels.dtype == np.float32 and ans.labels.shape == (3,)
    assert ans.answered.dtype == np.bool_ and ans.answered.all()
    assert (ans.n_answered, ans.n_skipped, len(ans)) == (3, 0, 3)


def test_oracle_accepts_trailing_unit_axis() -> None:
    r0 = _arr([[1, 2], [5, 5]])[:, :, None]  # R0 = 3, 10
    r1 = _arr([[4, 0], [1, 1]])[:, :, None]  # R1 = 4,  2
    _nan_equal(_teacher().label(r0, r1).labels, [1.0, 0.0])


def test_deterministic_for_beta_le_zero_and_inf() -> None:
    r0 = _arr([[1.0], [5.0]])
    r1 = _arr([[2.0], [0.0]])
    for beta in (math.inf, 0.0, -1.0):
        _nan_equal(_teacher(beta=beta).label(r0, r1).labels, [1.0, 0.0])


def test_tie_broken_by_rng_both_outcomes_and_seeded() -> None:
    r0 = _arr([[1, 1]])  # R0 = 2
    r1 = _arr([[2, 0]])  # R1 = 2 -> tie
    outcomes = {float(_teacher(seed).label(r0, r1).labels[0]) for seed in range(50)}
    assert outcomes == {0.0, 1.0}  # never 0.5: a tie is not "equal" for the oracle
    for seed in range(5):
        a = _teacher(seed).label(r0, r1).labels
        b = _teacher(seed).label(r0, r1).labels
        np.testing.assert_array_equal(a, b)
    # Uniform: over n = 4000 ties the share of 1 is ~0.5; sd = sqrt(0.25 / 4000) = 0.0079, tolerance 5 sd.
    n = 4000
    labels = _teacher(123).label(np.ones((n, 2)), np.ones((n, 2))).labels
    assert abs(labels.mean() - 0.5) < 5 * math.sqrt(0.25 / n)


# --- myopic ---------------------------------------------------------------------------------------


def test_segment_returns_by_hand() -> None:
    # gamma = 0.9, H = 3: weights gamma ** (2 - t) = [0.81, 0.9, 1.0]
    r = _arr([[1, 1, 1], [10, 0, 0], [0, 0, 9]])
    np.testing.assert_allclose(true_segment_returns(r, 0.9), [2.71, 8.1, 9.0])  # 0.81+0.9+1; 10*0.81; 9*1
    np.testing.assert_allclose(true_segment_returns(r), [3.0, 10.0, 9.0])


def test_myopic_disagrees_with_undiscounted() -> None:
    # weights [0.81, 0.9, 1.0]
    r0 = _arr([[10, 0, 0], [0, 0, 5]])  # undiscounted 10, 5;  myopic 8.1, 5.0
    r1 = _arr([[0, 0, 9], [6, 0, 0]])  # undiscounted  9, 6;  myopic 9.0, 4.86
    # undiscounted: 10 > 9 -> 0; 6 > 5 -> 1.  myopic: 9.0 > 8.1 -> 1; 5.0 > 4.86 -> 0
    _nan_equal(_teacher().label(r0, r1).labels, [0.0, 1.0])
    _nan_equal(_teacher(gamma=0.9).label(r0, r1).labels, [1.0, 0.0])


# --- skip -----------------------------------------------------------------------------------------


def test_skip_threshold_exact_pairs() -> None:
    t = _teacher(eps_skip=0.1)
    t.set_margin(mean_episode_return=500.0, segment_length=50, episode_length=500)
    # margin = 500 * 50 / 500 = 50; thres_skip = 0.1 * 50 = 5
    assert t.margin == 50.0 and t.thres_skip == pytest.approx(5.0) and t.thres_equal == 0.0
    r0 = _arr([[1, 1], [2, 3], [5, 0.5], [0, 0], [-5, -5]])  # R0 = 2,   5, 5.5,  0, -10
    r1 = _arr([[2, 1], [4, 1], [1, 0], [4, 6], [2, 2]])  # R1 = 3,   5, 1,   10,   4
    # max:                                                          3,   5, 5.5, 10,   4
    # max > 5?                                                      no, no (strict), yes, yes, no
    ans = t.label(r0, r1)
    np.testing.assert_array_equal(ans.answered, [False, False, True, True, False])
    _nan_equal(ans.labels, [np.nan, np.nan, 0.0, 1.0, np.nan])  # 5.5 > 1 -> first; 10 > 0 -> second
    assert (ans.n_answered, ans.n_skipped) == (2, 3)


def test_skip_uses_undiscounted_returns() -> None:
    t = _teacher(eps_skip=0.1, gamma=0.9)
    t.set_margin(500.0, 50, 500)  # thres_skip = 5
    # R0 = 6 undiscounted (> 5: answered) but 6 * 0.81 = 4.86 myopic (would be skipped if skip used it)
    r0 = _arr([[6, 0, 0]])
    r1 = _arr([[0, 0, 1]])  # R1 = 1; myopic 1.0 -> 4.86 > 1 -> first
    ans = t.label(r0, r1)
    assert ans.answered.tolist() == [True]
    _nan_equal(ans.labels, [0.0])


# --- equal ----------------------------------------------------------------------------------------


def test_equal_threshold_exact_pairs() -> None:
    t = _teacher(eps_equal=0.1)
    t.set_margin(500.0, 50, 500)  # margin 50, thres_equal = 5
    r0 = _arr([[1, 2], [0, 0], [5, 5], [1, 1], [-3, 0]])  # R0 = 3, 0, 10,  2, -3
    r1 = _arr([[3, 4], [2, 3], [4, 0.5], [2, 0], [0, 0]])  # R1 = 7, 5, 4.5, 2,  0
    # |R0 - R1| = 4 (<5: equal), 5 (not < 5: 1), 5.5 (0), 0 (equal, not tie-broken), 3 (equal)
    ans = t.label(r0, r1)
    _nan_equal(ans.labels, [EQUAL, 1.0, 0.0, EQUAL, EQUAL])
    assert ans.answered.all()


def test_equal_is_immune_to_mistakes_and_uses_undiscounted_returns() -> None:
    t = _teacher(eps_equal=0.1, eps_mistake=1.0, gamma=0.9)
    t.set_margin(500.0, 50, 500)  # thres_equal = 5
    # pair 0: undiscounted 10 vs 9, |diff| = 1 < 5 -> equal (0.5), not flipped by the mistake
    # pair 1: undiscounted 20 vs 0 -> not equal; myopic 20*0.81 = 16.2 > 0 -> 0, flipped by eps 1 -> 1
    # pair 2: undiscounted 0 vs 6 (|diff| = 6 >= 5, not equal); myopic 0 vs 6*1 = 6 -> 1, flipped -> 0
    r0 = _arr([[10, 0, 0], [20, 0, 0], [0, 0, 0]])
    r1 = _arr([[0, 0, 9], [0, 0, 0], [0, 0, 6]])
    _nan_equal(t.label(r0, r1).labels, [EQUAL, 1.0, 0.0])


def test_skip_wins_over_equal() -> None:
    t = _teacher(eps_skip=0.1, eps_equal=0.1)
    t.set_margin(500.0, 50, 500)  # both thresholds 5
    r0 = _arr([[1.0], [6.0]])  # pair 0: max(1, 2) = 2 <= 5 -> skipped (though |diff| 1 < 5)
    r1 = _arr([[2.0], [7.0]])  # pair 1: max 7 > 5 answered; |diff| 1 < 5 -> equal
    ans = t.label(r0, r1)
    _nan_equal(ans.labels, [np.nan, EQUAL])
    np.testing.assert_array_equal(ans.answered, [False, True])


# --- thresholds across rounds ---------------------------------------------------------------------


def test_thresholds_do_not_compound_over_rounds() -> None:
    t = _teacher(eps_skip=0.1, eps_equal=0.2)
    r0 = _arr([[4.0], [5.5], [20.0]])
    r1 = _arr([[0.0], [0.0], [11.0]])
    for _ in range(4):
        t.set_margin(500.0, 50, 500)  # margin 50 every round
        assert t.thres_skip == pytest.approx(5.0)  # 50 * 0.1, not 50 * 0.1 * 0.1 = 0.5
        assert t.thres_equal == pytest.approx(10.0)  # 50 * 0.2, not 50 * 0.2 * 0.2 = 2
        ans = t.label(r0, r1)
        # pair 0: max 4 <= 5 -> skipped (a compounded threshold 0.5 would answer it)
        # pair 1: max 5.5 > 5; |5.5 - 0| = 5.5 < 10 -> equal
        # pair 2: max 20 > 5; |20 - 11| = 9 < 10 -> equal (a compounded threshold 2 would give 0)
        _nan_equal(ans.labels, [np.nan, EQUAL, EQUAL])
    t.set_margin(1000.0, 50, 500)  # margin 100 -> thresholds 10 and 20 from the new margin
    assert (t.margin, t.thres_skip, t.thres_equal) == pytest.approx((100.0, 10.0, 20.0))


def test_thresholds_need_a_margin() -> None:
    with pytest.raises(RuntimeError, match="set_margin"):
        _teacher(eps_skip=0.1).label(np.ones((1, 1)), np.ones((1, 1)))
    with pytest.raises(RuntimeError, match="set_margin"):
        _teacher(eps_equal=0.1).label(np.ones((1, 1)), np.ones((1, 1)))
    _teacher().label(np.ones((1, 1)), np.zeros((1, 1)))  # oracle needs none


# --- noisy (Bradley-Terry) ------------------------------------------------------------------------


def test_preference_probability_by_hand() -> None:
    # beta = 1: P = e^R1 / (e^R0 + e^R1) = 1 / (1 + e^(R0 - R1))
    # (1, 2): 1 / (1 + e^-1) = 0.7310585786;  (0, 0): 0.5;  (3, 1): 1 / (1 + e^2) = 0.1192029220
    np.testing.assert_allclose(
        preference_probability([1.0, 0.0, 3.0], [2.0, 0.0, 1.0], 1.0),
        [0.7310585786, 0.5, 0.1192029220],
        rtol=1e-9,
    )
    # beta = 2, (1, 2): 1 / (1 + e^-2) = 0.8807970780
    np.testing.assert_allclose(preference_probability(1.0, 2.0, 2.0), 0.8807970780, rtol=1e-9)
    # huge returns: e^1000 would overflow; the stable form gives 1 and e^-1000 -> 0 (underflow only)
    with np.errstate(over="raise", divide="raise", invalid="raise"):
        p = preference_probability([0.0, 1000.0], [1000.0, 0.0], 1.0)
    assert p[0] == 1.0 and 0.0 <= p[1] < 1e-300


def test_noisy_empirical_frequency_matches_closed_form() -> None:
    n = 20000
    r0 = np.full((n, 1), 1.0)  # R0 = 1
    r1 = np.full((n, 1), 2.0)  # R1 = 2 -> P(second) = 0.7310585786
    p = 1.0 / (1.0 + math.exp(-1.0))
    labels = _teacher(7, beta=1.0).label(r0, r1).labels
    assert set(np.unique(labels).tolist()) == {0.0, 1.0}
    # binomial sd = sqrt(p (1 - p) / n) = 0.00313; tolerance 5 sd
    assert abs(labels.mean() - p) < 5 * math.sqrt(p * (1 - p) / n)
    # same seed, same draws
    np.testing.assert_array_equal(labels, _teacher(7, beta=1.0).label(r0, r1).labels)


def test_noisy_preset_uses_myopic_returns_when_combined() -> None:
    # beta = 1, gamma = 0.5, H = 2: weights [0.5, 1]; R0 = 4 * 0.5 = 2, R1 = 1
    # -> P(second) = 1 / (1 + e^1) = 0.2689
    n = 20000
    r0 = np.tile([4.0, 0.0], (n, 1))
    r1 = np.tile([0.0, 1.0], (n, 1))
    p = 1.0 / (1.0 + math.e)
    labels = _teacher(3, beta=1.0, gamma=0.5).label(r0, r1).labels
    assert abs(labels.mean() - p) < 5 * math.sqrt(p * (1 - p) / n)


# --- mistake --------------------------------------------------------------------------------------


def test_mistake_flip_rate_is_eps() -> None:
    n = 20000
    r0 = np.zeros((n, 1))
    r1 = np.ones((n, 1))  # oracle label 1 everywhere
    labels = _teacher(11, eps_mistake=0.1).label(r0, r1).labels
    flipped = float(np.mean(labels == 0.0))
    # binomial sd = sqrt(0.1 * 0.9 / n) = 0.00212; tolerance 5 sd
    assert abs(flipped - 0.1) < 5 * math.sqrt(0.09 / n)
    assert set(np.unique(labels).tolist()) == {0.0, 1.0}


def test_mistake_eps_one_flips_every_label() -> None:
    r0 = _arr([[1.0], [5.0], [2.0]])
    r1 = _arr([[2.0], [0.0], [7.0]])  # oracle: 1, 0, 1
    for seed in range(5):
        _nan_equal(_teacher(seed, eps_mistake=1.0).label(r0, r1).labels, [0.0, 1.0, 0.0])


# --- presets and validation -----------------------------------------------------------------------


def test_presets() -> None:
    assert set(PRESETS) == {"oracle", "mistake", "noisy", "skip", "myopic", "equal"}
    oracle = PRESETS["oracle"]
    assert math.isinf(oracle.beta) and oracle.deterministic
    assert (oracle.gamma, oracle.eps_mistake, oracle.eps_skip, oracle.eps_equal) == (1.0, 0.0, 0.0, 0.0)
    assert PRESETS["mistake"] == TeacherParams(eps_mistake=0.1)
    assert PRESETS["noisy"] == TeacherParams(beta=1.0) and not PRESETS["noisy"].deterministic
    assert PRESETS["skip"] == TeacherParams(eps_skip=0.1)
    assert PRESETS["myopic"] == TeacherParams(gamma=0.9)
    assert PRESETS["equal"] == TeacherParams(eps_equal=0.1)
    # paper H.1: mistake oracle = (beta -> inf, gamma -> 1, eps -> 0.1, skip -> 0, equal -> 0)
    m = PRESETS["mistake"]
    assert math.isinf(m.beta) and (m.gamma, m.eps_mistake, m.eps_skip, m.eps_equal) == (1.0, 0.1, 0.0, 0.0)


def test_teacher_from_name_and_overrides() -> None:
    assert teacher_from_name("noisy") == PRESETS["noisy"]
    p = teacher_from_name("mistake", eps_mistake=0.2, gamma=0.95)
    assert (p.eps_mistake, p.gamma) == (0.2, 0.95)
    assert PRESETS["mistake"].eps_mistake == 0.1  # presets untouched
    with pytest.raises(ValueError, match="oracle") as err:
        teacher_from_name("perfect")
    for name in PRESETS:
        assert name in str(err.value)
    with pytest.raises(ValueError, match="unknown teacher parameter"):
        teacher_from_name("oracle", epsilon=0.1)
    with pytest.raises(ValueError, match="eps_mistake"):
        teacher_from_name("oracle", eps_mistake=1.5)
    t = make_teacher("myopic", np.random.default_rng(0))
    assert isinstance(t, ScriptedTeacher) and t.params.gamma == 0.9


@pytest.mark.parametrize(
    "kwargs",
    [
        {"eps_mistake": -0.1},
        {"eps_mistake": 1.1},
        {"eps_skip": -0.01},
        {"eps_skip": 2.0},
        {"eps_equal": 1.5},
        {"eps_equal": math.nan},
        {"gamma": 0.0},
        {"gamma": -0.5},
        {"gamma": 1.01},
        {"gamma": math.nan},
        {"beta": math.nan},
    ],
)
def test_invalid_params_raise(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        TeacherParams(**kwargs)


def test_boundary_params_are_valid() -> None:
    TeacherParams(eps_mistake=0.0, eps_skip=1.0, eps_equal=1.0, gamma=1.0)
    TeacherParams(eps_mistake=1.0, gamma=1e-6, beta=-1.0)


def test_bad_inputs_raise() -> None:
    t = _teacher()
    with pytest.raises(ValueError, match="differ"):
        t.label(np.ones((2, 3)), np.ones((2, 4)))
    with pytest.raises(ValueError, match="shape"):
        t.label(np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="non-finite"):
        t.label(np.array([[np.nan]]), np.ones((1, 1)))
    with pytest.raises(ValueError):
        t.set_margin(100.0, 0, 500)
    with pytest.raises(ValueError):
        t.set_margin(math.nan, 50, 500)


# --- interface and answer -------------------------------------------------------------------------


def test_scripted_teacher_is_a_teacher() -> None:
    t: Teacher = _teacher()
    assert isinstance(t, Teacher)
    t.set_margin(10.0, 5, 10)
    ans = t.label(np.zeros((0, 4)), np.zeros((0, 4)))
    assert len(ans) == 0 and ans.labels.dtype == np.float32


def test_seed_fixes_every_answer() -> None:
    rng = np.random.default_rng(99)
    r0, r1 = rng.normal(size=(200, 5)), rng.normal(size=(200, 5))
    params = {"beta": 1.0, "gamma": 0.9, "eps_mistake": 0.2, "eps_skip": 0.1, "eps_equal": 0.1}

    def run(seed: int) -> TeacherAnswer:
        t = _teacher(seed, **params)
        t.set_margin(20.0, 5, 10)  # margin 10, thresholds 1 and 1
        return t.label(r0, r1)

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.answered, b.answered)
    assert not np.array_equal(a.labels, c.labels, equal_nan=True)


def test_teacher_answer_validation() -> None:
    ans = TeacherAnswer(labels=np.array([0.0, np.nan, 0.5]), answered=np.array([True, False, True]))
    assert ans.labels.dtype == np.float32 and (ans.n_answered, ans.n_skipped) == (2, 1)
    with pytest.raises(ValueError):
        TeacherAnswer(labels=np.array([0.0, 1.0]), answered=np.array([True]))
    with pytest.raises(ValueError, match="NaN"):
        TeacherAnswer(labels=np.array([0.0, 1.0]), answered=np.array([True, False]))
