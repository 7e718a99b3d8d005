"""What the participant pages need beyond the JSON API: who is arriving, which page their state calls for, and the
study's completion link. (A study's texts are rendered by the ``simple_text`` filter: :mod:`server.core.templates`.)"""

from __future__ import annotations

from typing import Literal

from fastapi import HTTPException, Request
from pydantic import ValidationError
from sqlalchemy.orm import Session

from server.core.security import COOKIE_NAME
from server.core.settings import Settings
from server.participants import service as participants
from server.participants.models import Participant
from server.participants.schemas import EnterRequest
from server.queries.service import next_for
from server.studies import outcomes
from server.studies.models import Study

ID_PARAMS = ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "pid", "sig")
Page = Literal["consent", "declined", "study", "completion"]


def arrival(params: dict[str, str]) -> EnterRequest | None:
    """The ids in a study link (Prolific's PROLIFIC_PID, STUDY_ID, SESSION_ID, or a plain pid and its link's sig);
    None without one.

    Raises 422 (in words) for an id that is too long or holds a NUL character."""
    given = {k: params[k].strip() for k in ID_PARAMS if params.get(k, "").strip()}
    if not (given.get("PROLIFIC_PID") or given.get("pid")):
        return None
    try:
        return EnterRequest(**given)
    except ValidationError as e:
        if any(err["type"] == "string_too_long" for err in e.errors()):
            raise HTTPException(422, "the participant id in this link is too long (at most 128 characters)") from None
        raise HTTPException(422, "the participant id in this link holds a character that is not allowed") from None


def participant_from_cookie(
    *, request: Request, session: Session, settings: Settings, study: Study
) -> Participant | None:
    """The participant of this study whose cookie the browser sent, or None (no, invalid, or another study's)."""
    try:
        p = participants.authenticate(session=session, cookie=request.cookies.get(COOKIE_NAME), settings=settings)
    except HTTPException:
        return None
    return p if p.study_id == study.id else None


def arrival_params(data: EnterRequest) -> dict[str, str]:
    """The link's ids as the hidden fields of the confirmation form (``switch.html``)."""
    return {k: v for k, v in data.model_dump().items() if k in ID_PARAMS and v}


def is_someone_else(current: Participant | None, data: EnterRequest) -> bool:
    """Whether a study link names another participant than the one whose cookie the browser holds."""
    return current is not None and current.external_id != (data.PROLIFIC_PID or data.pid or "").strip()


def page_for(*, session: Session, participant: Participant, study: Study) -> Page:
    """Which page a participant's state calls for; a returning participant lands where they were."""
    if participant.declined_at is not None:
        return "declined"
    if participant.consent_at is None:
        return "consent"
    if next_for(session=session, participant=participant, study=study).state == "finished":
        return "completion"
    return "study"


def completion_info(*, session: Session, participant: Participant, study: Study) -> dict[str, object]:
    """The completion page's facts: the labels given, the outcome (:mod:`server.studies.outcomes`) and where its
    completion code sends the participant."""
    view = next_for(session=session, participant=participant, study=study)
    run = participants.run_of(session=session, participant=participant)
    outcome = outcomes.outcome_of(participant=participant, run=run, labels_given=view.labels_given)
    return {
        "labels_given": view.labels_given,
        "completion_url": outcomes.redirect_url(study, outcome),
        "run_failed": run is not None and run.status == "failed",
        "reason": participant.finish_reason,
        "outcome": outcome,
    }


WORDING_DEFAULTS = {
    "question": "Which video shows the robot doing the task better?",
    "left": "Left is better",
    "right": "Right is better",
    "equal": "Equally good",
    "cant_tell": "Can\u2019t tell",
    "watch_hint": "Please watch both videos to the end before answering.",
}
WATCH_DONE = "Both videos have played: you can answer now."


def design_config(*, study: Study, participant: Participant) -> dict[str, object]:
    """What the study page needs of the study's design: its wording (the labelling page's texts), whether keys count
    only after both clips played once, and the comprehension check (question and options, never its answer) while
    the participant has not answered it."""
    wording = {**WORDING_DEFAULTS, **(study.wording or {}), "watch_done": WATCH_DONE}
    check = study.comprehension
    pending = check is not None and participant.comprehension_passed is None
    return {
        "wording": wording,
        # the definition this page's texts are of: sent back with each label (a later wording change does not
        # relabel what this page showed)
        "definition_hash": study.definition_hash,
        "watch_before_answer": study.watch_before_answer,
        "comprehension": {"question": check["question"], "options": check["options"]} if pending and check else None,
    }
