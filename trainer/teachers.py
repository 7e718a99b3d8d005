"""Scripted teachers (B-Pref's simulated humans) that label pairs of segments from their true rewards.

Label convention (used by every teacher, scripted or remote): ``y`` is the probability that the SECOND segment
(``sigma1``) is preferred, as in Eq. 9 of the action-distances paper and as in B-Pref:

  ``y = 0.0`` (:data:`PREFER_FIRST`)   sigma0 is preferred,
  ``y = 1.0`` (:data:`PREFER_SECOND`)  sigma1 is preferred,
  ``y = 0.5`` (:data:`EQUAL`)          "equally preferable"; trained with a 0.5/0.5 target.

A skipped pair has no label: NaN in :attr:`TeacherAnswer.labels` and False in :attr:`TeacherAnswer.answered`.

:class:`ScriptedTeacher` applies B-Pref's rules in B-Pref's order (see :meth:`ScriptedTeacher.label`).
The skip and equal thresholds are ``eps * margin`` with ``margin = mean true return of the last 10 training
episodes x segment_length / episode_length``; :meth:`ScriptedTeacher.set_margin` sets them from the margin
every round and never multiplies by ``eps`` a second time (B-Pref does after its first round, a bug not
reproduced here).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

PREFER_FIRST = 0.0
"""Label: the first segment (sigma0) is preferred."""
PREFER_SECOND = 1.0
"""Label: the second segment (sigma1) is preferred."""
EQUAL = 0.5
"""Label: the two segments are equally preferable (0.5/0.5 target)."""

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TeacherParams:
    """Parameters of a B-Pref scripted teacher. Validated on construction (ValueError)."""

    beta: float = math.inf
    """Bradley-Terry rationality: P(sigma1 preferred) = exp(beta R1) / (exp(beta R0) + exp(beta R1)).
    ``beta <= 0`` or ``inf`` means deterministic (perfectly rational): the higher return wins."""

    gamma: float = 1.0
    """Myopic weight in (0, 1]: step t of an H-step segment weighs ``gamma ** (H - 1 - t)`` (the last step
    weighs 1) when comparing returns. 1 = not myopic."""

    eps_mistake: float = 0.0
    """Probability in [0, 1] of flipping each (non-equal) label after it is drawn."""

    eps_skip: float = 0.0
    """Skip threshold as a fraction of the margin, in [0, 1]: when > 0 a pair is skipped unless
    ``max(R0, R1) > eps_skip * margin`` (undiscounted returns)."""

    eps_equal: float = 0.0
    """Equal threshold as a fraction of the margin, in [0, 1]: when > 0 a pair with
    ``|R0 - R1| < eps_equal * margin`` (undiscounted returns) is labelled :data:`EQUAL`."""

    def __post_init__(self) -> None:
        if math.isnan(self.beta):
            raise ValueError("beta must not be NaN (use beta <= 0 or inf for a deterministic teacher)")
        if not (0.0 < self.gamma <= 1.0):
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
        for name in ("eps_mistake", "eps_skip", "eps_equal"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")

    @property
    def deterministic(self) -> bool:
        """True when the teacher is perfectly rational (``beta <= 0`` or ``beta == inf``)."""
        return self.beta <= 0.0 or math.isinf(self.beta)

    @property
    def needs_margin(self) -> bool:
        """True when the teacher uses thresholds, so :meth:`ScriptedTeacher.set_margin` must be called."""
        return self.eps_skip > 0.0 or self.eps_equal > 0.0


PRESETS: dict[str, TeacherParams] = {
    "oracle": TeacherParams(),
    "mistake": TeacherParams(eps_mistake=0.1),
    "noisy": TeacherParams(beta=1.0),
    "skip": TeacherParams(eps_skip=0.1),
    "myopic": TeacherParams(gamma=0.9),
    "equal": TeacherParams(eps_equal=0.1),
}
"""B-Pref's six scripted teachers; each differs from the oracle (beta=inf, gamma=1, eps 0) in one field."""


FITTED_PREFIX = "fitted:"
"""``--teacher fitted:FILE[#participant]``: a teacher fitted to people by ``prefstudy fit-teacher``."""
FITTED_FORMAT = "prefstudy-fitted-teacher/1"
"""The ``format`` field of a teacher file written by ``prefstudy fit-teacher`` (trainer/lab/fit_teacher.py)."""


@dataclass(frozen=True)
class FittedTeacher:
    """A teacher of a teacher file, and which file it came from (recorded in a run's config.json)."""

    params: TeacherParams
    path: str
    """The teacher file's absolute path."""
    sha256: str
    """The teacher file's sha256 (hex): a run resumed or reused with a re-fitted file is refused."""
    who: str
    """The participant key (``all`` for the pooled fit, ``all@<arm>`` for an arm pooled)."""

    @property
    def spec(self) -> str:
        """``fitted:<absolute path>#<who>``: the spec as resolve() records it."""
        return f"{FITTED_PREFIX}{self.path}#{self.who}"

    def record(self) -> dict[str, Any]:
        """What config.json holds under ``teacher_fitted``."""
        p = self.params
        beta: float | str = "inf" if math.isinf(p.beta) else p.beta
        return {
            "path": self.path,
            "sha256": self.sha256,
            "participant": self.who,
            "params": {
                "beta": beta,
                "gamma": p.gamma,
                "eps_mistake": p.eps_mistake,
                "eps_skip": p.eps_skip,
                "eps_equal": p.eps_equal,
            },
        }


KNOWN_SHOWN = 10
"""At most this many participant keys are listed when a participant is unknown."""


def split_fitted(spec: str) -> tuple[str, str]:
    """``fitted:FILE[#participant]`` as (FILE, participant or ""). The participant follows the LAST ``#``; a FILE
    that itself holds a ``#`` and names an existing file is taken whole (no participant)."""
    body = spec[len(FITTED_PREFIX) :] if spec.startswith(FITTED_PREFIX) else spec
    path, sep, who = body.rpartition("#")
    if not sep:
        return body, ""
    if path and not Path(path).exists() and Path(body).is_file():
        return body, ""
    return path, who


def load_fitted_teacher(spec: str) -> FittedTeacher:
    """The teacher ``fitted:FILE[#participant]`` names, with its file's absolute path and sha256: the participant's
    fitted teacher in FILE, the pooled one (``all``) when none is named, or an arm pooled (``all@<arm>``, a
    ``--by-arm`` file). Raises ValueError naming what is wrong (no such file, not a teacher file, an unknown
    participant)."""
    path, who = split_fitted(spec)
    if not path:
        raise ValueError(f"teacher {spec!r}: give the teacher file, as fitted:FILE or fitted:FILE#participant")
    try:
        raw = Path(path).read_bytes()
        doc = json.loads(raw)
    except FileNotFoundError:
        raise ValueError(
            f"teacher {spec!r}: no such teacher file {path!r} (write one with prefstudy fit-teacher)"
        ) from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"teacher {spec!r}: cannot read {path!r} as JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FITTED_FORMAT:
        raise ValueError(f"teacher {spec!r}: {path!r} is not a teacher file (format {FITTED_FORMAT!r})")
    participants = doc.get("participants") or {}
    arms = doc.get("arms") or {}
    who = who or "all"
    entry: Any
    if who == "all":
        entry = doc.get("all")
    elif who in participants:
        entry = participants[who]
    elif who in arms:
        entry = arms[who]
    else:
        keys = sorted(participants) + sorted(arms)
        shown = ", ".join(keys[:KNOWN_SHOWN]) or "none"
        more = f" and {len(keys) - KNOWN_SHOWN} more" if len(keys) > KNOWN_SHOWN else ""
        raise ValueError(f"teacher {spec!r}: no participant {who!r} in {path!r} (participants: {shown}{more}; or all)")
    try:
        t = entry["teacher"]
        params = TeacherParams(
            beta=math.inf if t["beta"] == "inf" else float(t["beta"]),
            gamma=float(t["gamma"]),
            eps_mistake=float(t["eps_mistake"]),
            eps_skip=float(t["eps_skip"]),
            eps_equal=float(t["eps_equal"]),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"teacher {spec!r}: {path!r} has no valid teacher for {who!r} ({e})") from None
    return FittedTeacher(params, str(Path(path).resolve()), hashlib.sha256(raw).hexdigest(), who)


def load_fitted(spec: str) -> TeacherParams:
    """The parameters of ``fitted:FILE[#participant]`` (:func:`load_fitted_teacher`)."""
    return load_fitted_teacher(spec).params


def teacher_from_name(name: str, **overrides: float) -> TeacherParams:
    """The parameters of preset ``name`` (a key of :data:`PRESETS`), or of a fitted teacher
    ``fitted:FILE[#participant]`` (:func:`load_fitted`), with fields in ``overrides`` replaced.

    Raises ValueError for an unknown preset, an unknown field or an invalid value.
    """
    if name.startswith(FITTED_PREFIX):
        base = load_fitted(name)
    else:
        try:
            base = PRESETS[name]
        except KeyError:
            raise ValueError(
                f"unknown teacher {name!r}; presets: {', '.join(sorted(PRESETS))}, or fitted:FILE[#participant]"
            ) from None
    fields = {f.name for f in dataclasses.fields(TeacherParams)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown teacher parameter(s) {unknown}; fields: {', '.join(sorted(fields))}")
    return dataclasses.replace(base, **overrides)


def make_teacher(name: str, rng: np.random.Generator, **overrides: float) -> ScriptedTeacher:
    """A :class:`ScriptedTeacher` for preset ``name`` (see :func:`teacher_from_name`) drawing from ``rng``."""
    return ScriptedTeacher(teacher_from_name(name, **overrides), rng)


@dataclass
class TeacherAnswer:
    """A teacher's answers to M queried pairs, index-aligned with the query batch."""

    labels: np.ndarray
    """float32 [M]: P(second segment preferred) per pair (0, 1 or 0.5; see the module docstring);
    NaN where skipped."""

    answered: np.ndarray
    """bool [M]: False where the teacher skipped the pair."""

    def __post_init__(self) -> None:
        self.labels = np.asarray(self.labels, dtype=np.float32)
        self.answered = np.asarray(self.answered, dtype=bool)
        if self.labels.ndim != 1 or self.labels.shape != self.answered.shape:
            raise ValueError(
                f"labels and answered must both be 1-D of the same length, got {self.labels.shape} "
                f"and {self.answered.shape}"
            )
        if np.any(np.isnan(self.labels) == self.answered):
            raise ValueError("labels must be NaN exactly where answered is False")

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @property
    def n_answered(self) -> int:
        """Number of pairs with a label."""
        return int(np.count_nonzero(self.answered))

    @property
    def n_skipped(self) -> int:
        """Number of pairs the teacher skipped."""
        return len(self) - self.n_answered


@runtime_checkable
class Teacher(Protocol):
    """Anything that labels segment pairs: a :class:`ScriptedTeacher`, or later a remote (human) teacher."""

    def set_margin(self, mean_episode_return: float, segment_length: int, episode_length: int) -> None:
        """Called before each query round with the mean true return of the last 10 training episodes."""
        ...

    def label(self, true_rewards0: np.ndarray, true_rewards1: np.ndarray) -> TeacherAnswer:
        """Label M pairs from the per-step true rewards of each segment ([M, H] each)."""
        ...


def true_segment_returns(rewards: np.ndarray, gamma: float = 1.0) -> FloatArray:
    """Returns of M segments from rewards [M, H]: ``sum_t gamma ** (H - 1 - t) * r_t``."""
    r = np.asarray(rewards, dtype=np.float64)
    if gamma == 1.0:
        return r.sum(axis=1)
    horizon = r.shape[1]
    weights = float(gamma) ** np.arange(horizon - 1, -1, -1, dtype=np.float64)
    return r @ weights


def preference_probability(returns0: npt.ArrayLike, returns1: npt.ArrayLike, beta: float) -> FloatArray:
    """Bradley-Terry P(second preferred) = exp(beta R1) / (exp(beta R0) + exp(beta R1)), computed stably.

    This equals ``sigmoid(beta * (R1 - R0))``, evaluated via ``exp(-|x|)`` so that large returns neither
    overflow nor warn.
    """
    x = float(beta) * (np.asarray(returns1, dtype=np.float64) - np.asarray(returns0, dtype=np.float64))
    e = np.exp(-np.abs(x))
    return np.where(x >= 0.0, 1.0 / (1.0 + e), e / (1.0 + e))


class ScriptedTeacher:
    """B-Pref scripted teacher labelling pairs from their true per-step rewards.

    Every call to :meth:`label` with M pairs draws exactly ``2 * M`` uniforms from ``rng`` (M for the
    preference, then M for mistakes), whatever the parameters, so a seed fixes every answer.
    """

    def __init__(self, params: TeacherParams, rng: np.random.Generator) -> None:
        self.params = params
        self.rng = rng
        self.margin: float | None = None
        self.thres_skip = 0.0
        self.thres_equal = 0.0

    def set_margin(self, mean_episode_return: float, segment_length: int, episode_length: int) -> None:
        """Set ``margin = mean_episode_return * segment_length / episode_length`` and both thresholds from it.

        ``mean_episode_return`` is the mean true return of the last 10 training episodes (computed by the
        caller).
        Thresholds are ``eps * margin`` from the new margin each call; they never compound over rounds.
        """
        if not math.isfinite(mean_episode_return):
            raise ValueError(f"mean_episode_return must be finite, got {mean_episode_return!r}")
        if segment_length <= 0 or episode_length <= 0:
            raise ValueError(
                f"segment_length and episode_length must be positive, got {segment_length}, {episode_length}"
            )
        self.margin = float(mean_episode_return) * segment_length / episode_length
        self.thres_skip = self.margin * self.params.eps_skip
        self.thres_equal = self.margin * self.params.eps_equal

    def label(self, true_rewards0: np.ndarray, true_rewards1: np.ndarray) -> TeacherAnswer:
        """Label M pairs (sigma0, sigma1) from their true rewards, [M, H] each ([M, H, 1] is accepted too).

        B-Pref's order of rules:
          1. undiscounted segment returns R0, R1;
          2. skip (eps_skip > 0): a pair is skipped unless ``max(R0, R1) > thres_skip``;
          3. equal (eps_equal > 0): pairs with ``|R0 - R1| < thres_equal`` are marked, labelled 0.5 in step 7;
          4. myopic: R0, R1 recomputed with weights ``gamma ** (H - 1 - t)``;
          5. preference: if beta is finite and > 0, label ~ Bernoulli(P(sigma1 preferred)) (Bradley-Terry);
             otherwise 1 if R1 > R0, 0 if R0 > R1, and a tie is broken uniformly at random (paper Eq. 9);
          6. mistake: each label is flipped with probability eps_mistake;
          7. equal pairs set to 0.5 (so a mistake never touches them); skipped pairs set to NaN.
        """
        p = self.params
        r0 = self._as_rewards(true_rewards0, "true_rewards0")
        r1 = self._as_rewards(true_rewards1, "true_rewards1")
        if r0.shape != r1.shape:
            raise ValueError(f"segment reward shapes differ: {r0.shape} vs {r1.shape}")
        if p.needs_margin and self.margin is None:
            raise RuntimeError("this teacher uses skip/equal thresholds: call set_margin() before label()")
        m = r0.shape[0]

        # (1) Undiscounted returns.
        ret0 = true_segment_returns(r0)
        ret1 = true_segment_returns(r1)
        # (2) Skip: keep only pairs where at least one segment clears the threshold.
        answered = np.ones(m, dtype=bool)
        if p.eps_skip > 0.0:
            answered = np.maximum(ret0, ret1) > self.thres_skip
        # (3) Equal: decided on the undiscounted returns, applied last.
        equal = np.zeros(m, dtype=bool)
        if p.eps_equal > 0.0:
            equal = np.abs(ret0 - ret1) < self.thres_equal
        # (4) Myopic returns.
        if p.gamma != 1.0:
            ret0 = true_segment_returns(r0, p.gamma)
            ret1 = true_segment_returns(r1, p.gamma)
        # (5) Preference. Deterministic: P is 1, 0, or 0.5 on a tie; Bernoulli(P) via u < P (u in [0, 1)).
        if p.deterministic:
            prob = np.where(ret1 > ret0, 1.0, np.where(ret0 > ret1, 0.0, 0.5))
        else:
            prob = preference_probability(ret0, ret1, p.beta)
        u_pref = self.rng.random(m)
        labels = (u_pref < prob).astype(np.float32)
        # (6) Mistakes: flip with probability eps_mistake (eps 1 flips every label, eps 0 none).
        u_mistake = self.rng.random(m)
        flip = u_mistake < p.eps_mistake
        labels[flip] = 1.0 - labels[flip]
        # (7) Equal pairs get 0.5; skipped pairs have no label.
        labels[equal] = EQUAL
        labels[~answered] = np.nan
        return TeacherAnswer(labels=labels, answered=answered)

    @staticmethod
    def _as_rewards(rewards: np.ndarray, name: str) -> FloatArray:
        r = np.asarray(rewards, dtype=np.float64)
        if r.ndim == 3 and r.shape[2] == 1:
            r = r[:, :, 0]
        if r.ndim != 2:
            raise ValueError(f"{name} must have shape [M, H] (or [M, H, 1]), got {r.shape}")
        if not np.all(np.isfinite(r)):
            raise ValueError(f"{name} contains non-finite rewards")
        return r


@runtime_checkable
class AsyncTeacher(Protocol):
    """A teacher that answers later: people, through the study server (trainer/study/worker.py's RemoteTeacher).

    The loop calls ``submit`` with a session's pairs (and what it takes to render them; a resumed session may have
    some pairs on the server already), checkpoints, then calls ``collect``, which blocks until the answers are in,
    and ``trained`` once it has learned from them. The pipelined loop calls ``submit`` and ``collect`` from a
    background thread. The session type is trainer.queries.QuerySession.
    """

    def set_margin(self, mean_episode_return: float, segment_length: int, episode_length: int) -> None: ...

    def submit(self, session: Any) -> None: ...

    def collect(self, session: Any) -> TeacherAnswer: ...

    def trained(self, session: Any, *, loop: str, asked_step: int, answered_step: int, trained_step: int) -> None:
        """The session's labels have been learned from (recorded with the study's data)."""
