"""Runs as trainer workers see them: claims under a lease renewed by heartbeats, progress, metrics, finish."""

from __future__ import annotations

import functools
import hmac
from collections.abc import Callable
from dataclasses import fields
from datetime import datetime, timedelta
from typing import ParamSpec, TypeVar

from fastapi import HTTPException, status
from sqlalchemy import Connection, and_, func, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.db import begin_write, writes
from server.core.models_base import utcnow
from server.core.security import hash_token, new_token
from server.labels.models import Label
from server.participants.models import Participant
from server.queries.models import UNLABELLED, FeedbackSession, QueryPair
from server.runs.models import Run, RunColumns, RunMetric
from server.runs.schemas import ClaimResponse, FinishIn, MetricIn, Progress
from server.studies import arms
from server.studies.models import Study

P = ParamSpec("P")
R = TypeVar("R")
TRAIN_FIELDS = ("env_id", "algo", "feedback_budget", "queries_per_session", "feedback_every", "segment_length", "steps")


_RUN_COLUMNS = select(*(Run.__table__.c[f.name] for f in fields(RunColumns)))


def run_columns_for_token(conn: Connection, run_id: int, token: str) -> RunColumns:
    """:func:`authenticate_run` as columns: the run whose token this is, 403 as there (a wrong token, a superseded
    one, an unknown run alike)."""
    row = conn.execute(_RUN_COLUMNS.where(Run.__table__.c.id == run_id)).first()
    check_run_token(None if row is None else row.token_hash, token)
    assert row is not None
    return RunColumns(*row)


def hold_columns(conn: Connection, run: RunColumns) -> str:
    """:func:`hold` for a write made as columns: the run's token and status read again in the write transaction (the
    row locked on PostgreSQL; SQLite's writer lock is held already), 403 if the token no longer holds the run, 409 if
    the run is finished or failed. Returns the run's phase (as the write transaction sees it)."""
    rt = Run.__table__
    row = conn.execute(
        select(rt.c.token_hash, rt.c.status, rt.c.phase).where(rt.c.id == run.id).with_for_update()
    ).first()
    _check_held(run.id, run.token_hash, None if row is None else row.token_hash, None if row is None else row.status)
    assert row is not None
    return str(row.phase)


def run_config(study: Study, run: Run | RunColumns) -> dict:
    cfg = {("env" if k == "env_id" else k): getattr(study, k) for k in TRAIN_FIELDS}
    cfg.update(study.trainer_options or {})
    cfg.update(arms.run_options(study, run))  # the run's condition: its algo, env and options
    cfg["seed"] = int(cfg.get("seed", 0)) + run.id
    return cfg


def claim(*, session: Session, worker_id: str, lease_seconds: float) -> ClaimResponse | None:
    """Claim the oldest claimable run: pending, or running with an expired lease (its worker stopped)."""
    now = utcnow()
    claimable = and_(
        Participant.consent_at.is_not(None),
        Participant.finished_at.is_(None),
        or_(Run.status == "pending", and_(Run.status == "running", Run.lease_expires_at < now)),
    )
    candidates = session.scalars(
        select(Run.id)
        .join(Participant, Participant.id == Run.participant_id)
        .where(claimable)
        .order_by(Run.id)
        .limit(5)
    ).all()
    for run_id in candidates:
        token = new_token()
        begin_write(session)
        # conditional update: of two workers racing for one run exactly one changes the row
        res = session.execute(
            update(Run)
            .where(
                Run.id == run_id,
                or_(Run.status == "pending", and_(Run.status == "running", Run.lease_expires_at < now)),
            )
            .values(
                status="running",
                token_hash=hash_token(token),
                worker_id=worker_id,
                claims=Run.claims + 1,
                lease_expires_at=now + timedelta(seconds=lease_seconds),
                phase="starting",
                updated_at=now,
            )
        )
        session.commit()
        if res.rowcount == 1:  # type: ignore[attr-defined]
            run = session.get(Run, run_id)
            assert run is not None
            session.refresh(run)
            study = session.get(Study, run.study_id)
            assert study is not None
            return ClaimResponse(
                run_id=run.id,
                token=token,
                lease_seconds=lease_seconds,
                resume=run.claims > 1,
                config=run_config(study, run),
            )
    return None


def list_runs(*, session: Session) -> list[Run]:
    return list(session.scalars(select(Run).order_by(Run.id)))


def authenticate_run(*, session: Session, run_id: int, token: str | None) -> Run:
    """The run whose token this is: 401 without a token; 403 for a wrong one, a superseded one (another worker has
    claimed the run since) and an unknown run alike, so that the answer tells nobody which run ids exist."""
    token = require_run_token(token)
    run = session.get(Run, run_id)
    check_run_token(None if run is None else run.token_hash, token)
    assert run is not None
    return run


def require_run_token(token: str | None) -> str:
    """401 without a run token (:func:`authenticate_run`'s first check, made before anything is read)."""
    if not token:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "run token required (Authorization: Bearer ...)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return token


def check_run_token(token_hash: str | None, token: str) -> None:
    """403 unless ``token`` is the one whose hash the run holds (``token_hash``: None for an unknown run or one no
    worker holds): :func:`authenticate_run`'s second check, for callers that read the run's columns themselves."""
    if token_hash is None or not hmac.compare_digest(token_hash, hash_token(token)):
        raise HTTPException(status.HTTP_403_FORBIDDEN, WRONG_RUN_TOKEN)


WRONG_RUN_TOKEN = "this token does not hold the run (a wrong token, or the run was claimed by another worker)"


def hold(*, session: Session, run: Run, finished_ok: bool = False) -> None:
    """Check again, inside the write transaction (the run's row locked on PostgreSQL), that the token
    :func:`authenticate_run` accepted still holds the run: a worker whose lease lapsed and was superseded between its
    request's authentication and its write writes nothing (403). A finished or failed run's token no longer writes
    (409) unless ``finished_ok``."""
    held = run.token_hash
    session.refresh(run, with_for_update=True)
    _check_held(run.id, held, run.token_hash, run.status, finished_ok=finished_ok)


def _check_held(
    run_id: int, held: str | None, now: str | None, run_status: str | None, *, finished_ok: bool = False
) -> None:
    """:func:`hold`'s rule: 403 unless the token hash the request was authenticated with (``held``) is the run's
    ``now`` (None: no such run any more); 409 for a finished or failed run unless ``finished_ok``."""
    if now is None or now != held:
        raise HTTPException(status.HTTP_403_FORBIDDEN, WRONG_RUN_TOKEN)
    if not finished_ok and run_status in ("finished", "failed"):
        raise HTTPException(status.HTTP_409_CONFLICT, f"run {run_id} is {run_status}: its token no longer writes")


def run_writes(fn: Callable[P, R]) -> Callable[P, R]:
    """:func:`server.core.db.writes` for a run's worker: the token is checked again (:func:`hold`) in the same
    transaction as the write."""

    @writes
    @functools.wraps(fn)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        run = kwargs["run"]
        assert isinstance(run, Run)
        hold(session=kwargs["session"], run=run)  # type: ignore[arg-type]
        return fn(*args, **kwargs)

    return wrapper


@writes
def heartbeat(*, session: Session, run: Run, progress: Progress, lease_seconds: float) -> bool:
    """Renew the lease and store progress; returns whether the worker should stop (a finished run's worker is told
    to stop; nothing is written)."""
    hold(session=session, run=run, finished_ok=True)
    if run.status == "running":
        abandon_if_idle(session=session, run=run)
    if run.status == "running":
        run.lease_expires_at = utcnow() + timedelta(seconds=lease_seconds)
        run.phase, run.step, run.feedback_used = progress.phase, progress.step, progress.feedback_used
        if progress.last_success is not None:
            run.last_success = progress.last_success
        run.progress = progress.model_dump()
    session.commit()
    return run.status != "running"


def idle_since(*, session: Session, run: Run) -> datetime | None:
    """Since when the run's participant has owed an action: the answer to a pair that is waiting for one (since it
    appeared, or since their last answer in the session), or the decision at the end of a labelled session. None
    while they owe nothing (the agent is training, or preparing the next pair)."""
    fs = session.scalar(
        select(FeedbackSession).where(FeedbackSession.run_id == run.id).order_by(FeedbackSession.index.desc()).limit(1)
    )
    if fs is None or fs.status == "decided":
        return None
    if fs.status == "labelled":
        return fs.completed_at
    unanswered = session.scalar(select(func.min(QueryPair.created_at)).where(QueryPair.session_id == fs.id, UNLABELLED))
    if unanswered is None:
        return None
    last = session.scalar(
        select(func.max(Label.created_at))
        .join(QueryPair, QueryPair.id == Label.query_id)
        .where(QueryPair.session_id == fs.id)
    )
    return max(unanswered, last) if last is not None else unanswered


def abandon_if_idle(*, session: Session, run: Run) -> None:
    """A participant who has owed an action for longer than their study's ``inactive_after_s`` walked away: they are
    marked abandoned and the run ends (its worker is told to stop by this heartbeat's answer)."""
    study = session.get(Study, run.study_id)
    if study is None or not study.inactive_after_s:
        return
    since = idle_since(session=session, run=run)
    now = utcnow()
    if since is None or (now - since).total_seconds() < study.inactive_after_s:
        return
    participant = session.get(Participant, run.participant_id)
    if participant is not None and participant.finished_at is None:
        participant.finished_at, participant.finish_reason = now, "abandoned"
    run.status, run.phase, run.finished_at = "finished", "abandoned", now


@run_writes
def add_metric(*, session: Session, run: Run, data: MetricIn) -> None:
    session.add(RunMetric(run_id=run.id, **data.model_dump()))
    run.last_success = data.success_rate
    try:
        session.commit()
    except IntegrityError:  # the same evaluation posted again (a retry): keep the first
        session.rollback()


@writes
def finish(*, session: Session, run: Run, data: FinishIn) -> None:
    """End the run (and the participant's study). A run the participant already ended takes the worker's final
    counts, and nothing else: its status stays."""
    hold(session=session, run=run, finished_ok=True)
    now = utcnow()
    reason = data.reason
    if data.step is not None:
        run.step = data.step
    if data.feedback_used is not None:
        run.feedback_used = data.feedback_used
    if run.status in ("pending", "running"):
        run.status = "failed" if data.failed else "finished"
        run.phase = reason
        run.finished_at = now
    participant = session.get(Participant, run.participant_id)
    next_arm = not data.failed and arms.next_condition(session=session, run=run)  # within-subject: the next arm
    if participant is not None and participant.finished_at is None and not next_arm:
        participant.finished_at, participant.finish_reason = now, reason
    session.commit()
