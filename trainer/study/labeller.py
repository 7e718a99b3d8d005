"""``prefstudy oracle-labeller``: simulated participants that go through the public participant API.

Each simulated participant enters with a pid, consents, and answers every pair its page shows, using the true
returns that only the admin-scoped endpoint reveals (never a participant response), through a scripted teacher
(oracle, mistake or noisy: rules that need only the two segments' returns). At the end of a session it continues,
or ends training by ``--stop-rule``: ``budget`` (never; the run ends when the budget is spent) or ``both-succeed``
(training is complete once both recent-behaviour clips of a session reached the goal).
"""

from __future__ import annotations

import logging
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

from trainer.teachers import FITTED_PREFIX, load_fitted, make_teacher

log = logging.getLogger("prefstudy.labeller")
SUPPORTED = ("oracle", "mistake", "noisy")


@dataclass
class LabellerConfig:
    """``prefstudy oracle-labeller``: simulated participants labelling through the participant API."""

    server: str = "http://127.0.0.1:8000"
    """Base URL of the study server."""
    study: str = "demo"
    """Study slug."""
    participants: int = 1
    """Simulated participants, labelling concurrently."""
    teacher: str = "oracle"
    """oracle, mistake (eps 0.1) or noisy (beta 1); or fitted:FILE[#participant] (a prefstudy fit-teacher file) when
    the fitted teacher neither skips, calls pairs equal, nor is myopic."""
    admin_token: str = ""
    """Admin token for true returns (default: $PREFSTUDY_ADMIN_TOKEN, else the development token)."""
    pid_prefix: str = "oracle"
    """Participant ids are <prefix>-<n>."""
    first: int = 1
    """n of the first participant: --first 3 --participants 2 plays <prefix>-3 and <prefix>-4."""
    seed: int = 0
    """Seed of the teachers and of the simulated response times."""
    stop_rule: str = "budget"
    """budget: continue until the run ends; both-succeed: end training when both behaviour clips reach the goal."""
    timeout_s: float = 3600.0
    """Give up after this long."""
    poll_s: float = 0.3
    """Seconds between polls while the agent trains."""
    max_sessions: int = 0
    """End the study (decision stop) at the end of this many sessions (0 = go on until the run ends)."""
    answer_s: str = "0"
    """Seconds a simulated participant takes per pair before answering: a number, or LO,HI for a time drawn
    uniformly (seeded per participant), like a person watching both clips and deciding."""


@dataclass
class ParticipantResult:
    pid: str
    labels: int
    sessions: int
    finish: str
    waits: list[float] = field(default_factory=list)
    """Seconds from the last answer of each session to the next session's first pair (the participant's wait)."""
    labelling_s: float = 0.0
    """Seconds spent on pairs (from a pair appearing to its answer), all sessions."""
    controls: int = 0
    """Control pairs answered (gold and repeated pairs; not labels)."""


def answer_times(spec: str) -> tuple[float, float]:
    """``--answer-s``: "3" -> (3, 3); "2,8" -> (2, 8); anything else is a ValueError saying what is wrong."""
    try:
        parts = [float(x) for x in spec.split(",")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not 0 <= parts[0] <= parts[1] or not all(np.isfinite(parts)):
        raise ValueError(f"--answer-s must be SECONDS or LO,HI with 0 <= LO <= HI, got {spec!r}")
    return parts[0], parts[1]


def answer(teacher: Any, left: float, right: float) -> str:
    """The teacher's choice between the clip shown on the left and the one on the right (by their true returns)."""
    y = float(teacher.label(np.array([[left]]), np.array([[right]])).labels[0])
    return "equal" if y == 0.5 else ("right" if y == 1.0 else "left")


def comprehension_answer(http: httpx.Client, slug: str, admin: dict[str, str]) -> str | None:
    """The right answer to the study's comprehension check, if it has one (read from the admin API)."""
    r = http.get("/api/admin/studies", headers=admin)
    r.raise_for_status()
    for study in r.json():
        if study["slug"] == slug and study.get("comprehension"):
            return str(study["comprehension"]["answer"])
    return None


def play(cfg: LabellerConfig, n: int, admin: dict[str, str]) -> ParticipantResult:
    pid = f"{cfg.pid_prefix}-{n}"
    teacher = make_teacher(cfg.teacher, np.random.default_rng(cfg.seed * 1000 + n))
    rnd = random.Random(cfg.seed * 1000 + n)
    pace = random.Random(cfg.seed * 1000 + n + 500)
    lo, hi = answer_times(cfg.answer_s)
    labels = sessions = controls = 0
    waits: list[float] = []
    labelling = 0.0
    last_answer: float | None = None  # when the last pair of a session was answered (None: within a session)
    shown: set[int] = set()
    deadline = time.monotonic() + cfg.timeout_s
    with httpx.Client(base_url=cfg.server, timeout=60) as http:
        # the signed link a recruiter would send (studies may admit only signed pid links)
        link = http.get(f"/api/admin/studies/{cfg.study}/links/{pid}", headers=admin)
        link.raise_for_status()
        r = http.post(f"/api/studies/{cfg.study}/enter", json={"pid": pid, "sig": link.json()["sig"]})
        r.raise_for_status()
        study = http.get(f"/api/studies/{cfg.study}").json()
        http.post(
            "/api/me/consent", json={"agree": True, "consent_version": study["consent_version"]}
        ).raise_for_status()
        check = comprehension_answer(http, cfg.study, admin)
        if check is not None:  # the study's comprehension check (a simulated participant knows the keys)
            http.post("/api/me/comprehension", json={"answer": check}).raise_for_status()
        while time.monotonic() < deadline:
            try:
                nxt = http.get("/api/me/next").json()
            except httpx.TransportError:
                time.sleep(1.0)  # the server restarts: try again
                continue
            state = nxt["state"]
            if state == "finished":
                return ParticipantResult(pid, labels, sessions, "finished", waits, labelling, controls)
            if state == "query":
                q = nxt["query"]
                appeared = time.monotonic()
                if last_answer is not None and q["session_index"] not in shown:
                    waits.append(appeared - last_answer)
                    last_answer = None
                shown.add(q["session_index"])
                time.sleep(pace.uniform(lo, hi))
                truth = http.get(f"/api/admin/queries/{q['query_id']}/truth", headers=admin).json()
                # the returns as shown (a study may show a pair's segments swapped): left, right
                left = truth.get("true_return_left", truth["true_return0"])
                right = truth.get("true_return_right", truth["true_return1"])
                choice = answer(teacher, left, right)
                body: dict[str, Any] = {
                    "query_id": q["query_id"],
                    "choice": choice,
                    "response_ms": rnd.randint(400, 2500),
                }
                if q["ask_goal"]:
                    body["goal_answer"] = "far"
                r = http.post("/api/me/labels", json=body)
                if r.status_code not in (200, 201):
                    raise RuntimeError(f"label refused: {r.status_code} {r.text}")
                if truth.get("control"):  # a control pair (gold or repeated): answered like any pair, never trained on
                    controls += r.status_code == 201
                else:
                    labels += r.status_code == 201
                labelling += time.monotonic() - appeared
                if q.get("ask_goal"):  # the session's last pair
                    last_answer = time.monotonic()
            elif state == "session_end":
                sessions += 1
                decision = "stop" if cfg.max_sessions and sessions >= cfg.max_sessions else "continue"
                if cfg.stop_rule == "both-succeed":
                    ok = http.get(f"/api/admin/studies/{cfg.study}/participants/{pid}/behaviour", headers=admin)
                    success = ok.json()["success"] if ok.status_code == 200 else []
                    if len(success) >= 2 and all(s is not None and s > 0 for s in success):
                        decision = "complete"
                r = http.post("/api/me/decision", json={"decision": decision})
                if r.status_code == 409:  # the state moved on meanwhile (the run ended by its budget, so a
                    time.sleep(cfg.poll_s)  # within-subject participant is on the next condition): look again
                else:
                    r.raise_for_status()
            else:
                time.sleep(cfg.poll_s)
    return ParticipantResult(pid, labels, sessions, "timeout", waits, labelling, controls)


def run_labeller(cfg: LabellerConfig) -> list[ParticipantResult]:
    import os

    if cfg.teacher.startswith(FITTED_PREFIX):
        fitted = load_fitted(cfg.teacher)
        if fitted.needs_margin or fitted.gamma != 1.0:
            raise ValueError(
                f"--teacher {cfg.teacher}: the oracle labeller sees only the two segments' returns, and this fitted "
                f"teacher also skips, calls pairs equal or weighs steps myopically (eps_skip {fitted.eps_skip:g}, "
                f"eps_equal {fitted.eps_equal:g}, gamma {fitted.gamma:g}); use it with prefstudy train"
            )
    elif cfg.teacher not in SUPPORTED:
        raise ValueError(
            f"--teacher must be one of {', '.join(SUPPORTED)} (rules that need only segment returns), or "
            "fitted:FILE[#participant] with only beta and eps_mistake"
        )
    if cfg.stop_rule not in ("budget", "both-succeed"):
        raise ValueError("--stop-rule must be budget or both-succeed")
    if cfg.first < 1:
        raise ValueError(f"--first must be at least 1, got {cfg.first}")
    answer_times(cfg.answer_s)
    token = cfg.admin_token or os.environ.get("PREFSTUDY_ADMIN_TOKEN", "dev-admin-token")
    admin = {"Authorization": f"Bearer {token}"}
    results: list[ParticipantResult | None] = [None] * cfg.participants
    errors: list[BaseException] = []

    def go(i: int) -> None:
        try:
            results[i] = play(cfg, cfg.first + i, admin)
        except BaseException as e:
            errors.append(e)

    threads = [threading.Thread(target=go, args=(i,)) for i in range(cfg.participants)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return [r for r in results if r is not None]
