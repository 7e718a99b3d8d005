"""How a participant's part in a study ended, in Prolific's terms, and the completion code each outcome sends back.

=============  ==========================================================================================
outcome        when
=============  ==========================================================================================
completed      the run trained to its end (budget or steps), or the participant judged the agent done
stopped        the participant stopped early ("I need to stop", or walked away) after giving labels
screened_out   the participant declined consent, or failed the comprehension check
technical      the run failed (a worker error), or the researcher cancelled it: not the participant's doing
=============  ==========================================================================================

Each outcome with a code in the study's ``outcome_codes`` redirects to ``completion_url`` with ``?cc=CODE``;
``completed`` falls back to the study's ``completion_code``. A participant who stopped without giving a label gets
no code (they return the study on Prolific). A study without ``outcome_codes`` sends its one ``completion_code`` to
everyone who ended their part other than by screening. The README's Prolific section says what each means for payment.
"""

from __future__ import annotations

from typing import Literal
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from fastapi import HTTPException, status
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.core.db import writes
from server.core.models_base import utcnow
from server.participants.models import Participant
from server.queries.models import FeedbackSession
from server.runs.models import Run
from server.studies import arms
from server.studies.models import Study

Outcome = Literal["completed", "stopped", "screened_out", "technical"]
COMPLETED_REASONS = ("complete", "budget", "steps")
STOPPED_REASONS = ("stop", "abandoned")
SCREENED_REASONS = ("declined", "failed_check")


def outcome_of(*, participant: Participant, run: Run | None, labels_given: int) -> Outcome | None:
    """The participant's outcome once their part has ended (None while it goes on, and for a stop without labels)."""
    reason = participant.finish_reason
    if participant.finished_at is None and (run is None or run.status not in ("finished", "failed")):
        return None
    if reason in SCREENED_REASONS:
        return "screened_out"
    if (run is not None and run.status == "failed") or reason == "cancelled":
        return "technical"
    if reason in STOPPED_REASONS:
        return "stopped" if labels_given > 0 else None
    return "completed"


def code_for(study: Study, outcome: Outcome | None) -> str | None:
    """The completion code of ``outcome``. A study without ``outcome_codes`` has one code, ``completion_code``, for
    whoever ended their part other than by screening (as before outcome codes existed)."""
    if study.outcome_codes is None:
        return study.completion_code if outcome != "screened_out" else None
    if outcome is None:
        return None
    code = study.outcome_codes.get(outcome)
    if code is None and outcome == "completed":
        code = study.completion_code
    return code


def redirect_url(study: Study, outcome: Outcome | None) -> str | None:
    """Where the end page sends the participant: ``completion_url`` (http or https only) with ``cc=`` the outcome's
    code when it has one. None without such a URL, for a stop without labels in a study with outcome codes, and for
    the screened out of a study without them (as before outcome codes existed)."""
    url = study.completion_url
    if not url or not url.startswith(("https://", "http://")):
        return None
    if study.outcome_codes is None and outcome == "screened_out":
        return None
    if study.outcome_codes is not None and outcome is None:
        return None
    code = code_for(study, outcome)
    if not code:
        return url
    parts = urlsplit(url)
    return urlunsplit(parts._replace(query=urlencode([*parse_qsl(parts.query), ("cc", code)])))


def require_comprehension(*, participant: Participant, study: Study) -> None:
    """403 while a study with a comprehension check has not had it answered by the participant (the page asks it
    before any pair; this keeps a client that skips the page from answering pairs first)."""
    if study.comprehension and participant.comprehension_passed is None:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN, "please answer the question about the keys first (reload the study page)"
        )


@writes
def comprehension(*, session: Session, participant: Participant, study: Study, answer: str) -> bool:
    """Record the comprehension check's answer (the first one counts; asking again returns it). A right answer
    assigns the participant's arm and creates their run; a wrong one screens them out (``failed_check``): they take
    no assignment slot, have no run, and are not counted in the counts export."""
    check = study.comprehension
    if not check:
        raise HTTPException(status.HTTP_409_CONFLICT, "this study has no comprehension check")
    session.refresh(participant, with_for_update=True)
    if participant.comprehension_passed is not None:
        session.commit()
        return participant.comprehension_passed
    if answer not in check["options"]:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"{answer!r} is not one of the question's options")
    passed = answer == check["answer"]
    participant.comprehension_passed = passed
    if passed and participant.finished_at is None:
        # only now the participant takes an assignment slot and gets their run (not at consent)
        arms.start(session=session, study=study, participant=participant)
    if not passed:
        now = utcnow()
        if participant.finished_at is None:
            participant.finished_at, participant.finish_reason = now, "failed_check"
        for run in session.scalars(select(Run).where(Run.participant_id == participant.id)):
            if run.status in ("pending", "running"):
                run.status, run.phase, run.finished_at = "finished", "screened out", now
    session.commit()
    return passed


@writes
def page_time(*, session: Session, participant: Participant, index: int, ms: int) -> None:
    """Keep the largest visible-time report of the participant's current run's session ``index``."""
    run = session.scalar(arms.current_run_query(participant.id))
    fs = None
    if run is not None:
        fs = session.scalar(
            select(FeedbackSession)
            .where(FeedbackSession.run_id == run.id, FeedbackSession.index == index)
            .with_for_update()
        )
    if fs is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no session {index} for this participant")
    fs.page_ms = max(fs.page_ms or 0, ms)
    session.commit()
