from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    UniqueConstraint,
    not_,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base
from server.core.models_base import UTCDateTime, utcnow


class Clip(Base):
    """An mp4 stored once under its content hash."""

    __tablename__ = "clips"

    sha256: Mapped[str] = mapped_column(String(64), primary_key=True)
    size: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class FeedbackSession(Base):
    __tablename__ = "feedback_sessions"
    __table_args__ = (UniqueConstraint("run_id", "index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    step: Mapped[int] = mapped_column(Integer)
    size: Mapped[int] = mapped_column(Integer)
    # open: pairs being labelled; labelled: every pair answered; decided: the participant chose what comes next
    status: Mapped[str] = mapped_column(String(16), default="open")
    labelled: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    """Labels of the session's pairs: incremented in each label's write transaction, which sets ``status`` to
    labelled when it reaches ``size`` (migration 0005)."""
    decision: Mapped[str | None] = mapped_column(String(16), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    # reported by the worker once it has learned from the session: the trainer's loop (synchronous or pipelined),
    # the env step at which the last label reached it and the step at which it trained on them (``step``: asked)
    loop: Mapped[str | None] = mapped_column(String(16), nullable=True)
    answered_step: Mapped[int | None] = mapped_column(Integer, nullable=True)
    trained_step: Mapped[int | None] = mapped_column(Integer, nullable=True)
    page_ms: Mapped[int | None] = mapped_column(Integer, nullable=True)
    """Milliseconds the session's page was visible (reported by the participant's page)."""
    render: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    """The render settings the worker made the session's clips with (migration 0007; None: not reported, or an
    oracle-only study's placeholder clips)."""
    margin: Mapped[float | None] = mapped_column(Float, nullable=True)
    """The trainer's feedback margin when the session was asked (B-Pref's scale of the skip and equal thresholds),
    as the worker reported it (migration 0007; None: not reported)."""


class QueryPair(Base):
    __tablename__ = "query_pairs"
    # AUTOINCREMENT on SQLite (migration 0006): control pairs take ids of this space from its counter (issue 17)
    __table_args__ = (
        UniqueConstraint("session_id", "position"),
        # GET next's pending pairs (migration 0008): a session's unlabelled pairs in order, however many are labelled
        Index(
            "ix_query_pairs_unlabelled",
            "session_id",
            "position",
            sqlite_where=text("labelled = 0"),
            postgresql_where=text("NOT labelled"),
        ),
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("feedback_sessions.id", ondelete="CASCADE"), index=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    position: Mapped[int] = mapped_column(Integer)
    segment0: Mapped[str] = mapped_column(String(64))
    segment1: Mapped[str] = mapped_column(String(64))
    clip0: Mapped[str] = mapped_column(ForeignKey("clips.sha256"))
    clip1: Mapped[str] = mapped_column(ForeignKey("clips.sha256"))
    # true returns: only the admin-scoped oracle endpoint reveals them
    true_return0: Mapped[float | None] = mapped_column(Float, nullable=True)
    true_return1: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    swapped: Mapped[bool] = mapped_column(Boolean, default=False, server_default="0")
    """Shown with segment 1 on the left (randomised placement): the participant's left means segment 1."""
    labelled: Mapped[bool] = mapped_column(Boolean, default=False, server_default="0")
    """The pair has its label: set in the label's write transaction, with the label's insert (migration 0008), so
    a session's unlabelled pairs are read from a partial index instead of probing the labels of every labelled
    pair before them."""


UNLABELLED = not_(QueryPair.__table__.c.labelled)
"""A pair without its label, as ``ix_query_pairs_unlabelled``'s condition says it (SQLite uses a partial index only
for a query whose WHERE clause contains the index's condition)."""


class PairSegments(Base):
    """The arrays of a pair's two segments, as its worker uploaded them (migration 0007): observations, actions and
    per-step true rewards, one ``np.savez_compressed`` archive stored as it came (checked by its headers only,
    :mod:`server.queries.segments`; decoded by ``prefstudy release``). Privileged: the true rewards are read only
    by the admin side and the release, never by a participant-facing response. Keyed by the pair's place in its
    session, and uploaded before the pair, so that a pair a participant can label always has its segments."""

    __tablename__ = "pair_segments"
    __table_args__ = (UniqueConstraint("session_id", "position", name="uq_pair_segments_slot"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("feedback_sessions.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)
    segment0: Mapped[str] = mapped_column(String(64))
    """The segment ids (as the pair names them): a pair at this place must name the same."""
    segment1: Mapped[str] = mapped_column(String(64))
    length: Mapped[int] = mapped_column(Integer)
    """Steps per segment (T)."""
    obs_dim: Mapped[int] = mapped_column(Integer)
    act_dim: Mapped[int] = mapped_column(Integer)
    size: Mapped[int] = mapped_column(Integer)
    """Bytes of ``data``."""
    data: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class BehaviourClip(Base):
    """Clips of the agent's recent behaviour shown at the end of a session."""

    __tablename__ = "behaviour_clips"
    __table_args__ = (UniqueConstraint("session_id", "position"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("feedback_sessions.id", ondelete="CASCADE"), index=True)
    position: Mapped[int] = mapped_column(Integer)
    clip: Mapped[str] = mapped_column(ForeignKey("clips.sha256"))
    success: Mapped[float | None] = mapped_column(Float, nullable=True)
