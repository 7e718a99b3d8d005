from __future__ import annotations

import secrets
from datetime import datetime

from sqlalchemy import JSON, Boolean, ForeignKey, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base
from server.core.models_base import UTCDateTime, utcnow


def new_session_nonce() -> str:
    return secrets.token_urlsafe(16)


class Participant(Base):
    __tablename__ = "participants"
    __table_args__ = (
        UniqueConstraint("study_id", "external_id"),
        UniqueConstraint("study_id", "assignment_slot", name="uq_participants_assignment_slot"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"), index=True)
    external_id: Mapped[str] = mapped_column(String(128))
    prolific_study_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    prolific_session_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    consent_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    consent_version: Mapped[str | None] = mapped_column(String(32), nullable=True)
    declined_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finish_reason: Mapped[str | None] = mapped_column(String(32), nullable=True)
    session_nonce: Mapped[str] = mapped_column(String(64), default=new_session_nonce, server_default="")
    """In every session cookie of this participant; a new one (an admin's revoke) ends all their sessions."""
    labels_given: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    """Labels the participant has given: incremented in each label's write transaction (migration 0005)."""
    arm: Mapped[str | None] = mapped_column(String(64), nullable=True)
    """The condition assigned at consent (within-subject: the first of ``arm_order``)."""
    arm_order: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)
    """Within-subject studies: the order in which the participant does the conditions."""
    assignment_slot: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """The slot of the study's randomisation sequence the participant took at consent (0, 1, ...)."""
    comprehension_passed: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
