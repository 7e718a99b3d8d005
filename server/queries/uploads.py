"""The workers' pair and segment uploads: one pair (``add_pair``), a pair's segment arrays (``store_segments``), or
a chunk of pairs with their segments in one request and one write transaction (``add_pairs``). The rules of a place
(a session's position) are the same for all three: a place holds one pair, and the segments that pair names."""

from __future__ import annotations

import base64
import binascii
import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, cast

from fastapi import HTTPException, status
from sqlalchemy import ColumnDefault, Connection, Dialect, Row, Table, bindparam, insert, or_, select, update
from sqlalchemy.engine import CursorResult
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.cache import studies
from server.core.db import autocommit_reads, writes
from server.core.middleware import MAX_SEGMENT_BYTES
from server.core.models_base import utcnow
from server.queries import segments
from server.queries.models import Clip, FeedbackSession, PairSegments, QueryPair
from server.queries.schemas import PairIn, PairsOut, PairUploadIn
from server.queries.service import get_session_row
from server.runs.models import Run, RunColumns
from server.runs.service import hold_columns, run_config, run_writes
from server.studies import placement
from server.studies.models import Study


@run_writes
def add_pair(*, session: Session, run: Run, index: int, data: PairIn) -> bool:
    """Add one pair to an open session (idempotent on position); its clips must have been uploaded. A pair at a
    position that holds a different pair (other segments or clips: a worker that resumed differently, or took the
    run over) is refused with a 409, so that no label is given to one pair and read back as another's; so is a new
    pair whose place holds uploaded segments of other ids (a pair that can be labelled has its own segments). A
    place without uploaded segments takes the pair (a worker from before the segment upload)."""
    fs = get_session_row(session=session, run=run, index=index)
    _check_place(fs, data.position)
    for sha in (data.clip0, data.clip1):
        if session.get(Clip, sha) is None:
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"clip {sha} was not uploaded")
    if not _place_pair(session=session, run=run, fs=fs, index=index, data=data):
        return False
    run.phase = WAITING
    try:
        session.commit()
        return True
    except IntegrityError:  # the same position uploaded concurrently
        session.rollback()
        stored = session.scalar(
            select(QueryPair).where(QueryPair.session_id == fs.id, QueryPair.position == data.position)
        )
        assert stored is not None
        _same_pair(stored, data, run=run, index=index)
        return False


WAITING = "waiting for labels"
"""The run's phase once a pair of its session can be labelled."""


def _check_place(fs: FeedbackSession | Row[Any, Any], position: int) -> None:
    if position >= fs.size:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"position {position} outside session of {fs.size}")


def _same_pair(stored: QueryPair | Row[Any, Any], data: PairIn, *, run: Run | RunColumns, index: int) -> None:
    """409 unless the stored pair is the one uploaded again."""
    if (stored.segment0, stored.segment1, stored.clip0, stored.clip1) != (
        data.segment0,
        data.segment1,
        data.clip0,
        data.clip1,
    ):
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"session {index} of run {run.id} holds another pair at position {data.position} "
            f"(segments {stored.segment0}, {stored.segment1})",
        )


PAIR_FIELDS = set(PairIn.model_fields)
"""A pair's columns as uploaded (a batch's items carry their segments besides)."""


def _place_pair(*, session: Session, run: Run, fs: FeedbackSession, index: int, data: PairIn) -> bool:
    """:func:`add_pair`'s rules inside the caller's write transaction (the place and the clips checked): the pair
    added (True, not yet committed; the caller sets the run's phase), or the same pair already there (False), or a
    409."""
    reads = _read_places(session.connection(), fs.id, [data.position])
    values = _plan_pair(run=run, fs=fs, index=index, data=data, reads=reads, session=session)
    if values is None:
        return False
    session.add(QueryPair(**values))
    return True


def _plan_pair(
    *,
    run: Run | RunColumns,
    fs: FeedbackSession | Row[Any, Any],
    index: int,
    data: PairIn,
    reads: _PlaceReads,
    study: Study | None = None,
    session: Session | None = None,
) -> dict[str, Any] | None:
    """The row of the pair ``data`` at its place, which ``reads`` says what holds (nothing written): None when the
    same pair is there already, a 409 when another pair is, or segments of other ids; the row is also collected in
    ``reads.new_pairs`` (a batch inserts them all in one statement). ``study``: the run's (needed with a
    :class:`RunColumns`; otherwise the run's placement is read on ``session``)."""
    stored = reads.pairs.get(data.position)
    if stored is not None:
        _same_pair(stored, data, run=run, index=index)
        return None
    uploaded = reads.segments.get(data.position)
    if uploaded is not None and (uploaded[1], uploaded[2]) != (data.segment0, data.segment1):
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"the segments uploaded at position {data.position} of session {index} of run {run.id} are "
            f"{uploaded[1]}, {uploaded[2]}, not {data.segment0}, {data.segment1}: upload the pair's segments first",
        )
    if study is None:
        assert isinstance(run, Run) and session is not None
        swapped = placement.is_swapped(session=session, run=run, session_index=index, position=data.position)
    else:
        swapped = placement.swapped(study, run=run, session_index=index, position=data.position)
    values = {"session_id": fs.id, "run_id": run.id, "swapped": swapped, **data.model_dump(include=PAIR_FIELDS)}
    reads.new_pairs.append(values)
    return values


@dataclass
class _PlaceReads:
    """What places of a session hold: their pairs' columns (:data:`_PAIR_COLUMNS`) and their uploaded segments' (id,
    segment0, segment1)."""

    pairs: dict[int, Row[Any, Any]]
    segments: dict[int, tuple[int | None, str, str]]
    new_pairs: list[dict[str, Any]] = field(default_factory=list)
    new_segments: list[dict[str, Any]] = field(default_factory=list)
    updates: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    """Stored segment rows (id, new values) that a batch replaces (their place holds no pair)."""
    created: list[int] = field(default_factory=list)
    """The positions whose pairs a batch adds."""
    seen: dict[int, tuple[str, str]] = field(default_factory=dict)
    """The segment ids the places held when read (before what a batch plans)."""
    session_id: int = 0
    """The feedback session's id (a batch's)."""
    depends: list[int] = field(default_factory=list)
    """The places whose new pair a batch planned from the segments they held (:attr:`seen`) rather than with
    segments it inserts (which the places' unique constraint guards): read again in the write transaction."""

    def seen_at(self, positions: list[int]) -> dict[int, tuple[str, str]]:
        return {k: v for k, v in self.seen.items() if k in positions}


_QP = cast(Table, QueryPair.__table__)
_PS = cast(Table, PairSegments.__table__)
_TABLES = {t.name: t for t in (_QP, _PS)}
_PAIR_COLUMNS = select(_QP.c.position, _QP.c.segment0, _QP.c.segment1, _QP.c.clip0, _QP.c.clip1)


def _read_places(conn: Connection, session_id: int, positions: list[int]) -> _PlaceReads:
    """The pairs and uploaded segments at ``positions`` of session ``session_id``: two statements however many
    places, read as columns."""
    pairs = conn.execute(_PAIR_COLUMNS.where(_QP.c.session_id == session_id, _QP.c.position.in_(positions))).all()
    segs = _segment_ids(conn, session_id, positions)
    reads = _PlaceReads({p.position: p for p in pairs}, {r[0]: (r[1], r[2], r[3]) for r in segs})
    reads.seen = {r[0]: (r[2], r[3]) for r in segs}
    return reads


def _seen(conn: Connection, session_id: int, positions: list[int]) -> dict[int, tuple[str, str]]:
    """:attr:`_PlaceReads.seen` read again."""
    return {r[0]: (r[2], r[3]) for r in _segment_ids(conn, session_id, positions)}


def _segment_ids(conn: Connection, session_id: int, positions: list[int]) -> list[Any]:
    """(position, id, segment0, segment1) of the segments uploaded at ``positions`` of session ``session_id`` (the
    ids only: the stored archives, up to the upload limit each, are not read)."""
    where = (_PS.c.session_id == session_id, _PS.c.position.in_(positions))
    return list(conn.execute(select(_PS.c.position, _PS.c.id, _PS.c.segment0, _PS.c.segment1).where(*where)))


def check_segments(*, session: Session, run: Run | RunColumns, body: bytes, where: str = "") -> segments.SegmentShapes:
    """The shapes of a pair's segment archive (:func:`server.queries.segments.check`), or a 422 naming what is wrong
    (``where``: which pair of a batch). Called before any write transaction begins: SQLite's single writer is
    never held while an archive is read."""
    study = studies.get(session, run.study_id)
    length = int(run_config(study, run)["segment_length"])
    try:
        return segments.check(body, length=length)
    except segments.BadSegments as e:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"{where}segments: {e}") from None


def add_pairs(*, session: Session, run: RunColumns, index: int, pairs: list[PairUploadIn]) -> PairsOut:
    """A chunk of pairs, each with its segment arrays (base64 of the archive :func:`store_segments` takes) or
    without, in one write transaction with one token check: for each pair in order, what :func:`store_segments`
    and then :func:`add_pair` do for it. All or nothing: a pair refused (a 422, 409 or 413 naming its position)
    stores none of the chunk. Idempotent as those are: a repeated chunk (a retry after a lost answer) stores
    nothing again. The archives are decoded and checked whole before the write transaction begins. Read and
    written as columns on the session's connection (no ORM entity: a chunk of ten took 5 ms of CPU through the ORM,
    while every participant's request arriving meanwhile waited for the GIL)."""
    positions = [p.position for p in pairs]
    if len(set(positions)) != len(positions):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "the batch names a position more than once")
    checked: list[tuple[segments.SegmentShapes, bytes] | None] = []
    for p in pairs:
        if p.segments is None:
            checked.append(None)
            continue
        where = f"pair at position {p.position}: "
        try:
            body = base64.b64decode(p.segments, validate=True)
        except (binascii.Error, ValueError):
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT, f"{where}segments are not base64 (of the .npz archive)"
            ) from None
        if len(body) > MAX_SEGMENT_BYTES:
            raise HTTPException(
                status.HTTP_413_CONTENT_TOO_LARGE,
                f"{where}segment arrays larger than {MAX_SEGMENT_BYTES} bytes (compressed)",
            )
        checked.append((check_segments(session=session, run=run, body=body, where=where), body))
    study = studies.get(session, run.study_id)
    return _store_pairs(session=session, chunk=_Chunk(run, study, index, pairs, checked))


_FS = cast(Table, FeedbackSession.__table__)
_SESSION_COLUMNS = select(_FS.c.id, _FS.c.size)
_CLIPS = cast(Table, Clip.__table__)
_RUNS = cast(Table, Run.__table__)


@dataclass(frozen=True)
class _Chunk:
    """A batch upload as :func:`_store_pairs` takes it: its run, the run's study, the session's index, the pairs and
    each pair's checked archive (its shapes and bytes) or None."""

    run: RunColumns
    study: Study
    index: int
    pairs: list[PairUploadIn]
    checked: list[tuple[segments.SegmentShapes, bytes] | None]


def _store_pairs(*, session: Session, chunk: _Chunk) -> PairsOut:
    """:func:`add_pairs`' reads and rules before the write transaction, its writes in it. Where a chunk only adds
    rows (the usual case: new places, or a repeat of pairs stored already), what it adds is decided from a read
    before SQLite's writer lock is taken, and the write transaction is the run's token check and the inserts: SQLite's
    one writer is held about half as long, and the participants' labels queue behind it for less (docs/benchmarks.md,
    "Eleventh pass"). That read can only be overtaken by this run's own uploads (its token holder's: no other
    writer adds a run's pairs or segments), and the places' unique constraints catch that: the chunk is then
    planned and written again with everything read under the lock, as are a chunk that replaces segments stored
    without their pair and one the read refuses (so the answer, and its error, are the write transaction's)."""
    autocommit_reads(session)
    try:
        plan: _PlaceReads | None = _plan_pairs(session.connection(), chunk)
    except HTTPException:
        plan = None
    session.commit()  # the read ends before the write transaction begins
    if plan is not None and plan.updates:
        plan = None
    try:
        return _write_pairs(session=session, chunk=chunk, plan=plan)
    except _Overtaken:
        return _write_pairs(session=session, chunk=chunk, plan=None)


class _Overtaken(Exception):
    """A chunk planned before its write transaction met a row written since (a unique constraint)."""


@writes
def _write_pairs(*, session: Session, chunk: _Chunk, plan: _PlaceReads | None) -> PairsOut:
    """:func:`_store_pairs`' write transaction: the token checked again, then ``plan``'s rows written, or (``plan``
    None) the chunk planned in the transaction and written."""
    conn = session.connection()
    run, index = chunk.run, chunk.index
    phase = hold_columns(conn, run)
    if plan is not None and plan.depends and plan.seen_at(plan.depends) != _seen(conn, plan.session_id, plan.depends):
        plan = None  # segments uploaded at a place since the plan's read (which the place's rules depend on)
    reads = plan or _plan_pairs(conn, chunk)
    try:
        for update_ in reads.updates:
            conn.execute(_replace_segments(*update_))
        # each INSERT one statement of many rows (not one per row, each of which gives up the GIL and waits for it
        # again while the writer lock is held)
        now = utcnow()
        if reads.new_segments:
            _insert_rows(conn, _PS, reads.new_segments, now)
        if reads.new_pairs:
            _insert_rows(conn, _QP, reads.new_pairs, now)
            if phase != WAITING:  # as the ORM would: only when the phase changes (and updated_at with it)
                conn.execute(update(_RUNS).where(_RUNS.c.id == run.id).values(phase=WAITING, updated_at=now))
        session.commit()
    except IntegrityError:  # a place written since the plan's read, or (under the lock) uploaded concurrently
        session.rollback()
        if plan is not None:
            raise _Overtaken from None
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"pairs of session {index} of run {run.id} were uploaded concurrently; upload them again",
        ) from None
    return PairsOut(created=reads.created)


def _insert_rows(conn: Connection, table: Table, rows: list[dict[str, Any]], now: datetime) -> None:
    """``rows`` inserted into ``table`` by one statement of many rows, compiled once for each size (:func:`_rows_sql`)
    and run as the driver's SQL: not one execution per row (SQLAlchemy's executemany), each of which gives up the
    GIL and waits for it again while SQLite's writer lock is held (under load a chunk's write took 9-15 ms that way
    against 5 ms as one statement, p50, in a scratch measurement with two busy threads), and not SQLAlchemy's own
    statement of many rows, which it compiles anew at every execution (2 ms for ten rows). Every column but the
    key is written: a row's value, else the column's scalar default, and ``now`` for ``created_at``."""
    columns = tuple(c.name for c in table.c if not c.primary_key)
    sql, order, processors = _rows_sql(conn.dialect, table.name, len(rows))
    defaults = {"created_at": now} | {
        c.name: c.default.arg for c in table.c if isinstance(c.default, ColumnDefault) and c.default.is_scalar
    }
    values: dict[str, Any] = {}
    for i, row in enumerate(rows):
        for c, proc in zip(columns, processors, strict=True):
            v = row[c] if c in row else defaults[c]
            values[f"{c}_{i}"] = v if proc is None else proc(v)
    conn.exec_driver_sql(sql, values if order is None else tuple(values[k] for k in order))


@functools.lru_cache(maxsize=256)
def _rows_sql(dialect: Dialect, table: str, n: int) -> tuple[str, Sequence[str] | None, list[Callable | None]]:
    """The SQL of INSERT INTO ``table`` of ``n`` rows of every column but the key for ``dialect``, bound as
    ``{column}_{row}``: the statement, its parameters' order (None: the driver takes them by name) and each column's
    bind processor (its type's conversion of a value for the driver, as SQLAlchemy would apply it)."""
    t = _TABLES[table]
    columns = [c for c in t.c if not c.primary_key]
    stmt = insert(t).values([{c.name: bindparam(f"{c.name}_{i}") for c in columns} for i in range(n)])
    compiled = stmt.compile(dialect=dialect)
    return str(compiled), compiled.positiontup, [c.type.dialect_impl(dialect).bind_processor(dialect) for c in columns]


def _plan_pairs(conn: Connection, chunk: _Chunk) -> _PlaceReads:
    """What a chunk writes, by :func:`add_pair`'s and :func:`store_segments`' rules for each of its pairs in order,
    read on ``conn`` (nothing written): its rows to insert, its segment rows to replace, the positions it creates;
    or the error (404, 409, 422 naming the pair) that refuses it whole."""
    run, study, index, pairs = chunk.run, chunk.study, chunk.index, chunk.pairs
    fs = conn.execute(_SESSION_COLUMNS.where(_FS.c.run_id == run.id, _FS.c.index == index)).first()
    if fs is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"run {run.id} has no session {index}")
    for p in pairs:
        _check_place(fs, p.position)
    shas = {sha for p in pairs for sha in (p.clip0, p.clip1)}
    have = set(conn.scalars(select(_CLIPS.c.sha256).where(_CLIPS.c.sha256.in_(shas))))
    for p in pairs:
        for sha in (p.clip0, p.clip1):
            if sha not in have:
                raise HTTPException(
                    status.HTTP_422_UNPROCESSABLE_CONTENT, f"pair at position {p.position}: clip {sha} was not uploaded"
                )
    reads = _read_places(conn, fs.id, [p.position for p in pairs])
    reads.session_id = fs.id
    for p, seg in zip(pairs, chunk.checked, strict=True):
        if seg is not None:
            _plan_segments(run=run, fs=fs, index=index, position=p.position, ids=(p.segment0, p.segment1),
                           shapes=seg[0], body=seg[1], reads=reads)  # fmt: skip
        if _plan_pair(run=run, fs=fs, index=index, data=p, reads=reads, study=study):
            reads.created.append(p.position)
            if seg is None or p.position in reads.seen:  # the pair's rule read the place's stored segments
                reads.depends.append(p.position)
    return reads


def store_segments(
    *, session: Session, run: Run, index: int, position: int, segment0: str, segment1: str, body: bytes
) -> bool:
    """Store the segment arrays of the pair at ``position`` of session ``index`` (before the pair itself, so that a
    pair a participant can label has them). The archive is checked whole (:func:`server.queries.segments.check`:
    headers and sizes first, then every member read and loaded; 422 naming what is wrong) before the write
    transaction begins, so SQLite's single writer is never held while an archive is read; it is stored as it came.
    Idempotent: the same segments again at a place whose pair exists store nothing and say so (False). A place
    whose pair names other segments is a 409. While no pair exists at the place, the latest upload replaces what
    is there (ids and arrays: it comes from the run's current token holder, and no pair, so no label, ever named
    the old ones). (The body's size limit is the middleware's: :mod:`server.core.middleware`.)"""
    shapes = check_segments(session=session, run=run, body=body)
    return _store_checked_segments(
        session=session, run=run, index=index, position=position, ids=(segment0, segment1), shapes=shapes, body=body
    )


@run_writes
def _store_checked_segments(
    *,
    session: Session,
    run: Run,
    index: int,
    position: int,
    ids: tuple[str, str],
    shapes: segments.SegmentShapes,
    body: bytes,
) -> bool:
    fs = get_session_row(session=session, run=run, index=index)
    _check_place(fs, position)
    changed = _put_segments(
        session=session, run=run, fs=fs, index=index, position=position, ids=ids, shapes=shapes, body=body
    )
    try:
        session.commit()
    except IntegrityError:  # the same place uploaded concurrently: the run's lock and hold() ended with the
        session.rollback()  # rollback, so nothing is written here; the worker's retry enters again cleanly
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"segments of session {index} position {position} of run {run.id} were uploaded concurrently; "
            "upload them again",
        ) from None
    return changed


def _put_segments(
    *,
    session: Session,
    run: Run,
    fs: FeedbackSession,
    index: int,
    position: int,
    ids: tuple[str, str],
    shapes: segments.SegmentShapes,
    body: bytes,
) -> bool:
    """:func:`store_segments`'s rules inside the caller's write transaction (the place checked): whether anything
    was written (not yet committed), or a 409."""
    reads = _read_places(session.connection(), fs.id, [position])
    _plan_segments(run=run, fs=fs, index=index, position=position, ids=ids, shapes=shapes, body=body, reads=reads)
    if reads.new_segments:
        session.add(PairSegments(**reads.new_segments[0]))
        return True
    if not reads.updates:
        return False
    changed: CursorResult[Any] = session.execute(_replace_segments(*reads.updates[0]))  # type: ignore[assignment]
    return bool(changed.rowcount)  # the same archive again: nothing changed (204)


def _plan_segments(
    *,
    run: Run | RunColumns,
    fs: FeedbackSession | Row[Any, Any],
    index: int,
    position: int,
    ids: tuple[str, str],
    shapes: segments.SegmentShapes,
    body: bytes,
    reads: _PlaceReads,
) -> None:
    """:func:`store_segments`'s rules for the place that ``reads`` says what holds (nothing written): the row to
    insert (``reads.new_segments``), or the stored row to replace (``reads.updates``: no pair names it), or nothing
    (the place's pair names these segments: what it was labelled against is kept), or a 409."""
    pair = reads.pairs.get(position)
    if pair is not None and (pair.segment0, pair.segment1) != ids:
        raise HTTPException(
            status.HTTP_409_CONFLICT,
            f"session {index} of run {run.id} holds a pair of segments {pair.segment0}, {pair.segment1} at position "
            f"{position}, not {ids[0]}, {ids[1]}",
        )
    stored = reads.segments.get(position)
    values = {
        "segment0": ids[0],
        "segment1": ids[1],
        "length": shapes.length,
        "obs_dim": shapes.obs_dim,
        "act_dim": shapes.act_dim,
        "size": len(body),
        "data": body,
    }
    if stored is None:
        reads.new_segments.append({"run_id": run.id, "session_id": fs.id, "position": position, **values})
        reads.segments[position] = (None, ids[0], ids[1])  # inserted at the commit
    elif pair is None:
        assert stored[0] is not None
        reads.updates.append((stored[0], values))
        reads.segments[position] = (stored[0], ids[0], ids[1])


def _replace_segments(ps_id: int, values: dict[str, Any]) -> Any:
    """The UPDATE that replaces stored segments (row ``ps_id``) with ``values``, and changes no row when they are the
    same already."""
    differs = or_(
        _PS.c.segment0 != values["segment0"], _PS.c.segment1 != values["segment1"], _PS.c.data != values["data"]
    )
    return update(_PS).where(_PS.c.id == ps_id, differs).values(**values)
