"""A study's conditions (arms) and how participants are assigned to them at consent (in a study with a comprehension
check: when it is passed, so the screened out take no slot).

- **blocked** (between-subject): the kth participant to start takes slot k of the study's assignment sequence. The
  sequence is cut into blocks of ``block_size`` slots (default: twice the arms); each block holds every arm equally
  often, in an order shuffled by ``random.Random(f"{assignment_seed}:{block}")``. After every whole block the arms are
  exactly balanced, and the sequence depends only on the seed, so the assignment of slot k is the same after a restart
  (the slot taken is recorded on the participant). An arm at its ``cap`` is skipped: its slot stays unused and the
  participant takes the next slot whose arm has room; with every arm full, consent is refused (409).
- **within** (within-subject): every participant does every arm, one run after the other (run ``sequence`` 0, 1, ...);
  the orders (the rows of a Williams design: for two arms A-B and B-A; for n arms n orders, 2n for odd n, each arm in
  each place equally often and after each other arm equally often) are the sequence's units, balanced in blocks the
  same way (default block: once the orders), so the orders are counterbalanced across participants. A participant's
  next run is created when one ends by its budget or steps, or by their "training is complete"; "I need to stop"
  ends all of them.
"""

from __future__ import annotations

import random
from typing import Any

from fastapi import HTTPException, status
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.core.models_base import utcnow
from server.participants.models import Participant
from server.runs.models import Run, RunColumns
from server.studies.models import Study


def arm_names(study: Study) -> list[str]:
    return [str(a["name"]) for a in study.arms or []]


def arm_of(study: Study, name: str | None) -> dict[str, Any] | None:
    """The arm called ``name`` (None for a study without arms, or no name)."""
    for a in study.arms or []:
        if a["name"] == name:
            return a
    return None


def williams_orders(n: int) -> list[list[int]]:
    """A Williams design: orders of ``n`` conditions in which each condition takes each place equally often and
    follows each other condition equally often (first-order carry-over balanced). Row 0 is 0, 1, n-1, 2, n-2, ...;
    row i adds i (mod n); an odd ``n`` needs the mirror images too (2n orders). n = 2: [0, 1], [1, 0]; n = 3:
    [0, 1, 2], [1, 2, 0], [2, 0, 1] and their reverses (all six permutations)."""
    first, lo, hi = [0], 1, n - 1
    while len(first) < n:
        first.append(lo)
        lo += 1
        if len(first) < n:
            first.append(hi)
            hi -= 1
    rows = [[(c + i) % n for c in first] for i in range(n)]
    if n % 2:
        rows += [list(reversed(r)) for r in rows]
    return rows


def units(study: Study) -> list[list[str]]:
    """What the sequence assigns: one arm each (blocked) or an order of all arms (within: the rows of a Williams
    design, so that the orders are counterbalanced for place and for which arm came before)."""
    names = arm_names(study)
    if study.assignment == "within":
        return [[names[i] for i in row] for row in williams_orders(len(names))]
    return [[n] for n in names]


def block_size(study: Study) -> int:
    """The study's block size; by default twice the arms (blocked: the next arm is less predictable) or once the
    orders (within: every complete block of participants is a complete Williams design)."""
    n = len(units(study))
    return study.block_size or (n if study.assignment == "within" else 2 * n)


def block(study: Study, index: int) -> list[int]:
    """The unit (index into :func:`units`) of each slot of block ``index``: every unit equally often, shuffled by
    the study's seed and the block's index."""
    n = len(units(study))
    slots = list(range(n)) * (block_size(study) // n)
    random.Random(f"{study.assignment_seed}:{index}").shuffle(slots)
    return slots


def slot_unit(study: Study, slot: int) -> list[str]:
    size = block_size(study)
    return units(study)[block(study, slot // size)[slot % size]]


def assign(*, session: Session, study: Study, participant: Participant) -> None:
    """Give a consenting participant their slot and arm (or order of arms). Called under the study's row lock (the
    consent transaction), so two consents never take one slot; a participant who has a slot keeps it."""
    if not study.arms or participant.assignment_slot is not None:
        return
    last = session.scalar(select(func.max(Participant.assignment_slot)).where(Participant.study_id == study.id))
    slot = 0 if last is None else last + 1
    caps = {str(a["name"]): a.get("cap") for a in study.arms}
    taken = dict(
        session.execute(
            select(Participant.arm, func.count(Participant.id))
            .where(Participant.study_id == study.id, Participant.arm.is_not(None))
            .group_by(Participant.arm)
        ).all()
    )
    for k in range(slot, slot + block_size(study) * len(units(study)) + 1):
        unit = slot_unit(study, k)
        cap = caps.get(unit[0])
        if cap is None or taken.get(unit[0], 0) < cap:
            participant.assignment_slot = k
            participant.arm = unit[0]
            participant.arm_order = unit if study.assignment == "within" else None
            return
    raise HTTPException(
        status.HTTP_409_CONFLICT, "every condition of this study is full: no more participants can take part"
    )


def start(*, session: Session, study: Study, participant: Participant) -> None:
    """Give the participant their arm and first run, once (at consent; in a study with a comprehension check, when
    it is passed). 503 while the study has ``max_pending_runs`` runs waiting for a worker (nothing changes)."""
    if session.scalar(current_run_id_query(participant.id)) is not None:
        return
    # one start at a time per study counts the waiting runs and takes the next slot (PostgreSQL: the study row's
    # lock; SQLite: the write transaction)
    session.execute(select(Study.id).where(Study.id == study.id).with_for_update())
    pending = session.scalar(select(func.count(Run.id)).where(Run.study_id == study.id, Run.status == "pending"))
    if (pending or 0) >= study.max_pending_runs:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            "the study is full right now: too many participants are waiting to start. Please try again in a "
            "few minutes",
            headers={"Retry-After": "120"},
        )
    assign(session=session, study=study, participant=participant)
    session.add(first_run(study=study, participant=participant))


def first_run(*, study: Study, participant: Participant) -> Run:
    """The participant's first run (of their assigned arm, if the study has arms)."""
    return Run(study_id=study.id, participant_id=participant.id, arm=participant.arm, sequence=0)


def next_condition(*, session: Session, run: Run) -> bool:
    """A within-subject participant whose run ``run`` just ended (budget, steps, or their "complete") goes on to their
    next arm: its run is created (pending) and True is returned (the participant's study goes on). False when the
    participant has no arm left (or the study is between-subject)."""
    participant = session.get(Participant, run.participant_id)
    if participant is None or not participant.arm_order or participant.finished_at is not None:
        return False
    nxt = run.sequence + 1
    if nxt >= len(participant.arm_order):
        return False
    exists = session.scalar(select(Run.id).where(Run.participant_id == participant.id, Run.sequence == nxt))
    if exists is None:
        session.add(
            Run(
                study_id=run.study_id,
                participant_id=participant.id,
                arm=participant.arm_order[nxt],
                sequence=nxt,
                created_at=utcnow(),
            )
        )
    return True


def current_run_query(participant_id: int) -> Any:
    """The participant's current run: their latest (highest sequence)."""
    return select(Run).where(Run.participant_id == participant_id).order_by(Run.sequence.desc()).limit(1)


def current_run_id_query(participant_id: int) -> Any:
    return select(Run.id).where(Run.participant_id == participant_id).order_by(Run.sequence.desc()).limit(1)


def shown(study: Study, arm_name: str | None) -> dict[str, Any]:
    """What a participant's pages say of their current run's arm (the study's own values without one): its task
    text, session size and feedback budget."""
    arm = arm_of(study, arm_name) or {}
    options = {**(study.trainer_options or {}), **(arm.get("trainer_options") or {})}
    return {
        "task_text": arm.get("task_text") or study.task_text,
        "queries_per_session": int(options.get("queries_per_session") or study.queries_per_session),
        "feedback_budget": int(options.get("feedback_budget") or study.feedback_budget),
    }


def run_options(study: Study, run: Run | RunColumns) -> dict[str, Any]:
    """What the run's arm changes of the study's trainer config: its algo, env and options."""
    arm = arm_of(study, run.arm)
    if arm is None:
        return {}
    out: dict[str, Any] = {"algo": arm["algo"], "env": arm.get("env_id") or study.env_id}
    out.update(arm.get("trainer_options") or {})
    return out  # (an arm's task_text is for its participants' pages, not for the worker)
