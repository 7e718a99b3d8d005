from __future__ import annotations

import secrets
from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base
from server.core.models_base import UTCDateTime, utcnow


def new_release_salt() -> str:
    return secrets.token_hex(32)


class Study(Base):
    __tablename__ = "studies"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    slug: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    title: Mapped[str] = mapped_column(String(200))
    env_id: Mapped[str] = mapped_column(String(100))
    algo: Mapped[str] = mapped_column(String(32))
    feedback_budget: Mapped[int] = mapped_column(Integer)
    queries_per_session: Mapped[int] = mapped_column(Integer)
    feedback_every: Mapped[int] = mapped_column(Integer)
    segment_length: Mapped[int] = mapped_column(Integer)
    steps: Mapped[int] = mapped_column(Integer)
    allowed_answers: Mapped[list[str]] = mapped_column(JSON)
    consent_text: Mapped[str] = mapped_column(Text)
    consent_version: Mapped[str] = mapped_column(String(32))
    task_text: Mapped[str] = mapped_column(Text)
    completion_url: Mapped[str | None] = mapped_column(String(500), nullable=True)
    completion_code: Mapped[str | None] = mapped_column(String(64), nullable=True)
    trainer_options: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    require_signed_links: Mapped[bool] = mapped_column(Boolean, default=True, server_default="0")
    """A ``pid`` entry needs the signature of ``prefstudy study link`` (studies made before 0003: false)."""
    max_pending_runs: Mapped[int] = mapped_column(Integer, default=50, server_default="50")
    # a participant who owes an answer (or a session's decision) for this long is marked abandoned and their run
    # ends, freeing its worker (0: never)
    inactive_after_s: Mapped[int] = mapped_column(Integer, default=1800, server_default="1800")
    """Consent is refused while the study has this many runs no worker has claimed yet."""
    # the study design (0006): conditions and their assignment, placement, controls, outcomes, versioned wording
    arms: Mapped[list[dict[str, Any]] | None] = mapped_column(JSON, nullable=True)
    """The conditions (:class:`server.studies.schemas.ArmIn` dumps); None: the study's own algo and env."""
    assignment: Mapped[str] = mapped_column(String(16), default="blocked", server_default="blocked")
    assignment_seed: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    block_size: Mapped[int | None] = mapped_column(Integer, nullable=True)
    randomise_placement: Mapped[bool] = mapped_column(Boolean, default=False, server_default="0")
    controls: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    watch_before_answer: Mapped[bool] = mapped_column(Boolean, default=False, server_default="0")
    comprehension: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    outcome_codes: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    wording: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    definition_version: Mapped[int] = mapped_column(Integer, default=1, server_default="1")
    definition_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    licence: Mapped[str | None] = mapped_column(String(200), nullable=True)
    """The licence of the study's released data (the dataset card names it; migration 0007)."""
    release_salt: Mapped[str | None] = mapped_column(String(64), nullable=True, default=new_release_salt)
    """The secret salt of the participant hashes in the study's releases (``prefstudy release``): it stays here,
    never in a release, so the same participant has the same hash in every release of the study (migration 0007)."""


class StudyVersion(Base):
    """One version of a study's definition (a wording change on a running study makes a new one)."""

    __tablename__ = "study_versions"
    __table_args__ = (UniqueConstraint("study_id", "version", name="uq_study_versions_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)
    definition_hash: Mapped[str] = mapped_column(String(64))
    definition: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ControlPair(Base):
    """A control pair shown to a participant between the pairs of a session (never sent to a worker, never counted
    against the feedback budget): ``gold``, two clips of the run whose true returns differ by the study's margin
    (``expected`` is the side, as shown, with the higher return), or ``repeat``, an answered pair shown again with its
    sides swapped (``expected`` is the shown side that means the earlier answer)."""

    __tablename__ = "control_pairs"
    __table_args__ = (
        UniqueConstraint("session_id", "after_labels", "kind", name="uq_control_pairs_slot"),
        UniqueConstraint("public_id", name="uq_control_pairs_public_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    session_id: Mapped[int] = mapped_column(ForeignKey("feedback_sessions.id", ondelete="CASCADE"))
    after_labels: Mapped[int] = mapped_column(Integer)
    """Shown after this many of the session's pairs were answered."""
    kind: Mapped[str] = mapped_column(String(8))
    public_id: Mapped[int] = mapped_column(Integer)
    """The id the participant's page shows and answers it under: one of the query pairs' ids, which no pair takes
    (:func:`server.studies.controls.reserve_query_id`), so a control pair looks like any other pair."""
    source_query_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """repeat: the query shown again."""
    clip0: Mapped[str] = mapped_column(ForeignKey("clips.sha256"))
    """The clip shown on the left."""
    clip1: Mapped[str] = mapped_column(ForeignKey("clips.sha256"))
    """The clip shown on the right."""
    swapped: Mapped[bool] = mapped_column(Boolean)
    """repeat: shown with its sides swapped against the original showing (always true); gold: the higher-return
    clip is on the left."""
    expected: Mapped[str | None] = mapped_column(String(8), nullable=True)
    true_return0: Mapped[float | None] = mapped_column(Float, nullable=True)
    true_return1: Mapped[float | None] = mapped_column(Float, nullable=True)
    choice: Mapped[str | None] = mapped_column(String(16), nullable=True)
    agrees: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    """The answer is the expected one (None: unanswered, or an answer that says neither side: equal, can't tell)."""
    response_ms: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    answered_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
