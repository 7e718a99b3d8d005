from __future__ import annotations

from dataclasses import dataclass, fields
from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Float, ForeignKey, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base
from server.core.models_base import UTCDateTime, utcnow


class Run(Base):
    __tablename__ = "runs"
    # one run per condition a participant does (sequence 0, 1, ...: a within-subject study's second arm is sequence 1)
    __table_args__ = (UniqueConstraint("study_id", "participant_id", "sequence", name="uq_runs_participant_sequence"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    # pending: waiting for a worker; running: claimed (lease); finished: budget spent or participant ended; failed
    status: Mapped[str] = mapped_column(String(16), default="pending", index=True)
    phase: Mapped[str] = mapped_column(String(32), default="queued")
    step: Mapped[int] = mapped_column(Integer, default=0)
    feedback_used: Mapped[int] = mapped_column(Integer, default=0)
    last_success: Mapped[float | None] = mapped_column(Float, nullable=True)
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    token_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    worker_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    claims: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True, index=True)
    session_count: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    """Feedback sessions opened: the current one has index ``session_count - 1`` (migration 0005)."""
    arm: Mapped[str | None] = mapped_column(String(64), nullable=True)
    """The study condition this run trains (None: a study without arms)."""
    sequence: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    """The participant's nth condition (within-subject studies run 0, then 1, ...)."""


class RunMetric(Base):
    """One evaluation of a run (posted by its worker)."""

    __tablename__ = "run_metrics"
    __table_args__ = (UniqueConstraint("run_id", "step"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    step: Mapped[int] = mapped_column(Integer)
    feedback_used: Mapped[int] = mapped_column(Integer)
    success_rate: Mapped[float] = mapped_column(Float)
    values: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


@dataclass(frozen=True)
class RunColumns:
    """What a worker's upload needs of its run, read as columns (no ORM entity): its ids, its condition and the token
    hash its request was authenticated with (:func:`server.runs.service.hold_columns` checks it again in the
    write)."""

    id: int
    study_id: int
    participant_id: int
    sequence: int
    arm: str | None
    token_hash: str | None

    @classmethod
    def of(cls, run: Run) -> RunColumns:
        return cls(*(getattr(run, f.name) for f in fields(cls)))
