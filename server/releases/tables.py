"""The release's Parquet tables (``pairs``, ``controls``, ``participants``): their schemas, the rows read for them
(one snapshot, :func:`server.releases.service.snapshot`) and their writers, with the participant-id hash they all
use. :func:`server.releases.service.release` calls them in order and writes the rest of the release."""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from sqlalchemy import and_, func, select
from sqlalchemy.orm import Session

from server.labels.models import Label
from server.participants.models import Participant
from server.queries import segments
from server.queries.models import FeedbackSession, PairSegments, QueryPair
from server.runs.models import Run
from server.runs.service import run_config
from server.studies import arms, controls, placement
from server.studies.models import ControlPair, Study, StudyVersion

BATCH = 256
"""Pairs decoded and written per Parquet row group (and per progress line)."""


def participant_hash(salt: str, external_id: str) -> str:
    """A participant's id in a release: the first 16 hex digits of HMAC-SHA256 under the study's salt."""
    return "p-" + hmac.new(salt.encode(), external_id.encode(), hashlib.sha256).hexdigest()[:16]


# ---- the columns


F32_2D = pa.list_(pa.list_(pa.float32()))
F64_1D = pa.list_(pa.float64())
PAIR_SCHEMA = pa.schema(
    [
        ("participant", pa.string()),
        ("kind", pa.string()),
        ("study", pa.string()),
        ("arm", pa.string()),
        ("env", pa.string()),
        ("algo", pa.string()),
        ("study_version_hash", pa.string()),
        ("definition_hash", pa.string()),
        ("study_version", pa.int64()),
        ("run_id", pa.int64()),
        ("run_sequence", pa.int64()),
        ("session", pa.int64()),
        ("session_step", pa.int64()),
        ("pair_id", pa.int64()),
        ("position", pa.int64()),
        ("segment0_id", pa.string()),
        ("segment1_id", pa.string()),
        ("choice_shown", pa.string()),
        ("swapped", pa.bool_()),
        ("choice", pa.string()),
        ("y", pa.float64()),
        ("response_ms", pa.float64()),
        ("goal_answer", pa.string()),
        ("session_decision", pa.string()),
        ("clip0_sha256", pa.string()),
        ("clip1_sha256", pa.string()),
        ("has_segments", pa.bool_()),
        ("margin", pa.float64()),
        ("segment_length", pa.int64()),
        ("segment0_obs", F32_2D),
        ("segment1_obs", F32_2D),
        ("segment0_act", F32_2D),
        ("segment1_act", F32_2D),
        ("privileged_reward0", F64_1D),
        ("privileged_reward1", F64_1D),
        ("privileged_return0", pa.float64()),
        ("privileged_return1", pa.float64()),
    ]
)
PRIVILEGED = [n for n in PAIR_SCHEMA.names if n.startswith("privileged_")]


def nested_f32(arrays: list[np.ndarray | None]) -> pa.Array:
    """``list<list<float32>>`` of [T, dim] arrays (None: a null row), built from flat buffers."""
    outer, inner, values, mask = [0], [0], [], []
    for a in arrays:
        mask.append(a is None)
        if a is None:
            outer.append(outer[-1])
            continue
        t, d = a.shape
        inner.extend((inner[-1] + d * np.arange(1, t + 1)).tolist())
        outer.append(outer[-1] + t)
        values.append(np.asarray(a, np.float32).reshape(-1))
    flat = np.concatenate(values) if values else np.zeros(0, np.float32)
    rows = pa.ListArray.from_arrays(pa.array(inner, pa.int32()), pa.array(flat, pa.float32()))
    return pa.ListArray.from_arrays(pa.array(outer, pa.int32()), rows, mask=pa.array(mask))


def list_f64(arrays: list[np.ndarray | None]) -> pa.Array:
    return pa.array([None if a is None else np.asarray(a, np.float64) for a in arrays], F64_1D)


# ---- what the release reads


@dataclass
class ArmInfo:
    name: str | None
    env: str
    algo: str
    options: dict[str, Any]
    """The run config of the arm (budgets, segment length, ...), as a worker gets it (less the run's seed)."""


def arm_infos(study: Study) -> list[ArmInfo]:
    names: list[str | None] = [str(a["name"]) for a in study.arms or []] or [None]
    out = []
    for name in names:
        cfg = run_config(study, Run(id=0, arm=name, sequence=0))
        cfg.pop("seed", None)
        arm = arms.arm_of(study, name)
        out.append(ArmInfo(name, str(cfg["env"]), str(arm["algo"] if arm else study.algo), cfg))
    return out


@dataclass
class Counts:
    pairs: int = 0
    pairs_with_segments: int = 0
    segments_not_uploaded: int = 0
    """Labelled pairs whose place holds no uploaded segments (a worker from before the segment upload)."""
    segments_mismatched: int = 0
    """Labelled pairs whose place holds segments of other ids (stored before the server refused such a pair)."""
    unreadable_segments: int = 0
    """Labelled pairs whose stored archive cannot be read back (stored before the upload's full check)."""
    controls: int = 0
    clips: int = 0
    per_participant: dict[str, dict[str, int]] = field(default_factory=dict)
    """participant hash -> arm (or "-") -> labels."""
    choices: dict[str, int] = field(default_factory=dict)


def _label_rows(session: Session, study: Study) -> Any:
    return session.execute(
        select(Label, QueryPair, FeedbackSession, Participant, Run, PairSegments.id)
        .join(QueryPair, QueryPair.id == Label.query_id)
        .join(Run, Run.id == QueryPair.run_id)
        .join(FeedbackSession, FeedbackSession.id == QueryPair.session_id)
        .join(Participant, Participant.id == Label.participant_id)
        .outerjoin(
            PairSegments,
            and_(PairSegments.session_id == QueryPair.session_id, PairSegments.position == QueryPair.position),
        )
        .where(Participant.study_id == study.id)
        .order_by(Label.id)
    ).all()


def _segment_data(session: Session, ids: list[int]) -> dict[int, tuple[str, str, bytes]]:
    if not ids:
        return {}
    rows = session.execute(
        select(PairSegments.id, PairSegments.segment0, PairSegments.segment1, PairSegments.data).where(
            PairSegments.id.in_(ids)
        )
    ).all()
    return {r[0]: (r[1], r[2], bytes(r[3])) for r in rows}


@dataclass
class Released:
    """What the pairs table released, for the Minari export and the card."""

    segments: dict[tuple[int, str], dict[str, Any]] = field(default_factory=dict)
    """(run id, segment id) -> env, participant, arm, obs, act, reward: each released segment once."""
    clips: dict[str, int] = field(default_factory=dict)
    """clip sha -> the session id that made it."""


def write_pairs(
    *,
    session: Session,
    study: Study,
    salt: str,
    path: Path,
    counts: Counts,
    released: Released,
    progress: Callable[[str], None],
) -> None:
    versions = {
        v.definition_hash: v.version
        for v in session.scalars(select(StudyVersion).where(StudyVersion.study_id == study.id))
    }
    info = {a.name: a for a in arm_infos(study)}
    rows = _label_rows(session, study)
    total = len(rows)
    progress(f"pairs: {total} labels to release")
    with pq.ParquetWriter(path, PAIR_SCHEMA, compression="zstd") as writer:
        for start in range(0, total, BATCH):
            chunk = rows[start : start + BATCH]
            data = _segment_data(session, [r[5] for r in chunk if r[5] is not None])
            cols: dict[str, list[Any]] = {n: [] for n in PAIR_SCHEMA.names}
            for lab, qp, fs, p, run, seg_id in chunk:
                arm = info.get(run.arm) or info[next(iter(info))]
                who = participant_hash(salt, p.external_id)
                stored = data.get(seg_id) if seg_id is not None else None
                arrays = None
                if stored is None:
                    counts.segments_not_uploaded += 1
                elif (stored[0], stored[1]) != (qp.segment0, qp.segment1):
                    counts.segments_mismatched += 1
                else:
                    try:
                        arrays = segments.decode(stored[2])
                    except segments.BadSegments as e:
                        counts.unreadable_segments += 1
                        progress(f"pair {qp.id}: its segments are unreadable ({e}); released without them")
                r0 = None if arrays is None else arrays["reward0"].astype(np.float64)
                r1 = None if arrays is None else arrays["reward1"].astype(np.float64)
                meant = placement.meant(lab.choice, qp.swapped)
                values = {
                    "participant": who,
                    "kind": "query",
                    "study": study.slug,
                    "arm": run.arm,
                    "env": arm.env,
                    "algo": arm.algo,
                    "study_version_hash": lab.definition_hash,
                    "definition_hash": lab.definition_hash,
                    "study_version": versions.get(lab.definition_hash) if lab.definition_hash else None,
                    "run_id": run.id,
                    "run_sequence": run.sequence,
                    "session": fs.index,
                    "session_step": fs.step,
                    "pair_id": qp.id,
                    "position": qp.position,
                    "segment0_id": qp.segment0,
                    "segment1_id": qp.segment1,
                    "choice_shown": lab.choice,
                    "swapped": bool(qp.swapped),
                    "choice": meant,
                    "y": lab.y,
                    "response_ms": float(lab.response_ms),
                    "goal_answer": lab.goal_answer,
                    "session_decision": fs.decision,
                    "clip0_sha256": qp.clip0,
                    "clip1_sha256": qp.clip1,
                    "has_segments": arrays is not None,
                    "margin": fs.margin,
                    "segment_length": None if arrays is None else int(arrays["obs0"].shape[0]),
                    "segment0_obs": None if arrays is None else arrays["obs0"],
                    "segment1_obs": None if arrays is None else arrays["obs1"],
                    "segment0_act": None if arrays is None else arrays["act0"],
                    "segment1_act": None if arrays is None else arrays["act1"],
                    "privileged_reward0": r0,
                    "privileged_reward1": r1,
                    "privileged_return0": float(r0.sum()) if r0 is not None else qp.true_return0,
                    "privileged_return1": float(r1.sum()) if r1 is not None else qp.true_return1,
                }
                for k, v in values.items():
                    cols[k].append(v)
                counts.pairs += 1
                counts.pairs_with_segments += arrays is not None
                by_arm = counts.per_participant.setdefault(who, {})
                by_arm[run.arm or "-"] = by_arm.get(run.arm or "-", 0) + 1
                counts.choices[meant] = counts.choices.get(meant, 0) + 1
                released.clips.setdefault(qp.clip0, fs.id)
                released.clips.setdefault(qp.clip1, fs.id)
                if arrays is not None:
                    for i, seg in ((0, qp.segment0), (1, qp.segment1)):
                        released.segments.setdefault(
                            (run.id, seg),
                            {
                                "env": arm.env,
                                "arm": run.arm,
                                "participant": who,
                                "run_id": run.id,
                                "segment_id": seg,
                                "obs": arrays[f"obs{i}"],
                                "act": arrays[f"act{i}"],
                                "reward": arrays[f"reward{i}"],
                            },
                        )
            arrays_cols = {
                n: nested_f32(cols[n]) if PAIR_SCHEMA.field(n).type == F32_2D else None for n in PAIR_SCHEMA.names
            }
            batch = pa.record_batch(
                [
                    arrays_cols[n]
                    if arrays_cols[n] is not None
                    else (
                        list_f64(cols[n])
                        if PAIR_SCHEMA.field(n).type == F64_1D
                        else pa.array(cols[n], PAIR_SCHEMA.field(n).type)
                    )
                    for n in PAIR_SCHEMA.names
                ],
                schema=PAIR_SCHEMA,
            )
            writer.write_batch(batch)
            progress(f"pairs: {min(start + BATCH, total)}/{total}")


CONTROL_SCHEMA = pa.schema(
    [
        ("participant", pa.string()),
        ("kind", pa.string()),
        ("arm", pa.string()),
        ("run_id", pa.int64()),
        ("session", pa.int64()),
        ("after_labels", pa.int64()),
        ("source_pair_id", pa.int64()),
        ("left_clip_sha256", pa.string()),
        ("right_clip_sha256", pa.string()),
        ("expected_shown", pa.string()),
        ("choice_shown", pa.string()),
        ("agrees", pa.bool_()),
        ("response_ms", pa.float64()),
        ("privileged_return_left", pa.float64()),
        ("privileged_return_right", pa.float64()),
    ]
)


def write_controls(
    *, session: Session, study: Study, salt: str, path: Path, counts: Counts, released: Released
) -> None:
    """The control pairs shown (answered or not) with their answers: gold pairs (``expected_shown``: the side with
    the higher true return) and repeats (the side that means the earlier answer)."""
    rows = session.execute(
        select(ControlPair, Participant.external_id, Run.arm, FeedbackSession.index)
        .join(Participant, Participant.id == ControlPair.participant_id)
        .join(Run, Run.id == ControlPair.run_id)
        .join(FeedbackSession, FeedbackSession.id == ControlPair.session_id)
        .where(Participant.study_id == study.id)
        .order_by(ControlPair.id)
    ).all()
    cols: dict[str, list[Any]] = {n: [] for n in CONTROL_SCHEMA.names}
    for ctl, pid, arm, index in rows:
        values = {
            "participant": participant_hash(salt, pid),
            "kind": ctl.kind,
            "arm": arm,
            "run_id": ctl.run_id,
            "session": index,
            "after_labels": ctl.after_labels,
            "source_pair_id": ctl.source_query_id,
            "left_clip_sha256": ctl.clip0,
            "right_clip_sha256": ctl.clip1,
            "expected_shown": ctl.expected,
            "choice_shown": ctl.choice,
            "agrees": ctl.agrees,
            "response_ms": None if ctl.response_ms is None else float(ctl.response_ms),
            "privileged_return_left": ctl.true_return0,
            "privileged_return_right": ctl.true_return1,
        }
        for k, v in values.items():
            cols[k].append(v)
        released.clips.setdefault(ctl.clip0, ctl.session_id)
        released.clips.setdefault(ctl.clip1, ctl.session_id)
    counts.controls = len(rows)
    pq.write_table(pa.table(cols, schema=CONTROL_SCHEMA), path, compression="zstd")


PARTICIPANT_SCHEMA = pa.schema(
    [
        ("participant", pa.string()),
        ("arm", pa.string()),
        ("arm_order", pa.string()),
        ("consent_version", pa.string()),
        ("outcome", pa.string()),
        ("labels", pa.int64()),
        ("gold_answered", pa.int64()),
        ("gold_agreement", pa.float64()),
        ("repeat_answered", pa.int64()),
        ("consistency", pa.float64()),
        ("flagged", pa.bool_()),
    ]
)


def participant_rows(*, session: Session, study: Study, salt: str) -> list[dict[str, Any]]:
    """One row per participant who consented: arm, labels on query pairs, control-pair figures, how it ended."""
    n_labels = select(Label.participant_id, func.count(Label.id).label("n")).group_by(Label.participant_id).subquery()
    found = session.execute(
        select(Participant, func.coalesce(n_labels.c.n, 0))
        .outerjoin(n_labels, n_labels.c.participant_id == Participant.id)
        .where(Participant.study_id == study.id, Participant.consent_at.is_not(None))
        .order_by(Participant.id)
    ).all()
    quality = controls.quality_by_participant(session=session, participant_ids={p.id for p, _ in found})
    out = []
    for p, n in found:
        q = quality.get(p.id, controls.ParticipantQuality())
        out.append(
            {
                "participant": participant_hash(salt, p.external_id),
                "arm": p.arm,
                "arm_order": "-".join(p.arm_order) if p.arm_order else None,
                "consent_version": p.consent_version,
                "outcome": p.finish_reason or ("in progress" if p.finished_at is None else None),
                "labels": int(n),
                "gold_answered": q.gold_answered,
                "gold_agreement": q.gold_agreement,
                "repeat_answered": q.repeat_answered,
                "consistency": q.consistency,
                "flagged": q.flagged,
            }
        )
    return out


def write_participants(path: Path, rows: list[dict[str, Any]]) -> None:
    cols = {n: [r[n] for r in rows] for n in PARTICIPANT_SCHEMA.names}
    pq.write_table(pa.table(cols, schema=PARTICIPANT_SCHEMA), path, compression="zstd")
