from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from server.core.params import INT_MAX, Input


class ClaimRequest(Input):
    worker_id: str = Field(min_length=1, max_length=128)


class ClaimResponse(BaseModel):
    run_id: int
    token: str
    """Bearer token of this run for this claim; a later claim by another worker invalidates it."""
    lease_seconds: float
    resume: bool
    """True when the run was claimed before (continue from its checkpoint)."""
    config: dict[str, Any]
    """`prefstudy train` options of the run (study settings plus the study's trainer options)."""


class Progress(Input):
    model_config = ConfigDict(allow_inf_nan=False)  # stored as JSON, which has no NaN

    phase: str = Field("training", max_length=32)
    step: int = Field(0, ge=0, le=INT_MAX)
    total_steps: int | None = Field(None, ge=0, le=INT_MAX)
    feedback_used: int = Field(0, ge=0, le=INT_MAX)
    last_success: float | None = None
    steps_per_s: float | None = Field(None, ge=0)
    eta_s: float | None = Field(None, ge=0)
    next_session_in_s: float | None = Field(None, ge=0)
    """Estimated seconds until the next feedback session is ready (for the waiting page)."""


class HeartbeatResponse(BaseModel):
    status: str
    stop: bool
    """True when the worker should stop: the participant ended the study or the run is finished."""
    lease_seconds: float


class MetricIn(Input):
    model_config = ConfigDict(allow_inf_nan=False)  # stored as JSON, which has no NaN

    step: int = Field(ge=0, le=INT_MAX)
    feedback_used: int = Field(ge=0, le=INT_MAX)
    success_rate: float
    values: dict[str, float | int | str | None] = Field(default_factory=dict)


class FinishIn(Input):
    reason: str = Field("budget", max_length=32)
    failed: bool = False
    step: int | None = Field(None, ge=0, le=INT_MAX)
    feedback_used: int | None = Field(None, ge=0, le=INT_MAX)


class RunAdmin(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    study_id: int
    participant_id: int
    status: str
    phase: str
    step: int
    feedback_used: int
    last_success: float | None
    progress: dict[str, Any]
    worker_id: str | None
    claims: int
