"""Versioned study definitions: the hash every label records, and wording changes that make a new version.

A study's definition is every setting a study file gives (the design and the participant-facing wording: consent
text and version, task text, the labelling page's question and button texts, the comprehension check). Its hash is
the SHA-256 of the definition as canonical JSON (sorted keys, no spaces). Every version is kept in
``study_versions``; a label records the hash of the version its participant answered under.

Changing a study that participants have entered changes only its wording (:data:`WORDING_FIELDS`): that makes the
next version (the old labels keep the old hash). A change of anything else (what is trained, the conditions, the
budgets) of such a study is refused: those make a new study.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.core.cache import studies
from server.core.db import writes
from server.core.models_base import utcnow
from server.participants.models import Participant
from server.studies.models import Study, StudyVersion
from server.studies.schemas import StudyCreate

WORDING_FIELDS = ("title", "consent_text", "consent_version", "task_text", "wording", "comprehension", "licence")
"""What may change on a study participants have entered (each change is a new version)."""
DEFINITION_FIELDS = (
    *WORDING_FIELDS,
    "env_id",
    "algo",
    "feedback_budget",
    "queries_per_session",
    "feedback_every",
    "segment_length",
    "steps",
    "allowed_answers",
    "completion_url",
    "completion_code",
    "trainer_options",
    "require_signed_links",
    "max_pending_runs",
    "inactive_after_s",
    "arms",
    "assignment",
    "assignment_seed",
    "block_size",
    "randomise_placement",
    "controls",
    "watch_before_answer",
    "outcome_codes",
)


def definition(study: Study) -> dict[str, Any]:
    return {f: getattr(study, f) for f in DEFINITION_FIELDS}


def definition_hash(defn: dict[str, Any]) -> str:
    text = json.dumps(defn, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def stamp(study: Study) -> None:
    study.definition_hash = definition_hash(definition(study))


def record_version(*, session: Session, study: Study) -> None:
    """Keep the study's current definition as version ``definition_version`` (once)."""
    have = session.scalar(
        select(StudyVersion.id).where(
            StudyVersion.study_id == study.id, StudyVersion.version == study.definition_version
        )
    )
    if have is None:
        session.add(
            StudyVersion(
                study_id=study.id,
                version=study.definition_version,
                definition_hash=study.definition_hash or definition_hash(definition(study)),
                definition=json.loads(json.dumps(definition(study), default=str)),
                created_at=utcnow(),
            )
        )
        session.commit()


def check_label_hash(*, session: Session, study: Study, given: str | None) -> None:
    """A label's ``definition_hash`` (the one its page was rendered with) must be one of the study's versions; 422
    otherwise (nothing is stored). The current one costs no query."""
    if given is None or given == study.definition_hash:
        return
    known = session.scalar(
        select(StudyVersion.id).where(StudyVersion.study_id == study.id, StudyVersion.definition_hash == given)
    )
    if known is None:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"definition_hash {given[:12]}... is not a version of study {study.slug!r}: reload the study page",
        )


def versions(*, session: Session, study: Study) -> list[StudyVersion]:
    """The study's definition versions, oldest first."""
    return list(
        session.scalars(select(StudyVersion).where(StudyVersion.study_id == study.id).order_by(StudyVersion.version))
    )


@writes
def update_study(*, session: Session, study: Study, data: StudyCreate, new: dict[str, Any]) -> tuple[Study, bool]:
    """Apply a changed definition of ``study`` (the same slug; ``new``: its row values,
    :func:`server.studies.service.study_values`): returns the study and whether a new version was made. A study
    nobody has entered may change anything; once participants have entered, only its wording (409 otherwise, naming
    the settings that differ). The same definition again changes nothing."""
    if data.slug != study.slug:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, f"the definition is of {data.slug!r}, not {study.slug!r}"
        )
    changed = [f for f in DEFINITION_FIELDS if _norm(new.get(f)) != _norm(getattr(study, f))]
    if not changed:
        session.commit()
        return study, False
    entered = session.scalar(select(func.count(Participant.id)).where(Participant.study_id == study.id)) or 0
    design = [f for f in changed if f not in WORDING_FIELDS]
    if entered and design:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"study {study.slug!r} has participants: only its wording may change, not {', '.join(design)} "
            "(make a new study for another design)",
        )
    session.refresh(study, with_for_update=True)
    for f in changed:
        setattr(study, f, new.get(f))
    study.definition_version += 1
    stamp(study)
    session.commit()
    record_version(session=session, study=study)
    # forget the process's cached row only now, after the commit: one read between the flush (the mapper event's
    # forget) and the commit would otherwise cache the old wording again for the cache's TTL
    studies.forget(study.id)
    return study, True


def _norm(v: Any) -> str:
    return json.dumps(v, sort_keys=True, default=str)
