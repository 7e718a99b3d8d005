from __future__ import annotations

from datetime import datetime

from sqlalchemy import Float, ForeignKey, Integer, String
from sqlalchemy.orm import Mapped, mapped_column

from server.core.db import Base
from server.core.models_base import UTCDateTime, utcnow

# choice -> y, the probability that the second (right) clip is preferred; can't-tell carries no label (y None)
CHOICES: dict[str, float | None] = {"left": 0.0, "right": 1.0, "equal": 0.5, "cant_tell": None}


class Label(Base):
    __tablename__ = "labels"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("query_pairs.id", ondelete="CASCADE"), unique=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id", ondelete="CASCADE"), index=True)
    choice: Mapped[str] = mapped_column(String(16))
    y: Mapped[float | None] = mapped_column(Float, nullable=True)
    response_ms: Mapped[int] = mapped_column(Integer)
    goal_answer: Mapped[str | None] = mapped_column(String(16), nullable=True)
    definition_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    """The study definition (its wording) the participant answered under (issue 17)."""
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
