from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field

from server.core.params import INT_MAX, Input


class LabelIn(Input):
    query_id: int = Field(ge=0, le=INT_MAX)
    choice: Literal["left", "right", "equal", "cant_tell"]
    response_ms: int = Field(ge=0, le=3_600_000)
    """Milliseconds from the clips being shown to the key press."""
    goal_answer: Literal["close", "far"] | None = None
    """Last query of a session: the preferred clip 'is very close to my goal' or 'is better ... but still far'."""
    definition_hash: str | None = Field(None, pattern=r"^[0-9a-f]{64}$")
    """The study definition the page showing the pair was rendered with (its page config; one of the study's
    versions); without it, the study's current one (issue 17)."""


class LabelAck(BaseModel):
    label_id: int
    query_id: int
    choice: str
    duplicate: bool
    """True when this query already had this label (a repeated key press or a retry): nothing new was stored."""
    created_at: datetime
