from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from server.core.middleware import MAX_SEGMENT_BYTES
from server.core.params import INT_MAX, Input

SEGMENT_ID = r"^[^\x00]+$"
"""A segment id as a pair names it (``e12:t30``): any text but a NUL character, which PostgreSQL cannot store."""
MAX_SEGMENTS_B64 = 4 * -(-MAX_SEGMENT_BYTES // 3)
"""The longest base64 text of a pair's archive that can decode to :data:`MAX_SEGMENT_BYTES` or fewer bytes (a longer
one is refused before it is decoded; up to this, the decoded length is checked for the exact 413)."""

SHA_PATTERN = r"^[0-9a-f]{64}$"


class RenderIn(Input):
    """How a worker renders a session's clips (trainer/render/settings.py: RenderSettings, and the encoder's
    settings): a release publishes them with the clips, so only these typed fields are taken."""

    width: int = Field(ge=1, le=8192)
    height: int = Field(ge=1, le=8192)
    fps: int = Field(ge=0, le=1000, description="clip frame rate (0: the renderer's default)")
    camera: str | None = Field(None, max_length=200, description="the camera, or the per-env default it resolved")
    shadows: bool | None = None
    reflections: bool | None = None
    skybox: bool | None = None
    hold_last_s: float | None = Field(None, ge=0, le=60, allow_inf_nan=False)
    codec: str | None = Field(None, max_length=64)
    env_id: str | None = Field(None, max_length=200)


class SessionIn(Input):
    index: int = Field(ge=0, le=INT_MAX)
    step: int = Field(ge=0, le=INT_MAX)
    size: int = Field(gt=0, le=1000)
    render: RenderIn | None = Field(
        None, description="the render settings of the session's clips (a release names them)"
    )
    margin: float | None = Field(
        None,
        allow_inf_nan=False,
        description="the trainer's feedback margin when the session was asked (scale of the skip/equal thresholds)",
    )


class PairIn(Input):
    position: int = Field(ge=0, le=INT_MAX)
    segment0: str = Field(min_length=1, max_length=64, pattern=SEGMENT_ID)
    segment1: str = Field(min_length=1, max_length=64, pattern=SEGMENT_ID)
    clip0: str = Field(pattern=SHA_PATTERN)
    clip1: str = Field(pattern=SHA_PATTERN)
    true_return0: float | None = None
    true_return1: float | None = None


MAX_BATCH_PAIRS = 100
"""Most pairs in one batch upload (a worker sends a chunk of about ten)."""


class PairUploadIn(PairIn):
    segments: str | None = Field(
        None,
        max_length=MAX_SEGMENTS_B64,
        description="base64 of the pair's segment arrays (the archive PUT .../pairs/{position}/segments takes), "
        "stored before the pair; None: the pair alone",
    )


class PairsIn(Input):
    """A chunk of pairs, with their segments, uploaded in one request: one token check, one write transaction."""

    pairs: list[PairUploadIn] = Field(min_length=1, max_length=MAX_BATCH_PAIRS)


class PairsOut(BaseModel):
    created: list[int]
    """The positions whose pair this upload stored (the others were there already: a repeat)."""


class TrainedIn(Input):
    """The worker has learned from a session's labels: which loop ran, and the env steps of each stage."""

    loop: Literal["synchronous", "pipelined"]
    asked_step: int = Field(ge=0, le=INT_MAX)
    answered_step: int = Field(ge=0, le=INT_MAX)
    trained_step: int = Field(ge=0, le=INT_MAX)


class BehaviourIn(Input):
    clips: list[str] = Field(min_length=1, max_length=4)
    success: list[float | None] = Field(default_factory=list)


class SessionOut(BaseModel):
    index: int
    size: int
    pairs: int
    status: str
    created: bool


class LabelOut(BaseModel):
    position: int
    segment0: str
    """The segments of the pair the label is for, so a worker checks it is the pair it asked."""
    segment1: str
    query_id: int
    choice: str
    y: float | None
    response_ms: int


class SessionLabels(BaseModel):
    """What a worker waits for: the session's labels, complete or not yet."""

    index: int
    complete: bool
    """Every pair of the session has an answer (or the participant ended the study)."""
    participant_finished: bool
    decision: str | None
    labels: list[LabelOut]


class QueryView(BaseModel):
    """A pair as the participant sees it: no true returns, no teacher answers."""

    query_id: int
    session_index: int
    position: int
    session_size: int
    left_clip: str
    right_clip: str
    ask_goal: bool
    """The last query of a session also asks whether the preferred clip is close to the goal."""
    left_url: str | None = None
    """The left clip's signed URL: served without a database lookup until it expires (then the cookie is asked)."""
    right_url: str | None = None
    """The right clip's signed URL."""


class RunProgressView(BaseModel):
    phase: str
    step: int
    total_steps: int | None
    feedback_used: int
    eta_s: float | None
    next_session_in_s: float | None
    fraction: float | None
    queue_place: int | None = None
    """While no worker has started the run: 1 = next in line for a free worker."""
    queue_eta_s: float | None = None
    """While queued: the place times the time between run ends over the last hour (None: none ended lately)."""


class NextView(BaseModel):
    state: Literal["query", "waiting", "session_end", "finished", "preparing"]
    query: QueryView | None = None
    next_query: QueryView | None = None
    """The pair after this one (for prefetching its clips)."""
    progress: RunProgressView | None = None
    behaviour_clips: list[str] = Field(default_factory=list)
    behaviour_urls: list[str] = Field(default_factory=list)
    """The behaviour clips' signed URLs, in the same order."""
    labels_given: int = 0
    completion_url: str | None = None
