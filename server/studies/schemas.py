from __future__ import annotations

import re
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from server.core.params import INT_MAX, Input

ANSWERS = ("left", "right", "equal", "cant_tell")
SLUG_RE = re.compile(r"^[a-z0-9][a-z0-9-]{0,63}$")


class StudyCreate(Input):
    """A study definition (the body of `prefstudy study create FILE`, TOML or YAML)."""

    slug: str = Field(description="URL name: /study/<slug>")
    title: str = Field(max_length=200)
    env_id: str = Field("metaworld/window-open", max_length=100)
    algo: str = "adloss"
    feedback_budget: int = Field(200, gt=0, le=INT_MAX)
    queries_per_session: int = Field(10, gt=0, le=INT_MAX)
    feedback_every: int = Field(5000, gt=0, le=INT_MAX)
    segment_length: int = Field(50, gt=0, le=500)
    steps: int = Field(200_000, gt=0, le=INT_MAX)
    allowed_answers: list[str] = Field(default_factory=lambda: ["left", "right"])
    consent_text: str
    consent_version: str = Field("1", max_length=32)
    task_text: str
    completion_url: str | None = Field(None, max_length=500)
    completion_code: str | None = Field(None, max_length=64, description="sent as ?cc=CODE to completion_url")
    trainer_options: dict[str, Any] = Field(default_factory=dict, description="extra `prefstudy train` options")
    loop: Literal["pipelined", "synchronous"] = Field(
        "pipelined",
        description="pipelined: the agent keeps training while a session is labelled, so the next one is ready soon "
        "after the last answer; synchronous: the paper's loop, the agent stops while people label",
    )
    max_steps_ahead: int | None = Field(
        None, ge=0, le=INT_MAX, description="pipelined: steps the agent may run ahead of unanswered labels"
    )
    clips: bool = Field(
        True, description="false: an oracle-only (simulated) study; pairs are uploaded without rendering clips"
    )
    require_signed_links: bool = Field(
        True, description="a pid entry needs a signed link from `prefstudy study link` (Prolific entries never do)"
    )
    max_pending_runs: int = Field(50, gt=0, le=INT_MAX, description="consent waits while this many runs are unclaimed")
    inactive_after_s: int = Field(
        1800,
        ge=0,
        le=INT_MAX,
        description="a participant who owes an answer or a decision for this many seconds is marked abandoned and "
        "their run ends, freeing its worker (0: never)",
    )

    @field_validator("slug")
    @classmethod
    def _slug(cls, v: str) -> str:
        if not SLUG_RE.match(v):
            raise ValueError("slug must be lowercase letters, digits and dashes (at most 64)")
        return v

    @field_validator("allowed_answers")
    @classmethod
    def _answers(cls, v: list[str]) -> list[str]:
        bad = [a for a in v if a not in ANSWERS]
        if bad or not {"left", "right"} <= set(v):
            raise ValueError(f"allowed_answers must include left and right and only use {', '.join(ANSWERS)}")
        return v

    @field_validator("algo")
    @classmethod
    def _algo(cls, v: str) -> str:
        if v not in ("pebble", "adloss"):
            raise ValueError("a human study trains pebble or adloss")
        return v


class StudyPublic(BaseModel):
    """What a participant may see of a study."""

    model_config = ConfigDict(from_attributes=True)

    slug: str
    title: str
    env_id: str
    task_text: str
    consent_text: str
    consent_version: str
    allowed_answers: list[str]
    queries_per_session: int


class StudyAdmin(StudyPublic):
    id: int
    algo: str
    feedback_budget: int
    feedback_every: int
    segment_length: int
    steps: int
    completion_url: str | None
    completion_code: str | None
    trainer_options: dict[str, Any]
    require_signed_links: bool
    max_pending_runs: int
    inactive_after_s: int
