from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Boolean, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base
from server.core.models_base import UTCDateTime, utcnow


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
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
