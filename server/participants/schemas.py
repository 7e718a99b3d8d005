from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from server.core.params import Input


class EnterRequest(Input):
    """How a participant arrives: Prolific's URL parameters or a plain pid."""

    model_config = ConfigDict(populate_by_name=True)

    PROLIFIC_PID: str | None = Field(None, max_length=128)
    STUDY_ID: str | None = Field(None, max_length=128)
    SESSION_ID: str | None = Field(None, max_length=128)
    pid: str | None = Field(None, max_length=128)
    sig: str | None = Field(None, max_length=128)
    """The signature of a signed participant link (``prefstudy study link``), for ``pid``."""


class ConsentRequest(Input):
    agree: bool
    consent_version: str


class DecisionRequest(Input):
    decision: Literal["continue", "complete", "stop"]
    """continue: train on; complete: the agent does what I want (training is complete); stop: I need to stop."""


class FinishRequest(Input):
    reason: Literal["complete", "stop"]
    """complete: the agent is done; stop: I need to stop."""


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
