"""What a researcher exports: feedback counts in the shape of the paper's Table 6, every label with its context, the
consent records, and every feedback session with what ended it (the behaviour clips shown and the decision). Each
kind is a :class:`Table` (column names and rows of plain values) that renders as CSV or JSON; the admin pages, the
admin API and ``prefstudy export`` all call :func:`export`.

Conventions:

- Timestamps are ISO 8601 in UTC with the zone (``2025-01-31T09:15:02.123456+00:00``).
- The standard deviation of the counts is the *sample* standard deviation (ddof=1, divisor n-1): the paper's Table 6
  uses it (620, 580, 580 -> mean 593.3, std 23.1; the population std would be 18.9). It is empty for fewer than two
  participants.
- CSV: UTF-8, a header row, no index column, ``\\r\\n`` after every record (RFC 4180), fields quoted when they need
  it. Text that a spreadsheet would run as a formula (beginning with ``= + - @``, a tab or a carriage return) is
  prefixed with ``'``; participant ids come from URLs, so they are untrusted. Empty cells are missing values.
"""

from __future__ import annotations

import csv
import io
import json
import statistics
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from server.labels.models import Label
from server.participants.models import Participant
from server.queries.models import BehaviourClip, FeedbackSession, QueryPair
from server.runs.models import Run
from server.studies import arms, controls, outcomes, placement
from server.studies.controls import ParticipantQuality
from server.studies.models import Study

KINDS = ("counts", "labels", "consent", "sessions", "quality")
FORMATS = ("csv", "json")
STD_CONVENTION = "sample standard deviation (ddof=1, divisor n-1), as in the paper's Table 6"
FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


@dataclass
class Table:
    columns: list[str]
    rows: list[list[Any]]
    meta: dict[str, Any] = field(default_factory=dict)
    """Extra JSON fields (the counts' std convention, their nested rows)."""


# ---- counts (Table 6)


@dataclass
class CountCell:
    column: str
    participant: str
    study: str
    labels: int
    quality: ParticipantQuality | None = None
    """The participant's control-pair figures (studies with control pairs)."""


@dataclass
class CountsRow:
    env: str
    algo: str
    cells: list[CountCell]
    arm: str | None = None
    """The study condition (studies with arms: a row per arm)."""

    @property
    def values(self) -> list[int]:
        return [c.labels for c in self.cells]

    @property
    def mean(self) -> float | None:
        return statistics.fmean(self.values) if self.values else None

    @property
    def std(self) -> float | None:
        return statistics.stdev(self.values) if len(self.values) >= 2 else None


def counts_rows(*, session: Session, study: Study | None) -> list[CountsRow]:
    """One row per (env, algo, arm); one cell per run of a participant who consented and was not screened out: the
    labels given in it (control pairs are not labels and never count). The server refuses labels once a participant
    has ended the study, so every label counts as given before they ended training. A study with arms has a row per
    arm (its algo and env), a within-subject participant a cell in each of their arms' rows. Over all studies
    (``study`` None) a participant id that has runs in two studies of one row gets a column per study, named
    ``id@slug``."""
    n_labels = (
        select(QueryPair.run_id, func.count(Label.id).label("n"))
        .join(Label, Label.query_id == QueryPair.id)
        .group_by(QueryPair.run_id)
        .subquery()
    )
    q = (
        select(Study, Run.arm, Participant.id, Participant.external_id, func.coalesce(n_labels.c.n, 0))
        .select_from(Run)
        .join(Participant, Participant.id == Run.participant_id)
        .join(Study, Study.id == Run.study_id)
        .outerjoin(n_labels, n_labels.c.run_id == Run.id)
        # the screened out (declined, failed the comprehension check) did not take part: no cell, not a 0
        .where(Participant.finish_reason.is_(None) | Participant.finish_reason.not_in(outcomes.SCREENED_REASONS))
        .order_by(Study.id, Participant.id, Run.sequence)
    )
    if study is not None:
        q = q.where(Study.id == study.id)
    found = session.execute(q).all()
    quality = controls.quality_by_participant(session=session, participant_ids={r[2] for r in found})
    rows: dict[tuple[str, str, str | None], CountsRow] = {}
    for st, arm_name, p_id, pid, n in found:
        arm = arms.arm_of(st, arm_name)
        env = (arm.get("env_id") or st.env_id) if arm else st.env_id
        algo = arm["algo"] if arm else st.algo
        row = rows.setdefault((env, algo, arm_name), CountsRow(env, algo, [], arm_name))
        row.cells.append(
            CountCell(column=pid, participant=pid, study=st.slug, labels=int(n), quality=quality.get(p_id))
        )
    for row in rows.values():
        seen: dict[str, int] = {}
        for c in row.cells:
            seen[c.participant] = seen.get(c.participant, 0) + 1
        for c in row.cells:
            if seen[c.participant] > 1:
                c.column = f"{c.participant}@{c.study}"
    return list(rows.values())


def counts_table(*, session: Session, study: Study | None) -> Table:
    """Table 6: a row per (env, algo[, arm]), a column per participant, the mean and sample std. With arms the
    ``arm`` column follows ``algo``; where the study has control pairs the JSON rows carry each participant's
    control-pair figures beside their count (``quality``), and the ``quality`` export has them as a table."""
    rows = counts_rows(session=session, study=study)
    with_arm = any(r.arm is not None for r in rows)
    participants: list[str] = []
    for r in rows:
        participants += [c.column for c in r.cells if c.column not in participants]
    table_rows = []
    for r in rows:
        by_col = {c.column: c.labels for c in r.cells}
        lead = [r.env, r.algo, r.arm] if with_arm else [r.env, r.algo]
        table_rows.append([*lead, *(by_col.get(p) for p in participants), r.mean, r.std])
    json_rows = []
    for r in rows:
        out: dict[str, Any] = {"env": r.env, "algo": r.algo}
        if with_arm:
            out["arm"] = r.arm
        out.update(
            {
                "counts": {c.column: c.labels for c in r.cells},
                "studies": sorted({c.study for c in r.cells}),
                "n": len(r.cells),
                "mean": r.mean,
                "std": r.std,
            }
        )
        if any(c.quality is not None for c in r.cells):
            out["quality"] = {c.column: c.quality.as_dict() for c in r.cells if c.quality is not None}
        json_rows.append(out)
    return Table(
        columns=["env", "algo", *(["arm"] if with_arm else []), *participants, "mean", "std"],
        rows=table_rows,
        meta={"std": STD_CONVENTION, "participants": participants, "rows": json_rows},
    )


# ---- labels


SESSION_CONTEXT = ["study", "env", "algo", "participant", "run_id", "session_index", "session_step"]
"""The leading columns of the labels and sessions exports: where a label or a session belongs."""

LABEL_COLUMNS = [
    *SESSION_CONTEXT,
    "query_id",
    "position",
    "segment0",
    "segment1",
    "choice",
    "swapped",
    "choice_meant",
    "y",
    "response_ms",
    "goal_answer",
    "session_decision",
    "query_created_at",
    "label_created_at",
    "session_completed_at",
    "arm",
    "run_sequence",
    "definition_hash",
]


def labels_table(*, session: Session, study: Study | None) -> Table:
    """Every label with its participant, run, session, query, the pair's segment ids, the choice as pressed (what
    was shown: ``choice``), whether the pair was shown swapped (segment 1 on the left) and the choice as meant
    (``choice_meant``: left = segment 0), y (the probability that segment 1 is preferred, as the trainer reads it;
    empty for can't tell), response time, the goal answer given at the session's last query, the participant's
    decision at the session's end, the times, the run's condition (``arm``) and its place in the participant's order
    (``run_sequence``), and the hash of the study definition the label was given under."""
    q = (
        select(Label, QueryPair, FeedbackSession, Participant, Study, Run)
        .join(QueryPair, QueryPair.id == Label.query_id)
        .join(Run, Run.id == QueryPair.run_id)
        .join(FeedbackSession, FeedbackSession.id == QueryPair.session_id)
        .join(Participant, Participant.id == Label.participant_id)
        .join(Study, Study.id == Participant.study_id)
        .order_by(Label.id)
    )
    if study is not None:
        q = q.where(Study.id == study.id)
    rows = [
        [
            st.slug,
            st.env_id,
            st.algo,
            p.external_id,
            qp.run_id,
            fs.index,
            fs.step,
            qp.id,
            qp.position,
            qp.segment0,
            qp.segment1,
            lab.choice,
            qp.swapped,
            placement.meant(lab.choice, qp.swapped),
            lab.y,
            lab.response_ms,
            lab.goal_answer,
            fs.decision,
            qp.created_at,
            lab.created_at,
            fs.completed_at,
            run.arm,
            run.sequence,
            lab.definition_hash,
        ]
        for lab, qp, fs, p, st, run in session.execute(q)
    ]
    return Table(columns=list(LABEL_COLUMNS), rows=rows)


# ---- consent


CONSENT_COLUMNS = [
    "study",
    "participant",
    "status",
    "consent_version",
    "consent_at",
    "declined",
    "declined_at",
    "entered_at",
    "finished_at",
    "finish_reason",
]


def consent_status(p: Participant) -> str:
    if p.declined_at is not None:
        return "declined"
    return "consented" if p.consent_at is not None else "pending"


def consent_table(*, session: Session, study: Study | None) -> Table:
    """One record per participant who entered: consented (version and time), declined (time), or pending."""
    q = select(Participant, Study).join(Study, Study.id == Participant.study_id).order_by(Participant.id)
    if study is not None:
        q = q.where(Study.id == study.id)
    rows = [
        [
            st.slug,
            p.external_id,
            consent_status(p),
            p.consent_version,
            p.consent_at,
            p.declined_at is not None,
            p.declined_at,
            p.created_at,
            p.finished_at,
            p.finish_reason,
        ]
        for p, st in session.execute(q)
    ]
    return Table(columns=list(CONSENT_COLUMNS), rows=rows)


# ---- sessions


SESSION_COLUMNS = [
    *SESSION_CONTEXT,
    "size",
    "labels",
    "labels_so_far",
    "status",
    "behaviour_clips",
    "behaviour_reached_goal",
    "decision",
    "created_at",
    "completed_at",
    "loop",
    "answered_step",
    "trained_step",
    "page_ms",
    "arm",
]


def sessions_table(*, session: Session, study: Study | None) -> Table:
    """One row per feedback session, in order within each run: its env step, size, the labels given in it and the
    participant's total so far, its status (open, labelled, decided), how many recent-behaviour clips the session's
    end page showed and how many of those episodes reached the goal (the environment's success; never shown to the
    participant, empty where the trainer did not say), the participant's decision, and the trainer's loop with the env
    steps at which the session's labels reached it and were trained on (``session_step`` is the step it was asked at;
    in the synchronous loop all three are equal)."""
    n_labels = (
        select(QueryPair.session_id, func.count(Label.id).label("n"))
        .join(Label, Label.query_id == QueryPair.id)
        .group_by(QueryPair.session_id)
        .subquery()
    )
    behaviour = (
        select(
            BehaviourClip.session_id,
            func.count(BehaviourClip.id).label("clips"),
            func.count(BehaviourClip.success).label("known"),
            func.sum(case((BehaviourClip.success > 0, 1), else_=0)).label("reached"),
        )
        .group_by(BehaviourClip.session_id)
        .subquery()
    )
    q = (
        select(
            FeedbackSession,
            Run.id,
            Run.arm,
            Participant.external_id,
            Study,
            func.coalesce(n_labels.c.n, 0),
            behaviour.c.clips,
            behaviour.c.known,
            behaviour.c.reached,
        )
        .join(Run, Run.id == FeedbackSession.run_id)
        .join(Participant, Participant.id == Run.participant_id)
        .join(Study, Study.id == Run.study_id)
        .outerjoin(n_labels, n_labels.c.session_id == FeedbackSession.id)
        .outerjoin(behaviour, behaviour.c.session_id == FeedbackSession.id)
        .order_by(Study.id, Run.id, FeedbackSession.index)
    )
    if study is not None:
        q = q.where(Study.id == study.id)
    rows = []
    so_far: dict[int, int] = {}
    for fs, run_id, arm, pid, st, labels, clips, known, reached in session.execute(q):
        so_far[run_id] = so_far.get(run_id, 0) + int(labels)
        rows.append(
            [
                st.slug,
                st.env_id,
                st.algo,
                pid,
                run_id,
                fs.index,
                fs.step,
                fs.size,
                int(labels),
                so_far[run_id],
                fs.status,
                int(clips or 0),
                int(reached) if clips and known == clips else None,
                fs.decision,
                fs.created_at,
                fs.completed_at,
                fs.loop,
                fs.answered_step,
                fs.trained_step,
                fs.page_ms,
                arm,
            ]
        )
    return Table(columns=list(SESSION_COLUMNS), rows=rows)


# ---- quality (control pairs)


QUALITY_COLUMNS = [
    "study",
    "participant",
    "arm",
    "arm_order",
    "labels",
    "gold_answered",
    "gold_agreement",
    "repeat_answered",
    "consistency",
    "flagged",
]


def quality_table(*, session: Session, study: Study | None) -> Table:
    """One row per participant who consented: their arm (and within-subject order), the labels they gave, and their
    control-pair figures (:mod:`server.studies.controls`): gold pairs answered with a side and the share agreeing
    with gold, repeated pairs answered with a side and the share consistent with the first answer, and whether the
    study's threshold flags them (flagged participants are kept in every export; the researcher decides)."""
    n_labels = select(Label.participant_id, func.count(Label.id).label("n")).group_by(Label.participant_id).subquery()
    q = (
        select(Participant, Study, func.coalesce(n_labels.c.n, 0))
        .join(Study, Study.id == Participant.study_id)
        .outerjoin(n_labels, n_labels.c.participant_id == Participant.id)
        .where(Participant.consent_at.is_not(None))
        .order_by(Participant.id)
    )
    if study is not None:
        q = q.where(Study.id == study.id)
    found = session.execute(q).all()
    quality = controls.quality_by_participant(session=session, participant_ids={p.id for p, _, _ in found})
    rows = []
    for p, st, n in found:
        qa = quality.get(p.id, controls.ParticipantQuality())
        rows.append(
            [
                st.slug,
                p.external_id,
                p.arm,
                "-".join(p.arm_order) if p.arm_order else None,
                int(n),
                qa.gold_answered,
                qa.gold_agreement,
                qa.repeat_answered,
                qa.consistency,
                qa.flagged,
            ]
        )
    return Table(columns=list(QUALITY_COLUMNS), rows=rows)


# ---- rendering


def export_table(*, session: Session, kind: str, study: Study | None) -> Table:
    if kind == "counts":
        return counts_table(session=session, study=study)
    if kind == "labels":
        return labels_table(session=session, study=study)
    if kind == "consent":
        return consent_table(session=session, study=study)
    if kind == "sessions":
        return sessions_table(session=session, study=study)
    if kind == "quality":
        return quality_table(session=session, study=study)
    raise ValueError(f"unknown export {kind!r}: one of {', '.join(KINDS)}")


def json_value(v: Any) -> Any:
    return v.isoformat() if isinstance(v, datetime) else v


def csv_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, datetime):
        return v.isoformat()
    if isinstance(v, float):
        return repr(v)
    s = str(v)
    return "'" + s if isinstance(v, str) and s.startswith(FORMULA_START) else s


def to_csv(table: Table) -> str:
    buf = io.StringIO(newline="")
    w = csv.writer(buf, lineterminator="\r\n", quoting=csv.QUOTE_MINIMAL)
    w.writerow([csv_cell(c) for c in table.columns])
    for row in table.rows:
        w.writerow([csv_cell(v) for v in row])
    return buf.getvalue()


def to_json_data(table: Table, kind: str, study: Study | None) -> dict[str, Any]:
    out: dict[str, Any] = {"kind": kind, "study": study.slug if study else None}
    if kind == "counts":
        out.update(table.meta)
    else:
        out["columns"] = table.columns
        out["rows"] = [{c: json_value(v) for c, v in zip(table.columns, row, strict=True)} for row in table.rows]
    return out


def export(*, session: Session, kind: str, fmt: str, study: Study | None) -> str:
    """The export ``kind`` (counts, labels, consent) of ``study`` (None: all studies) as CSV or JSON text."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}: csv or json")
    table = export_table(session=session, kind=kind, study=study)
    if fmt == "csv":
        return to_csv(table)
    return json.dumps(to_json_data(table, kind, study), indent=2, ensure_ascii=False) + "\n"


def filename(kind: str, fmt: str, study: Study | None) -> str:
    return f"prefstudy-{study.slug if study else 'all'}-{kind}.{fmt}"
