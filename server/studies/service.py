from __future__ import annotations

import re
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.db import writes
from server.studies import wording
from server.studies.models import Study
from server.studies.schemas import SLUG_RE, StudyCreate

# the server never imports the trainer: a worker refuses an env it does not know by failing the run
ENV_ID_RE = re.compile(r"^(metaworld|dmc)/[a-z0-9-]+$")


def study_values(data: StudyCreate) -> dict[str, Any]:
    """The study row's values of a definition (422 for an env id no worker can have)."""
    if not ENV_ID_RE.match(data.env_id):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"env_id {data.env_id!r} is not of the form metaworld/<task> or dmc/<task>",
        )
    for arm in data.arms:
        if arm.env_id is not None and not ENV_ID_RE.match(arm.env_id):
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                f"arm {arm.name!r}: env_id {arm.env_id!r} is not of the form metaworld/<task> or dmc/<task>",
            )
    # the loop settings and clips=false travel to the worker with the trainer options (they are options of its run)
    values = data.model_dump(exclude={"loop", "max_steps_ahead", "clips"})
    options = {"loop": data.loop, **values["trainer_options"]}
    if data.max_steps_ahead is not None:
        options["max_steps_ahead"] = data.max_steps_ahead
    if not data.clips:
        options["clips"] = False
    values["trainer_options"] = options
    values["arms"] = values["arms"] or None
    return values


@writes
def create_study(*, session: Session, data: StudyCreate) -> Study:
    values = study_values(data)
    study = Study(**values)
    wording.stamp(study)
    session.add(study)
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
        raise HTTPException(status.HTTP_409_CONFLICT, f"a study with slug {data.slug!r} exists") from None
    session.refresh(study)
    wording.record_version(session=session, study=study)
    return study


def list_studies(*, session: Session) -> list[Study]:
    return list(session.scalars(select(Study).order_by(Study.id)))


def get_study(*, session: Session, slug: str) -> Study:
    # a slug no study can have is not looked up (PostgreSQL refuses some, e.g. one with a NUL character)
    study = session.scalar(select(Study).where(Study.slug == slug)) if SLUG_RE.match(slug) else None
    if study is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no study {slug!r}")
    return study
