"""Runs as trainer workers see them: claims under a lease renewed by heartbeats, progress, metrics, finish."""

from __future__ import annotations

from datetime import timedelta

from fastapi import HTTPException, status
from sqlalchemy import and_, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.db import begin_write, writes
from server.core.models_base import utcnow
from server.core.security import hash_token, new_token
from server.participants.models import Participant
from server.runs.models import Run, RunMetric
from server.runs.schemas import ClaimResponse, FinishIn, MetricIn, Progress
from server.studies.models import Study

TRAIN_FIELDS = ("env_id", "algo", "feedback_budget", "queries_per_session", "feedback_every", "segment_length", "steps")


def run_config(study: Study, run: Run) -> dict:
    cfg = {("env" if k == "env_id" else k): getattr(study, k) for k in TRAIN_FIELDS}
    cfg.update(study.trainer_options or {})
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
    if not token:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "run token required (Authorization: Bearer ...)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    run = session.get(Run, run_id)
    if run is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no run {run_id}")
    if run.token_hash != hash_token(token):
        raise HTTPException(status.HTTP_409_CONFLICT, "this token no longer holds the run (claimed by another worker)")
    return run


@writes
def heartbeat(*, session: Session, run: Run, progress: Progress, lease_seconds: float) -> bool:
    """Renew the lease and store progress; returns whether the worker should stop."""
    if run.status == "running":
        run.lease_expires_at = utcnow() + timedelta(seconds=lease_seconds)
        run.phase, run.step, run.feedback_used = progress.phase, progress.step, progress.feedback_used
        if progress.last_success is not None:
            run.last_success = progress.last_success
        run.progress = progress.model_dump()
    session.commit()
    return run.status != "running"


@writes
def add_metric(*, session: Session, run: Run, data: MetricIn) -> None:
    session.add(RunMetric(run_id=run.id, **data.model_dump()))
    run.last_success = data.success_rate
    try:
        session.commit()
    except IntegrityError:  # the same evaluation posted again (a retry): keep the first
        session.rollback()


@writes
def finish(*, session: Session, run: Run, data: FinishIn) -> None:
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
    if participant is not None and participant.finished_at is None:
        participant.finished_at, participant.finish_reason = now, reason
    session.commit()
