"""What the admin area and the admin API read: overviews of studies and runs, one study's participants and counts,
one run's metrics and sessions, and the truths only admins see (true returns, whether behaviour reached the goal).
Each function that gathers a page's rows ends its read transaction before it returns (:func:`end_read`)."""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from server.admin import exports
from server.admin.schemas import BehaviourTruth, QueryTruth, StudyLink
from server.core.db import writes
from server.core.models_base import utcnow
from server.core.security import link_signature
from server.core.settings import Settings
from server.labels.models import Label
from server.participants.models import Participant, new_session_nonce
from server.queries.models import BehaviourClip, FeedbackSession, QueryPair
from server.runs.models import Run, RunMetric
from server.studies import arms, controls, wording
from server.studies.models import ControlPair, Study


def end_read(session: Session) -> None:
    """End the read transaction before rendering: on SQLite every transaction holds the write lock (BEGIN
    IMMEDIATE). The loaded rows stay usable (the sessions do not expire them on commit)."""
    session.commit()


def count_by(session: Session, q: Select) -> dict[int, int]:
    """{key: count} of a ``select(key, count(...))``, grouped by its key."""
    return {k: int(n) for k, n in session.execute(q.group_by(q.selected_columns[0]))}


def labels_by_participant(session: Session, study_id: int | None = None) -> dict[int, int]:
    q = select(Label.participant_id, func.count(Label.id)).group_by(Label.participant_id)
    if study_id is not None:
        q = q.join(Participant, Participant.id == Label.participant_id).where(Participant.study_id == study_id)
    return {pid: int(n) for pid, n in session.execute(q)}


def run_rows(session: Session, study_id: int | None = None) -> list[dict[str, Any]]:
    """Every run (of one study, or of all), with its participant, study, labels given and total steps."""
    q = (
        select(Run, Participant, Study)
        .join(Participant, Participant.id == Run.participant_id)
        .join(Study, Study.id == Run.study_id)
        .order_by(Run.id)
    )
    if study_id is not None:
        q = q.where(Run.study_id == study_id)
    labels = labels_by_participant(session, study_id)
    return [
        {
            "run": run,
            "participant": p,
            "study": st,
            "labels": labels.get(p.id, 0),
            "total_steps": (run.progress or {}).get("total_steps") or st.steps,
        }
        for run, p, st in session.execute(q)
    ]


def get_study(*, session: Session, slug: str) -> Study:
    """The study of ``slug``; 404 for none. (Looked up as given, unlike the participant routes' lookup.)"""
    study = session.scalar(select(Study).where(Study.slug == slug))
    if study is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no study {slug!r}")
    return study


def get_run(*, session: Session, run_id: int) -> Run:
    run = session.get(Run, run_id)
    if run is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no run {run_id}")
    return run


def run_metrics(*, session: Session, run: Run) -> list[RunMetric]:
    return list(session.scalars(select(RunMetric).where(RunMetric.run_id == run.id).order_by(RunMetric.step)))


# ---- the admin area's pages


def studies_overview(*, session: Session) -> list[dict[str, Any]]:
    """Every study with its participants, those who consented, running runs and labels given."""
    studies = list(session.scalars(select(Study).order_by(Study.id)))
    people = count_by(session, select(Participant.study_id, func.count(Participant.id)))
    consented = count_by(
        session, select(Participant.study_id, func.count(Participant.id)).where(Participant.consent_at.is_not(None))
    )
    running = count_by(session, select(Run.study_id, func.count(Run.id)).where(Run.status == "running"))
    labels = count_by(
        session,
        select(Participant.study_id, func.count(Label.id)).join(Participant, Participant.id == Label.participant_id),
    )
    rows = [
        {
            "study": s,
            "participants": people.get(s.id, 0),
            "consented": consented.get(s.id, 0),
            "running": running.get(s.id, 0),
            "labels": labels.get(s.id, 0),
        }
        for s in studies
    ]
    end_read(session)
    return rows


def runs_overview(*, session: Session) -> list[dict[str, Any]]:
    runs = run_rows(session)
    end_read(session)
    return runs


def study_detail(*, session: Session, study: Study) -> dict[str, Any]:
    """A study's participants (consent status, labels, run), its runs and its feedback counts."""
    participants = list(
        session.scalars(select(Participant).where(Participant.study_id == study.id).order_by(Participant.id))
    )
    labels = labels_by_participant(session, study.id)
    runs = run_rows(session, study.id)
    run_of = {r["participant"].id: r["run"] for r in runs}
    counts = exports.counts_table(session=session, study=study)
    quality = controls.quality_by_participant(session=session, participant_ids={p.id for p in participants})
    end_read(session)
    return {
        "participants": [
            {
                "p": p,
                "status": exports.consent_status(p),
                "labels": labels.get(p.id, 0),
                "run": run_of.get(p.id),
                "quality": quality.get(p.id),
            }
            for p in participants
        ],
        "runs": runs,
        "counts": counts,
        "has_controls": bool(study.controls),
        "versions": wording.versions(session=session, study=study),
    }


def run_detail(*, session: Session, run_id: int) -> dict[str, Any]:
    """A run with its participant, study, metrics and feedback sessions (each with its labels given)."""
    run = get_run(session=session, run_id=run_id)
    participant = session.get(Participant, run.participant_id)
    study = session.get(Study, run.study_id)
    metrics = run_metrics(session=session, run=run)
    n_labels = (
        select(QueryPair.session_id, func.count(Label.id).label("n"))
        .join(Label, Label.query_id == QueryPair.id)
        .where(QueryPair.run_id == run.id)
        .group_by(QueryPair.session_id)
        .subquery()
    )
    sessions = session.execute(
        select(FeedbackSession, func.coalesce(n_labels.c.n, 0))
        .outerjoin(n_labels, n_labels.c.session_id == FeedbackSession.id)
        .where(FeedbackSession.run_id == run.id)
        .order_by(FeedbackSession.index)
    ).all()
    end_read(session)
    return {
        "run": run,
        "participant": participant,
        "study": study,
        "metrics": metrics,
        "sessions": [{"s": s, "labels": int(n)} for s, n in sessions],
        "total_steps": (run.progress or {}).get("total_steps") or (study.steps if study else None),
    }


def run_curve(*, session: Session, run_id: int) -> tuple[list[RunMetric], str]:
    """A run's evaluations and the title of its success-rate curve."""
    run = get_run(session=session, run_id=run_id)
    metrics = run_metrics(session=session, run=run)
    p = session.get(Participant, run.participant_id)
    study = session.get(Study, run.study_id)
    title = (
        f"run {run.id}: {p.external_id if p else '?'}, {study.algo if study else '?'} on "
        f"{study.env_id if study else '?'}"
    )
    end_read(session)
    return metrics, title


# ---- truths for the oracle labeller and simulated participants (never in a participant-facing answer)


def query_truth(*, session: Session, query_id: int) -> QueryTruth:
    pair = session.get(QueryPair, query_id)
    if pair is None:
        ctl = session.scalar(select(ControlPair).where(ControlPair.public_id == query_id))
        if ctl is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {query_id}")
        # a control pair's clips are stored as shown (clip0 on the left)
        return QueryTruth(
            query_id=query_id,
            true_return0=ctl.true_return0,
            true_return1=ctl.true_return1,
            true_return_left=ctl.true_return0,
            true_return_right=ctl.true_return1,
            control=ctl.kind,
            expected=ctl.expected,
        )
    left, right = (pair.true_return1, pair.true_return0) if pair.swapped else (pair.true_return0, pair.true_return1)
    return QueryTruth(
        query_id=pair.id,
        true_return0=pair.true_return0,
        true_return1=pair.true_return1,
        swapped=pair.swapped,
        true_return_left=left,
        true_return_right=right,
    )


def behaviour_truth(*, session: Session, slug: str, pid: str) -> BehaviourTruth:
    """Whether the recent-behaviour clips of the latest session of the participant's current run reached the goal."""
    p = session.scalar(
        select(Participant)
        .join(Study, Study.id == Participant.study_id)
        .where(Study.slug == slug, Participant.external_id == pid)
    )
    if p is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no participant {pid!r} in study {slug!r}")
    # the participant's current run only: in a within-subject study the second arm's session 0 is the latest
    # session, though the first arm's run has higher session indices
    run_id = session.scalar(arms.current_run_id_query(p.id))
    fs = session.scalar(
        select(FeedbackSession).where(FeedbackSession.run_id == run_id).order_by(FeedbackSession.index.desc()).limit(1)
    )
    if fs is None:
        return BehaviourTruth(session_index=None, success=[])
    clips = session.scalars(
        select(BehaviourClip).where(BehaviourClip.session_id == fs.id).order_by(BehaviourClip.position)
    )
    return BehaviourTruth(session_index=fs.index, success=[c.success for c in clips])


@writes
def cancel_run(*, session: Session, run_id: int) -> Run:
    """End a run that has not finished (its worker is told to stop by its next heartbeat) and the participant's
    part in the study (their pages show the end, reason ``cancelled``). A finished run stays as it was."""
    run = get_run(session=session, run_id=run_id)
    now = utcnow()
    if run.status in ("pending", "running"):
        run.status, run.phase, run.finished_at = "finished", "cancelled by the researcher", now
        participant = session.get(Participant, run.participant_id)
        if participant is not None and participant.finished_at is None:
            participant.finished_at, participant.finish_reason = now, "cancelled"
    session.commit()
    return run


@writes
def revoke_participant(*, session: Session, participant_id: int) -> None:
    """End every session of a participant: their cookies stop working (they enter again with their proof)."""
    participant = session.get(Participant, participant_id)
    if participant is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no participant {participant_id}")
    participant.session_nonce = new_session_nonce()
    session.commit()


def study_link(*, session: Session, settings: Settings, slug: str, pid: str) -> StudyLink:
    """The signed link of ``pid`` for study ``slug`` (404 for no such study, 422 for an id no one can have)."""
    from urllib.parse import urlencode

    study = get_study(session=session, slug=slug)
    if not pid.strip() or len(pid) > 128 or "\x00" in pid:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "a participant id is 1 to 128 characters")
    sig = link_signature(settings, study.slug, pid)
    return StudyLink(pid=pid, sig=sig, path=f"/study/{study.slug}?{urlencode({'pid': pid, 'sig': sig})}")
