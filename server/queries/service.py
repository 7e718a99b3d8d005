"""Sessions of query pairs: opened by workers, their clips uploaded (the pairs themselves:
:mod:`server.queries.uploads`) and served to their participant only, their labels handed back to the worker."""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, cast

from fastapi import HTTPException, status
from sqlalchemy import Engine, Table, and_, bindparam, exists, func, or_, select
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.orm import Session

from server.core.cache import studies
from server.core.db import autocommit_reads, begin_write, retry_dropped, writes
from server.core.models_base import utcnow
from server.core.notify import notifier, run_key
from server.core.security import ParticipantCookie, nonce_matches, signed_clip_url
from server.core.settings import Settings
from server.labels.models import Label
from server.participants.models import Participant
from server.queries.models import UNLABELLED, BehaviourClip, Clip, FeedbackSession, QueryPair
from server.queries.schemas import (
    BehaviourIn,
    LabelOut,
    NextView,
    QueryView,
    RunProgressView,
    SessionIn,
    SessionLabels,
    SessionOut,
    TrainedIn,
)
from server.runs.models import Run
from server.runs.service import check_run_token, hold, require_run_token, run_writes
from server.studies import controls
from server.studies.models import Study

MP4_MAGIC = b"ftyp"


def clip_path(clip_dir: Path, sha: str) -> Path:
    return clip_dir / sha[:2] / f"{sha}.mp4"


def store_clip(*, session: Session, run: Run, clip_dir: Path, sha: str, body: bytes) -> bool:
    """Write a clip under its content hash (atomically: temp file, fsync, rename, fsync of the directory), then
    record it. Idempotent; a clip whose row exists but whose file is missing (lost in a crash, deleted by hand) is
    written again. (The body's size limit is the middleware's: :mod:`server.core.middleware`.)"""
    if not body:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "clip is empty")
    if hashlib.sha256(body).hexdigest() != sha:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "clip bytes do not match their sha256")
    if body[4:8] != MP4_MAGIC:
        raise HTTPException(status.HTTP_415_UNSUPPORTED_MEDIA_TYPE, "clip is not an mp4 file")
    begin_write(session)
    try:
        hold(session=session, run=run)
    except BaseException:
        session.rollback()
        raise
    path = clip_path(clip_dir, sha)
    recorded = session.get(Clip, sha) is not None
    if recorded and path.exists():
        session.commit()
        return False
    try:
        write_file_durably(path, body)
    except OSError as e:  # disk full, read-only volume, no directory: nothing is recorded, the worker retries
        session.rollback()
        raise HTTPException(
            status.HTTP_507_INSUFFICIENT_STORAGE,
            f"the server could not write the clip ({e.strerror or e}); nothing was stored, upload it again",
        ) from None
    except BaseException:
        session.rollback()
        raise
    if recorded:
        session.commit()
        return True
    session.add(Clip(sha256=sha, size=len(body)))
    try:
        session.commit()
    except IntegrityError:
        session.rollback()
    return True


def write_file_durably(path: Path, body: bytes) -> None:
    """Write ``path`` so that it survives a power loss once this returns: a temp file beside it, written and
    fsynced, renamed over ``path``, then the directory fsynced (the rename is an entry of the directory). A new
    shard directory is fsynced into its parent as well."""
    new_dir = not path.parent.exists()
    path.parent.mkdir(parents=True, exist_ok=True)
    if new_dir:
        fsync_dir(path.parent.parent)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(body)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@run_writes
def create_session(*, session: Session, run: Run, data: SessionIn) -> SessionOut:
    """Open feedback session ``index`` of a run; a repeat (a resumed worker) returns the existing one."""
    existing = session.scalar(
        select(FeedbackSession).where(FeedbackSession.run_id == run.id, FeedbackSession.index == data.index)
    )
    created = False
    if existing is None:
        last = session.scalar(select(func.max(FeedbackSession.index)).where(FeedbackSession.run_id == run.id))
        expected = 0 if last is None else last + 1
        if data.index != expected:
            raise HTTPException(
                status.HTTP_409_CONFLICT, f"next session of run {run.id} is {expected}, not {data.index}"
            )
        existing = FeedbackSession(
            run_id=run.id,
            index=data.index,
            step=data.step,
            size=data.size,
            margin=data.margin,
            render=None if data.render is None else data.render.model_dump(exclude_none=True),
        )
        session.add(existing)
        run.phase = "preparing queries"
        run.session_count = data.index + 1  # the current session (server/queries/service.py: load_participant)
        try:
            session.commit()
            created = True
        except IntegrityError:
            session.rollback()
            existing = session.scalar(
                select(FeedbackSession).where(FeedbackSession.run_id == run.id, FeedbackSession.index == data.index)
            )
            assert existing is not None
    elif existing.size != data.size:
        raise HTTPException(status.HTTP_409_CONFLICT, f"session {data.index} exists with size {existing.size}")
    n = session.scalar(select(func.count()).select_from(QueryPair).where(QueryPair.session_id == existing.id)) or 0
    return SessionOut(index=existing.index, size=existing.size, pairs=n, status=existing.status, created=created)


def get_session_row(*, session: Session, run: Run, index: int) -> FeedbackSession:
    fs = session.scalar(select(FeedbackSession).where(FeedbackSession.run_id == run.id, FeedbackSession.index == index))
    if fs is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"run {run.id} has no session {index}")
    return fs


@run_writes
def add_behaviour(*, session: Session, run: Run, index: int, data: BehaviourIn) -> None:
    fs = get_session_row(session=session, run=run, index=index)
    for sha in data.clips:
        if session.get(Clip, sha) is None:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"clip {sha} was not uploaded")
    have = {b.position for b in session.scalars(select(BehaviourClip).where(BehaviourClip.session_id == fs.id))}
    for pos, sha in enumerate(data.clips):
        if pos not in have:
            succ = data.success[pos] if pos < len(data.success) else None
            session.add(BehaviourClip(session_id=fs.id, position=pos, clip=sha, success=succ))
    session.commit()


@run_writes
def session_trained(*, session: Session, run: Run, index: int, data: TrainedIn) -> None:
    """The worker's report that it has learned from session ``index``: the loop and the env steps of each stage."""
    fs = get_session_row(session=session, run=run, index=index)
    if data.asked_step != fs.step:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"session {index} of run {run.id} was asked at step {fs.step}, not {data.asked_step}",
        )
    if not data.asked_step <= data.answered_step <= data.trained_step:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, "steps must satisfy asked_step <= answered_step <= trained_step"
        )
    fs.loop, fs.answered_step, fs.trained_step = data.loop, data.answered_step, data.trained_step
    session.commit()


@functools.cache
def _labels_statement() -> Any:
    """:func:`session_labels`' one statement, built once (bind parameters ``rid`` and ``index``): the run's token
    hash, its participant's end, session ``index`` (id, size, decision) and that session's labels with their pairs'
    positions and segments, one row per pair (NULL label columns for a pair not labelled yet; one row of NULLs when
    the session has no pair, or the run no such session).
    Columns only: no ORM entity is loaded. The session's pairs and their labels are two LEFT JOINs, one row per pair
    (unlabelled ones with NULL label columns): a nested ``LEFT JOIN (query_pairs JOIN labels)`` is materialised by
    SQLite with a scan of every label in the database (90 ms a look at 200,000 labels)."""
    return (
        select(
            Run.token_hash,
            Participant.finished_at,
            FeedbackSession.id,
            FeedbackSession.size,
            FeedbackSession.decision,
            QueryPair.position,
            QueryPair.segment0,
            QueryPair.segment1,
            Label.query_id,
            Label.choice,
            Label.y,
            Label.response_ms,
        )
        .select_from(Run)
        .outerjoin(Participant, Participant.id == Run.participant_id)
        .outerjoin(FeedbackSession, and_(FeedbackSession.run_id == Run.id, FeedbackSession.index == bindparam("index")))
        .outerjoin(QueryPair, QueryPair.session_id == FeedbackSession.id)
        .outerjoin(Label, Label.query_id == QueryPair.id)
        .where(Run.id == bindparam("rid"))
        .order_by(QueryPair.position)
    )


def session_labels(*, session: Session, run_id: int, token: str | None, index: int) -> SessionLabels:
    """The worker's look at session ``index`` of its run (each look of its long-poll): the run token checked as
    :func:`server.runs.service.authenticate_run` checks it (401, 403), 404 for a session the run does not have, the
    labels so far, whether the session is complete (all its pairs labelled, or the participant has ended the study)
    and the participant's decision. One statement (PostgreSQL: in autocommit, one round trip)."""
    token = require_run_token(token)
    autocommit_reads(session)
    rows = session.execute(_labels_statement(), {"rid": run_id, "index": index}).all()
    session.commit()  # end the read here: the session's close has no ROLLBACK to send
    first = rows[0] if rows else None
    check_run_token(None if first is None else first[0], token)
    assert first is not None
    finished_at, fs_id, size, decision = first[1], first[2], first[3], first[4]
    if fs_id is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"run {run_id} has no session {index}")
    labels = [
        LabelOut(position=pos, segment0=seg0, segment1=seg1, query_id=qid, choice=choice, y=y, response_ms=ms)
        for _, _, _, _, _, pos, seg0, seg1, qid, choice, y, ms in rows
        if qid is not None
    ]
    finished = finished_at is not None
    return SessionLabels(
        index=index,
        complete=len(labels) == size or finished,
        participant_finished=finished,
        decision=decision,
        labels=labels,
    )


# ---- the participant's side


def current_run_id(participant_id_column: Any) -> Any:
    """The id of a participant's current run (their latest condition), as a scalar subquery of the given column."""
    return (
        select(Run.id)
        .where(Run.participant_id == participant_id_column)
        .order_by(Run.sequence.desc())
        .limit(1)
        .correlate_except(Run)  # its own runs, even inside a query that joins runs
        .scalar_subquery()
    )


@dataclass
class ParticipantState:
    """What a participant's request needs, read in one statement: the participant, their current run and its
    current feedback session."""

    participant: Participant
    run: Run | None
    fs: FeedbackSession | None
    pair: QueryPair | None = None
    """The pair asked for (``query_id``), when it is one of the current run's."""


def check_session_nonce(participant: Participant | None, nonce: str) -> Participant:
    """401 unless the cookie's participant exists and its session nonce is theirs (not revoked)."""
    if participant is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "participant session refers to no participant")
    if not nonce_matches(participant.session_nonce, nonce):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "participant session was ended: open the study link again")
    return participant


@functools.cache
def _participant_statement(with_pair: bool) -> Any:
    """:func:`load_participant`'s statement, built once (bind parameters ``pid`` and, ``with_pair``, ``qid``): a
    request pays SQLAlchemy a cache lookup for it, not building it again."""
    q = (
        select(Participant, Run, FeedbackSession)
        .outerjoin(Run, Run.id == current_run_id(Participant.id))
        .outerjoin(
            FeedbackSession,
            and_(FeedbackSession.run_id == Run.id, FeedbackSession.index == Run.session_count - 1),
        )
        .where(Participant.id == bindparam("pid"))
    )
    if with_pair:
        q = q.add_columns(QueryPair).outerjoin(
            QueryPair, and_(QueryPair.id == bindparam("qid"), QueryPair.run_id == Run.id)
        )
    return q


def load_participant(
    *, session: Session, participant_id: int, nonce: str | None = None, query_id: int | None = None
) -> ParticipantState:
    """The participant (their cookie's nonce checked when given: 401), their current run and its current session,
    and with ``query_id`` that pair if it is the run's, in one statement (the run's ``session_count`` names the
    current session: no ORDER BY over the sessions)."""
    with_pair = query_id is not None
    params = {"pid": participant_id, "qid": query_id} if with_pair else {"pid": participant_id}
    row = session.execute(_participant_statement(with_pair), params).first()
    if row is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "participant session refers to no participant")
    parts: tuple[Any, ...] = tuple(row)
    participant, run, fs = parts[0], parts[1], parts[2]
    if nonce is not None:
        check_session_nonce(participant, nonce)
    return ParticipantState(participant=participant, run=run, fs=fs, pair=parts[3] if with_pair else None)


def sign_clips(view: NextView, *, settings: Settings, participant_id: int) -> NextView:
    """Fill in the signed URLs of the clips a view shows (its pairs' and the behaviour clips)."""
    now = time.time()
    for q in (view.query, view.next_query):
        if q is not None:
            q.left_url = signed_clip_url(settings, q.left_clip, participant_id, now)
            q.right_url = signed_clip_url(settings, q.right_clip, participant_id, now)
    view.behaviour_urls = [signed_clip_url(settings, sha, participant_id, now) for sha in view.behaviour_clips]
    return view


def _view(pair: Any, index: int, size: int) -> QueryView:
    """The view of a pair (its columns: :func:`_pending_statement`'s row) of session ``index`` of ``size`` pairs."""
    return QueryView(
        query_id=pair.id,
        session_index=index,
        position=pair.position,
        session_size=size,
        left_clip=pair.clip1 if pair.swapped else pair.clip0,  # randomised placement (server/studies/placement.py)
        right_clip=pair.clip0 if pair.swapped else pair.clip1,
        ask_goal=pair.position == size - 1,
    )


def _query_view(pending: Sequence[Any], index: int, size: int, labels_given: int) -> NextView:
    """The answer showing the first of the ``pending`` pairs (and the next, for prefetching its clips)."""
    return NextView(
        state="query",
        query=_view(pending[0], index, size),
        labels_given=labels_given,
        next_query=_view(pending[1], index, size) if len(pending) > 1 else None,
    )


QUEUE_WINDOW_S = 3600.0
"""The queue estimate's window: how many runs ended in the last hour is the workers' recent throughput."""


def _progress(session: Session, run: Run) -> RunProgressView:
    p = run.progress or {}
    total = p.get("total_steps")
    place = queue_eta = None
    if run.status == "pending":  # no worker has claimed the run yet: where it stands, and how long that may take
        place = 1 + (
            session.scalar(select(func.count()).select_from(Run).where(Run.status == "pending", Run.id < run.id)) or 0
        )
        since = utcnow() - timedelta(seconds=QUEUE_WINDOW_S)
        ended = session.scalar(select(func.count()).select_from(Run).where(Run.finished_at >= since)) or 0
        queue_eta = place * QUEUE_WINDOW_S / ended if ended else None
    return RunProgressView(
        phase=run.phase,
        step=run.step,
        total_steps=total,
        feedback_used=run.feedback_used,
        eta_s=p.get("eta_s"),
        next_session_in_s=p.get("next_session_in_s"),
        fraction=(run.step / total) if total else None,
        queue_place=place,
        queue_eta_s=queue_eta,
    )


def next_for(
    *, session: Session, participant: Participant, study: Study, state: ParticipantState | None = None
) -> NextView:
    """What the participant's page shows now: a pair, the end-of-session choice, the waiting page, or the end.
    ``state``: the participant's run and current session when the caller has read them (:func:`load_participant`)."""
    if state is None:
        state = load_participant(session=session, participant_id=participant.id)
    labels_given = participant.labels_given  # a counter (migration 0005), not a COUNT over the labels
    run = state.run
    if participant.finished_at is not None or run is None or run.status in ("finished", "failed"):
        if run is None and participant.finished_at is None and study.comprehension:
            return NextView(state="waiting", labels_given=labels_given)  # issue 17: no run before the check
        return NextView(state="finished", labels_given=labels_given, completion_url=study.completion_url)
    fs = state.fs
    if fs is None or fs.status == "decided":
        return NextView(state="waiting", progress=_progress(session, run), labels_given=labels_given)
    if study.controls and (
        ctl := controls.pending_view(session=session, participant=participant, fs=fs, labels_given=labels_given)
    ):
        return ctl  # a control pair due (issue 17: server/studies/controls.py)
    if fs.status == "labelled":
        clips = list(
            session.scalars(
                select(BehaviourClip.clip).where(BehaviourClip.session_id == fs.id).order_by(BehaviourClip.position)
            )
        )
        return NextView(
            state="session_end", behaviour_clips=clips, labels_given=labels_given, progress=_progress(session, run)
        )
    pending = session.execute(_pending_statement(), {"sid": fs.id}).all()
    if not pending:  # the next pair is still rendering
        return NextView(state="preparing", progress=_progress(session, run), labels_given=labels_given)
    return _query_view(pending, fs.index, fs.size, labels_given)


@functools.cache
def _pending_statement() -> Any:
    """The first two unlabelled pairs of session ``sid``, in the columns a pair's view shows, built once (as
    :func:`_participant_statement`): the first two entries of the session in the index of unlabelled pairs
    (migration 0008), however many of its pairs are labelled."""
    qp = cast(Table, QueryPair.__table__)
    return (
        select(qp.c.id, qp.c.position, qp.c.clip0, qp.c.clip1, qp.c.swapped)
        .where(qp.c.session_id == bindparam("sid"), UNLABELLED)
        .order_by(qp.c.position)
        .limit(2)
    )


def wake_run_of(*, session: Session, participant_id: int) -> None:
    """Wake the long-polls of the participant's current run (they ended the study or decided)."""
    run_id = session.scalar(select(current_run_id(participant_id)))
    session.commit()
    if run_id is not None:
        notifier.wake(run_key(run_id))


@retry_dropped
def next_for_cookie(*, session: Session, cookie: ParticipantCookie, settings: Settings) -> NextView:
    """GET /api/me/next in one go: the participant's row with their run and session (the cookie's nonce checked), the
    study from the process's cache, the view, its clips' signed URLs."""
    autocommit_reads(session)  # PostgreSQL: reads without BEGIN and COMMIT round trips
    state = load_participant(session=session, participant_id=cookie.participant_id, nonce=cookie.nonce)
    if state.participant.consent_at is None:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "consent is required before anything else")
    study = studies.get(session, state.participant.study_id)
    view = next_for(session=session, participant=state.participant, study=study, state=state)
    # end the read here, in the thread: the session's close in the event loop then has no ROLLBACK to send
    session.commit()
    return sign_clips(view, settings=settings, participant_id=cookie.participant_id)


# ---- GET next's usual answer (a pair to label) in columns


@functools.cache
def _query_state_statement() -> Any:
    """:func:`next_query_from_columns`'s first read: the participant's columns it checks, their current run's status
    and its current session (as :func:`_participant_statement`, in columns, no ORM entities)."""
    p, r, fs = (cast(Table, m.__table__) for m in (Participant, Run, FeedbackSession))
    return (
        select(
            p.c.session_nonce,
            p.c.consent_at,
            p.c.finished_at,
            p.c.study_id,
            p.c.labels_given,
            r.c.status,
            fs.c.id,
            fs.c.index,
            fs.c.size,
            fs.c.status,
        )
        .select_from(p)
        .outerjoin(r, r.c.id == current_run_id(p.c.id))
        .outerjoin(fs, and_(fs.c.run_id == r.c.id, fs.c.index == r.c.session_count - 1))
        .where(p.c.id == bindparam("pid"))
    )


def next_query_from_columns(engine: Engine, cookie: ParticipantCookie, settings: Settings) -> NextView | None:
    """GET /api/me/next's answer when it is a pair to label, in two reads of columns on a plain connection (no ORM
    session or entities: about half of :func:`next_for_cookie`'s CPU, docs/benchmarks.md "Eighth pass"); None
    whenever the answer is anything else or needs checking (the cookie refused, no consent, the end, waiting, a
    control pair's study, the session's end, no pair uploaded yet, a study not in the process's cache, a dropped
    connection): :func:`next_for_cookie` then
    answers, exactly as it answers every request. The conditions are :func:`next_for`'s, in its order."""
    try:
        with engine.connect() as conn:
            if conn.dialect.name == "postgresql":
                conn = conn.execution_options(isolation_level="AUTOCOMMIT")  # each read its own: no BEGIN, COMMIT
            row = conn.execute(_query_state_statement(), {"pid": cookie.participant_id}).first()
            if row is None or not nonce_matches(row[0], cookie.nonce):
                return None
            _, consent_at, finished_at, study_id, labels_given, run_status, fs_id, fs_index, fs_size, fs_status = row
            if consent_at is None or finished_at is not None or run_status in (None, "finished", "failed"):
                return None
            if fs_id is None or fs_status in ("decided", "labelled"):
                return None
            study = studies.cached(engine, study_id)
            if study is None or study.controls:
                return None
            pending = conn.execute(_pending_statement(), {"sid": fs_id}).all()
            conn.commit()
    except DBAPIError as e:
        if not e.connection_invalidated:
            raise
        return None  # the connection was dropped: the full path tries again on a fresh one, as retry_dropped does
    if not pending:
        return None
    view = _query_view(pending, fs_index, fs_size, labels_given)
    return sign_clips(view, settings=settings, participant_id=cookie.participant_id)


@writes
def decide(*, session: Session, participant: Participant, decision: str) -> None:
    """The participant's choice at the end of a session: continue, or end the study."""
    from server.participants.service import finish

    run = session.scalar(select(Run).where(Run.participant_id == participant.id).order_by(Run.sequence.desc()).limit(1))
    if run is None:
        raise HTTPException(status.HTTP_409_CONFLICT, "no run: consent first")
    fs = session.scalar(
        select(FeedbackSession).where(FeedbackSession.run_id == run.id).order_by(FeedbackSession.index.desc()).limit(1)
    )
    if fs is None or fs.status != "labelled":
        raise HTTPException(status.HTTP_409_CONFLICT, "there is no finished session to decide on")
    fs.status, fs.decision = "decided", decision
    session.commit()
    if decision != "continue":
        finish(session=session, participant=participant, reason="complete" if decision == "complete" else "stop")
    notifier.wake(run_key(run.id))  # the worker's long-poll answers with the decision at once


@retry_dropped
def clip_owned_by(*, session: Session, participant_id: int, nonce: str, sha: str) -> bool:
    """A clip is served only to the participant whose current run's queries or behaviour clips use it: the
    participant's cookie (its nonce: 401 when revoked), consent (403) and ownership in two statements."""
    autocommit_reads(session)
    participant = session.scalar(select(Participant).where(Participant.id == participant_id))
    check_session_nonce(participant, nonce)
    assert participant is not None
    if participant.consent_at is None:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "consent is required before anything else")
    run_id = current_run_id(participant_id)
    pairs = exists().where(QueryPair.run_id == run_id, or_(QueryPair.clip0 == sha, QueryPair.clip1 == sha))
    behaviour = (
        exists()
        .where(FeedbackSession.id == BehaviourClip.session_id)
        .where(FeedbackSession.run_id == run_id, BehaviourClip.clip == sha)
    )
    owned = bool(session.scalar(select(or_(pairs, behaviour))))
    session.commit()
    return owned
