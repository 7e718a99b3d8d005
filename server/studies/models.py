from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import JSON, Integer, String, Text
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
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
