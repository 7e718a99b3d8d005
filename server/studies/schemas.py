from __future__ import annotations

import re
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from server.core.params import INT_MAX, Input

ANSWERS = ("left", "right", "equal", "cant_tell")
SLUG_RE = re.compile(r"^[a-z0-9][a-z0-9-]{0,63}$")


ARM_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")


ARM_OWN_KEYS = ("algo", "env", "env_id")
"""What an arm says itself, never through its trainer_options."""


class ArmIn(Input):
    """One condition of a study: what its runs train (the study's env and options unless the arm says otherwise)."""

    name: str = Field(description="the condition's name in every record and export, e.g. pebble or adloss")
    algo: str = Field(description="pebble or adloss")
    env_id: str | None = Field(None, max_length=100, description="default: the study's env_id")
    trainer_options: dict[str, Any] = Field(
        default_factory=dict, description="`prefstudy train` options of this arm, over the study's trainer_options"
    )
    cap: int | None = Field(
        None, gt=0, le=INT_MAX, description="at most this many participants (blocked assignment); then the others"
    )
    gold_margin: float | None = Field(
        None, gt=0.0, description="this arm's gold-pair margin (its env's returns may have another scale)"
    )
    task_text: str | None = Field(
        None,
        min_length=1,
        max_length=20_000,
        description="the task as shown to a participant whose current run is of this arm (default: the study's)",
    )

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not ARM_RE.match(v):
            raise ValueError("an arm's name is 1 to 64 letters, digits, dashes and underscores")
        return v

    @field_validator("algo")
    @classmethod
    def _algo(cls, v: str) -> str:
        if v not in ("pebble", "adloss"):
            raise ValueError("an arm trains pebble or adloss")
        return v

    @field_validator("trainer_options")
    @classmethod
    def _options(cls, v: dict[str, Any]) -> dict[str, Any]:
        # the arm's own algo and env_id say what it trains (and are checked above): an option must not override them
        bad = sorted(k for k in v if k in ARM_OWN_KEYS)
        if bad:
            raise ValueError(
                f"an arm's trainer_options may not set {', '.join(bad)}: use the arm's own algo and env_id"
            )
        return v


class ControlsIn(Input):
    """Control pairs mixed into a participant's sessions: never trained on, never counted against the budget."""

    gold_rate: float = Field(0.0, ge=0.0, le=1.0, description="gold pairs per answered pair (0.1: one in ten)")
    gold_margin: float = Field(
        100.0, gt=0.0, description="a gold pair's two clips' true returns differ by at least this much"
    )
    repeat_rate: float = Field(0.0, ge=0.0, le=1.0, description="repeated pairs (sides swapped) per answered pair")
    flag_below: float | None = Field(
        None, ge=0.0, le=1.0, description="flag a participant whose gold agreement or self-consistency is below this"
    )
    flag_min_answers: int = Field(
        3, ge=1, le=INT_MAX, description="flag only once a participant has answered this many control pairs of a kind"
    )


class ComprehensionIn(Input):
    """One question after the instructions (Prolific: a comprehension check, not an attention check; a participant
    who fails it is screened out with the screened_out code)."""

    question: str = Field(max_length=500)
    options: list[str] = Field(min_length=2, max_length=6)
    answer: str

    @model_validator(mode="after")
    def _answer_is_an_option(self) -> ComprehensionIn:
        if self.answer not in self.options:
            raise ValueError(f"comprehension answer {self.answer!r} is not one of its options")
        return self


class OutcomeCodesIn(Input):
    """Prolific completion codes, one per outcome; each redirects to completion_url with ?cc=CODE."""

    completed: str | None = Field(None, max_length=64, description="trained to the end, or judged the agent done")
    stopped: str | None = Field(None, max_length=64, description="stopped early after giving labels")
    screened_out: str | None = Field(
        None, max_length=64, description="declined consent, or failed the comprehension check"
    )
    technical: str | None = Field(None, max_length=64, description="the run failed (not the participant's doing)")


class WordingIn(Input):
    """Texts of the labelling page (with the consent and task texts: the study's versioned wording)."""

    question: str = Field("Which video shows the robot doing the task better?", max_length=500)
    left: str = Field("Left is better", max_length=60)
    right: str = Field("Right is better", max_length=60)
    equal: str = Field("Equally good", max_length=60)
    cant_tell: str = Field("Can\u2019t tell", max_length=60)
    watch_hint: str = Field("Please watch both videos to the end before answering.", max_length=300)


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

    arms: list[ArmIn] = Field(
        default_factory=list, max_length=16, description="the study's conditions; none: one, the study's algo and env"
    )
    assignment: Literal["blocked", "within"] = Field(
        "blocked",
        description="blocked: each participant does one arm, balanced in seeded blocks; within: every participant "
        "does every arm, one run after the other, in an order counterbalanced across participants",
    )
    assignment_seed: int = Field(0, ge=0, le=INT_MAX, description="seed of the assignment sequence and placement")
    block_size: int | None = Field(
        None, gt=0, le=INT_MAX, description="participants per block (default: twice the arms; within: the orders)"
    )
    randomise_placement: bool = Field(
        False, description="show each pair's two clips left/right in a random order, seeded per participant"
    )
    controls: ControlsIn | None = None
    watch_before_answer: bool = Field(False, description="an answer key counts only after both clips played once")
    comprehension: ComprehensionIn | None = None
    outcome_codes: OutcomeCodesIn | None = None
    wording: WordingIn | None = None
    licence: str | None = Field(
        None, max_length=200, description="the licence of the study's released data (prefstudy release's card)"
    )

    @model_validator(mode="after")
    def _design(self) -> StudyCreate:
        names = [a.name for a in self.arms]
        if len(set(names)) != len(names):
            raise ValueError("arm names must be distinct")
        if self.assignment == "within":
            if len(self.arms) < 2:
                raise ValueError("within-subject assignment needs at least two arms")
            if any(a.cap is not None for a in self.arms):
                raise ValueError("arm caps apply to blocked assignment (within: every participant does every arm)")
        n = len(self.arms)  # within: a Williams design's orders (n, or 2n for an odd n: server/studies/arms.py)
        units = n if self.assignment == "blocked" or n % 2 == 0 else 2 * n
        if self.arms and self.block_size is not None and self.block_size % units:
            raise ValueError(f"block_size must be a multiple of {units} (the arms, or their orders)")
        return self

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
    arms: list[dict[str, Any]] | None
    assignment: str
    assignment_seed: int
    block_size: int | None
    randomise_placement: bool
    controls: dict[str, Any] | None
    watch_before_answer: bool
    comprehension: dict[str, Any] | None
    outcome_codes: dict[str, Any] | None
    wording: dict[str, Any] | None
    definition_version: int
    definition_hash: str | None
    licence: str | None = None


class ComprehensionAnswerIn(Input):
    answer: str = Field(max_length=500)


class ComprehensionOut(BaseModel):
    passed: bool
    redirect_url: str | None
    """Failed: where the participant goes (the screened-out completion code), if the study has one."""


class PageTimeIn(Input):
    session_index: int = Field(ge=0, le=INT_MAX)
    ms: int = Field(ge=0, le=INT_MAX)
    """Milliseconds the page was visible during this session so far (the largest report is kept)."""


class StudyUpdateOut(BaseModel):
    slug: str
    definition_version: int
    definition_hash: str | None
    new_version: bool
