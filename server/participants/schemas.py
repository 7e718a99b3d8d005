from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator


class EnterRequest(BaseModel):
    """How a participant arrives: Prolific's URL parameters or a plain pid."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    PROLIFIC_PID: str | None = Field(None, max_length=128)
    STUDY_ID: str | None = Field(None, max_length=128)
    SESSION_ID: str | None = Field(None, max_length=128)
    pid: str | None = Field(None, max_length=128)

    @field_validator("PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "pid")
    @classmethod
    def _no_nul(cls, v: str | None) -> str | None:
        if v is not None and "\x00" in v:
            raise ValueError("must not contain a NUL character")
        return v


class ConsentRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    agree: bool
    consent_version: str


class DecisionRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    decision: Literal["continue", "complete", "stop"]
    """continue: train on; complete: the agent does what I want (training is complete); stop: I need to stop."""


class ParticipantState(BaseModel):
    participant_id: int
    external_id: str
    study: str
    consented: bool
    declined: bool
    finished: bool
    finish_reason: str | None
    consent_at: datetime | None
    has_run: bool
