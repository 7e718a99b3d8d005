"""Control pairs: gold pairs and repeated pairs mixed into a participant's sessions (study setting ``controls``).

- A **gold** pair is two clips of the participant's own run, from pairs its worker has already uploaded with their
  true returns, whose true returns differ by at least ``gold_margin``: its answer agrees with gold when it picks the
  clip with the higher return.
- A **repeated** pair is one of the participant's answered pairs (left or right) shown again with its sides swapped:
  its answer is consistent when it picks the same segment as before. A pair whose two segments have the same true
  return is never repeated (there is no preference to be consistent with).

After the participant's nth label of a session, a gold pair is due when ``floor(n * gold_rate)`` exceeds the gold
pairs already in that session (likewise repeats); it is shown before the session's next pair (or before its end
page), at the next pair's place in the session's counter, under an id taken from the query pairs' id space
(:func:`reserve_query_id`) and answered at ``POST /api/me/labels``: nothing the participant's page is given tells it
from a pair. A repeat never shows one of the participant's last :data:`RECENT` answered pairs. Control pairs live in
their own table: a worker never sees them (so they are never trained on) and they are
not labels (so they never count against the feedback budget nor in Table 6). Which clips a control shows is drawn by
``random.Random(f"{assignment_seed}:{participant}:{session}:{n}:{kind}")``: the same study and answers give the same
controls.

Per participant: gold agreement (agreeing answers / gold answers with a side) and self-consistency (consistent
answers / repeated answers with a side); "equal" and "can't tell" count in neither. With ``flag_below`` set, a
participant with at least ``flag_min_answers`` answers of a kind and a figure below it is flagged, in the admin area
and the exports; nothing is dropped.
"""

from __future__ import annotations

import itertools
import math
import random
from dataclasses import dataclass
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import func, or_, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from server.core.db import writes
from server.core.models_base import utcnow
from server.labels.models import Label
from server.participants.models import Participant
from server.queries.models import FeedbackSession, QueryPair
from server.queries.schemas import NextView, QueryView
from server.runs.models import Run
from server.studies import arms, outcomes
from server.studies.models import ControlPair, Study

GOLD_POOL = 60
"""Gold pairs are drawn from the clips of the run's latest this-many pairs."""
RECENT = 3
"""A repeat never shows one of the participant's latest this-many answered pairs (they would recognise it)."""
SIDES = ("left", "right")


def _flip(choice: str) -> str:
    return {"left": "right", "right": "left"}.get(choice, choice)


def reserve_query_id(session: Session) -> int:
    """An id of the query pairs' id space that no pair will take: PostgreSQL's ``query_pairs`` id sequence; SQLite's
    AUTOINCREMENT counter for ``query_pairs`` (``sqlite_sequence``, moved on in this write transaction). A control
    pair is shown under it, so its view looks like any pair's and is answered at the same endpoint."""
    if session.get_bind().dialect.name == "postgresql":
        return int(session.scalar(text("SELECT nextval(pg_get_serial_sequence('query_pairs', 'id'))")))
    # the counter is at least every pair's id (AUTOINCREMENT); the row exists once a pair was ever stored
    moved = session.execute(text("UPDATE sqlite_sequence SET seq = seq + 1 WHERE name = 'query_pairs'"))
    if not getattr(moved, "rowcount", 0):
        top = session.scalar(select(func.max(QueryPair.id))) or 0
        session.execute(text("INSERT INTO sqlite_sequence (name, seq) VALUES ('query_pairs', :seq)"), {"seq": top + 1})
    return int(session.scalar(text("SELECT seq FROM sqlite_sequence WHERE name = 'query_pairs'")))


def after_label(*, session: Session, study: Study, participant: Participant, pair: QueryPair, labelled: int) -> None:
    """Add the control pairs due after a label of ``pair`` was stored (in the label's transaction, before its
    commit); ``labelled``: the session's labels with this one, as the label's counter update returned it. A no-op
    for a study without controls."""
    cfg = study.controls
    if not cfg:
        return
    n = labelled
    for kind, rate in (("gold", float(cfg.get("gold_rate", 0.0))), ("repeat", float(cfg.get("repeat_rate", 0.0)))):
        if rate <= 0:
            continue
        have = (
            session.scalar(
                select(func.count(ControlPair.id)).where(
                    ControlPair.session_id == pair.session_id, ControlPair.kind == kind
                )
            )
            or 0
        )
        if math.floor(n * rate + 1e-9) <= have:
            continue
        rng = random.Random(f"{study.assignment_seed}:{participant.id}:{pair.session_id}:{n}:{kind}")
        made = _gold(session, study, pair, rng) if kind == "gold" else _repeat(session, participant, pair, rng)
        if made is None:
            continue  # nothing to build one from yet (no clips far enough apart, no answered pair)
        made.participant_id, made.run_id, made.session_id, made.after_labels = (
            participant.id,
            pair.run_id,
            pair.session_id,
            n,
        )
        made.created_at = utcnow()
        made.public_id = reserve_query_id(session)
        session.add(made)


def _gold(session: Session, study: Study, pair: QueryPair, rng: random.Random) -> ControlPair | None:
    margin = float((study.controls or {}).get("gold_margin", 100.0))
    run = session.get(Run, pair.run_id)
    arm = arms.arm_of(study, run.arm) if run is not None else None
    if arm is not None and arm.get("gold_margin") is not None:
        margin = float(arm["gold_margin"])  # the arm's env has its own scale of returns
    recent = session.execute(
        select(QueryPair.clip0, QueryPair.true_return0, QueryPair.clip1, QueryPair.true_return1)
        .where(QueryPair.run_id == pair.run_id)
        .order_by(QueryPair.id.desc())
        .limit(GOLD_POOL)
    ).all()
    clips: dict[str, float] = {}
    for c0, r0, c1, r1 in recent:
        if r0 is not None:
            clips.setdefault(c0, float(r0))
        if r1 is not None:
            clips.setdefault(c1, float(r1))
    ordered = sorted(clips.items())
    far = [(a, b) for a, b in itertools.combinations(ordered, 2) if abs(a[1] - b[1]) >= margin and a[0] != b[0]]
    if not far:
        return None
    (ca, ra), (cb, rb) = rng.choice(far)
    if rng.random() < 0.5:
        (ca, ra), (cb, rb) = (cb, rb), (ca, ra)
    return ControlPair(
        kind="gold",
        clip0=ca,
        clip1=cb,
        swapped=ra > rb,
        expected="left" if ra > rb else "right",
        true_return0=ra,
        true_return1=rb,
    )


def _repeat(session: Session, participant: Participant, pair: QueryPair, rng: random.Random) -> ControlPair | None:
    repeated = select(ControlPair.source_query_id).where(
        ControlPair.participant_id == participant.id, ControlPair.kind == "repeat"
    )
    # the pairs answered a moment ago are not shown again: they would be recognised as a repeat
    recent = (
        select(Label.query_id)
        .join(QueryPair, QueryPair.id == Label.query_id)
        .where(QueryPair.run_id == pair.run_id)
        .order_by(Label.id.desc())
        .limit(RECENT)
    )
    answered = session.execute(
        select(QueryPair, Label.choice)
        .join(Label, Label.query_id == QueryPair.id)
        .where(
            QueryPair.run_id == pair.run_id,
            Label.choice.in_(SIDES),
            QueryPair.id.not_in(repeated.scalar_subquery()),
            QueryPair.id.not_in(select(recent.subquery().c.query_id)),
            # a pair of two equally good segments (equal true returns) has no answer to be consistent with
            or_(
                QueryPair.true_return0.is_(None),
                QueryPair.true_return1.is_(None),
                QueryPair.true_return0 != QueryPair.true_return1,
            ),
        )
        .order_by(QueryPair.id)
    ).all()
    if not answered:
        return None
    src, choice = rng.choice(answered)
    # as first shown: left, right; now the other way round
    left, right = (src.clip1, src.clip0) if src.swapped else (src.clip0, src.clip1)
    r_left, r_right = (src.true_return1, src.true_return0) if src.swapped else (src.true_return0, src.true_return1)
    return ControlPair(
        kind="repeat",
        source_query_id=src.id,
        clip0=right,
        clip1=left,
        swapped=True,
        expected=_flip(choice),
        true_return0=r_right,
        true_return1=r_left,
    )


def pending_view(*, session: Session, participant: Participant, fs: FeedbackSession, labels_given: int) -> Any:
    """The control pair the participant owes in session ``fs`` (shown before its next pair or its end page), as
    the page's next view; None when none is due. The view is any pair's: its id is of the pairs' id space
    (:attr:`ControlPair.public_id`), it is answered at ``POST /api/me/labels``, and its place in the session is the
    next pair's (the "Pair x of N" counter neither moves on for it nor passes N)."""
    ctl = session.scalar(
        select(ControlPair)
        .where(ControlPair.session_id == fs.id, ControlPair.answered_at.is_(None))
        .order_by(ControlPair.after_labels, ControlPair.id)
        .limit(1)
    )
    if ctl is None:
        return None
    view = QueryView(
        query_id=ctl.public_id,
        session_index=fs.index,
        position=min(ctl.after_labels, fs.size - 1),
        session_size=fs.size,
        left_clip=ctl.clip0,
        right_clip=ctl.clip1,
        ask_goal=False,
    )
    return NextView(state="query", query=view, labels_given=labels_given)


@dataclass
class ControlAck:
    control_id: int
    public_id: int
    choice: str
    duplicate: bool
    answered_at: Any


@writes
def answer(*, session: Session, participant: Participant, study: Study, control_id: int, choice: str, ms: int) -> Any:
    """Record the answer to the control pair shown as query ``control_id`` (its public id; once: the same answer
    again is acknowledged, another one is 409). Called by ``POST /api/me/labels`` for an id that is no pair."""
    ctl = session.scalar(select(ControlPair).where(ControlPair.public_id == control_id).with_for_update())
    if ctl is None or ctl.participant_id != participant.id:
        # as the labels endpoint says of a query that is not the participant's
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no query {control_id} for this participant")
    if participant.finished_at is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, "the study has ended for this participant")
    outcomes.require_comprehension(participant=participant, study=study)
    if choice not in study.allowed_answers:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"choice {choice!r} is not allowed in this study ({', '.join(study.allowed_answers)})",
        )
    if ctl.choice is not None:
        if ctl.choice != choice:
            raise HTTPException(status.HTTP_409_CONFLICT, f"query {control_id} is already labelled {ctl.choice!r}")
        session.commit()
        return ControlAck(ctl.id, ctl.public_id, ctl.choice, True, ctl.answered_at or ctl.created_at)
    ctl.choice, ctl.response_ms, ctl.answered_at = choice, ms, utcnow()
    ctl.agrees = (choice == ctl.expected) if choice in SIDES else None
    try:
        session.commit()
    except IntegrityError:  # pragma: no cover - the row is locked
        session.rollback()
        raise
    return ControlAck(ctl.id, ctl.public_id, choice, False, ctl.answered_at)


# ---- per-participant figures


@dataclass
class ParticipantQuality:
    gold_answered: int = 0
    gold_agreed: int = 0
    repeat_answered: int = 0
    repeat_consistent: int = 0
    flagged: bool = False

    @property
    def gold_agreement(self) -> float | None:
        return self.gold_agreed / self.gold_answered if self.gold_answered else None

    @property
    def consistency(self) -> float | None:
        return self.repeat_consistent / self.repeat_answered if self.repeat_answered else None

    def as_dict(self) -> dict[str, Any]:
        return {
            "gold_answered": self.gold_answered,
            "gold_agreement": self.gold_agreement,
            "repeat_answered": self.repeat_answered,
            "consistency": self.consistency,
            "flagged": self.flagged,
        }


def quality_by_participant(*, session: Session, participant_ids: set[int]) -> dict[int, ParticipantQuality]:
    """The control-pair figures of each of these participants who has a control pair (others: absent)."""
    if not participant_ids:
        return {}
    rows = session.execute(
        select(ControlPair.participant_id, ControlPair.kind, ControlPair.agrees, func.count(ControlPair.id))
        .where(ControlPair.participant_id.in_(participant_ids), ControlPair.agrees.is_not(None))
        .group_by(ControlPair.participant_id, ControlPair.kind, ControlPair.agrees)
    ).all()
    with_controls = select(ControlPair.participant_id).where(ControlPair.participant_id.in_(participant_ids))
    shown = session.execute(
        select(Participant.id, Study.controls)
        .join(Study, Study.id == Participant.study_id)
        .where(Participant.id.in_(with_controls.distinct().scalar_subquery()))
    ).all()
    out = {pid: ParticipantQuality() for pid, _ in shown}
    for pid, kind, agrees, n in rows:
        q = out.setdefault(pid, ParticipantQuality())
        if kind == "gold":
            q.gold_answered += n
            q.gold_agreed += n if agrees else 0
        else:
            q.repeat_answered += n
            q.repeat_consistent += n if agrees else 0
    for pid, cfg in shown:
        q = out[pid]
        below, least = (cfg or {}).get("flag_below"), int((cfg or {}).get("flag_min_answers", 3))
        if below is not None:
            g, c = q.gold_agreement, q.consistency
            q.flagged = (q.gold_answered >= least and g is not None and g < below) or (
                q.repeat_answered >= least and c is not None and c < below
            )
    return out
