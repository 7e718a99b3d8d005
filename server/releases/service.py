"""``prefstudy release``: a self-contained dataset of one study, read from the server's database and clip store.

The release directory holds:

- ``pairs.parquet``: one row per label a participant gave on a query pair (the rows of ``prefstudy export labels``
  for the study), with both segments' observations and actions (``list<list<float32>>``, T x dim) and, in the
  columns named ``privileged_*``, their per-step true rewards and returns (what a simulated teacher reads; never
  shown to a participant). Segment 0 is the pair's first segment as the trainer asked it; ``choice_shown`` is the
  key pressed, ``choice`` the same in segment terms (left = segment 0), ``y`` the probability that segment 1 is
  preferred (0, 1, 0.5 for equal, null for can't tell).
- ``controls.parquet``: the control pairs shown (gold and repeated pairs) and their answers; ``participants.parquet``:
  one row per consenting participant (arm, labels, control-pair figures, how their part ended).
- ``minari/<namespace>/<name>-v<N>/data/``: the released segments as Minari datasets (HDF5), one per env id.
- ``clips/`` (``--with-clips``): every clip the released pairs and controls show, named by its SHA-256, with the
  render settings the worker made them with (``clips/render.json``).
- ``README.md`` (the dataset card, :mod:`server.releases.card`) and ``release.json`` (metadata, file hashes).

Participant ids are replaced by ``HMAC-SHA256(salt, id)`` (the first 16 hex digits): the salt is the study's
(``studies.release_salt``), kept in the server's database and never written to a release, so a participant has the
same hash in every release of the study and the hash cannot be reversed by trying ids. No consent text, no
Prolific study or session id, no timestamps of a participant's answers are released.

The release is written into a temporary directory beside ``out`` and renamed into place at the end: a failure
leaves nothing behind (and an existing release replaced with ``force`` stays as it was until the new one is whole).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import select, text
from sqlalchemy.engine import Connection
from sqlalchemy.orm import Session

from server.queries.models import FeedbackSession
from server.queries.service import clip_path, fsync_dir
from server.releases.files import ReleaseError, check_out, files, fsync_tree, remove_stale_partials, sha256_file
from server.releases.tables import (
    PRIVILEGED,
    Counts,
    Released,
    arm_infos,
    participant_rows,
    write_controls,
    write_pairs,
    write_participants,
)
from server.studies.models import Study, StudyVersion, new_release_salt

FORMAT_VERSION = 1


def study_salt(*, session: Session, study: Study) -> str:
    """The study's release salt, made once (a study created before migration 0007 always has one from it)."""
    if not study.release_salt:
        study.release_salt = new_release_salt()
        session.commit()
    return str(study.release_salt)


def copy_clips(
    *, session: Session, clip_dir: Path, out: Path, released: Released, counts: Counts, progress: Callable[[str], None]
) -> None:
    """Every clip the release shows, as ``clips/<sha256>.mp4`` (checked against its name), and ``clips/render.json``:
    each clip's render settings (those its session's worker reported)."""
    (out / "clips").mkdir()
    renders: dict[int, Any] = {i: r for i, r in session.execute(select(FeedbackSession.id, FeedbackSession.render))}
    index: dict[str, Any] = {}
    for i, (sha, session_id) in enumerate(sorted(released.clips.items())):
        src = clip_path(clip_dir, sha)
        try:
            body = src.read_bytes()
        except OSError as e:
            raise ReleaseError(f"clip {sha} is not in the clip store ({src}: {e.strerror or e})") from None
        if hashlib.sha256(body).hexdigest() != sha:
            raise ReleaseError(f"clip {src} does not match its SHA-256 (the clip store is damaged)")
        (out / "clips" / f"{sha}.mp4").write_bytes(body)
        index[sha] = {"bytes": len(body), "render": renders.get(session_id)}
        if (i + 1) % 200 == 0:
            progress(f"clips: {i + 1}/{len(released.clips)}")
    (out / "clips" / "render.json").write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
    counts.clips = len(index)


def snapshot(session: Session) -> None:
    """Read everything after this in one snapshot, so the release's files agree with one another while workers and
    participants go on writing: the transaction so far (the study's lookup, its salt) ends, and the next one is,
    on PostgreSQL, REPEATABLE READ and read-only (its snapshot is taken at its first statement); on SQLite it is
    one deferred read transaction, which under WAL reads one snapshot from its first read to its end (writers go
    on meanwhile and are not blocked by it)."""
    session.commit()
    if session.get_bind().dialect.name == "postgresql":
        session.connection(execution_options={"isolation_level": "REPEATABLE READ"})
        session.execute(text("SET TRANSACTION READ ONLY"))


@dataclass
class ReleaseResult:
    out: Path
    counts: Counts
    minari: list[str]


def release(
    *,
    session: Session,
    study: Study,
    out: Path,
    clip_dir: Path,
    with_clips: bool = False,
    force: bool = False,
    protected: tuple[Path, ...] = (),
    progress: Callable[[str], None] = lambda _msg: None,
) -> ReleaseResult:
    """Write the release of ``study`` to ``out`` (see the module's docstring). ``out`` never equals or contains the
    clip store, the SQLite file or any of ``protected`` (the CLI passes the data directory)."""
    from server.releases import card, minari_export

    out = out.resolve()
    guard = [clip_dir, *protected]
    bind = session.get_bind()
    url = bind.engine.url if isinstance(bind, Connection) else bind.url
    if url.get_backend_name() == "sqlite" and url.database and url.database != ":memory:":
        guard.append(Path(url.database))
    check_out(out, force, guard)
    made_parent = not out.parent.exists()
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out)
    salt = study_salt(session=session, study=study)
    snapshot(session)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-", dir=out.parent))
    try:
        counts, released = Counts(), Released()
        write_pairs(
            session=session, study=study, salt=salt, path=tmp / "pairs.parquet", counts=counts, released=released,
            progress=progress,
        )  # fmt: skip
        write_controls(
            session=session, study=study, salt=salt, path=tmp / "controls.parquet", counts=counts, released=released
        )
        people = participant_rows(session=session, study=study, salt=salt)
        write_participants(tmp / "participants.parquet", people)
        progress(f"minari: {len(released.segments)} segments")
        datasets = minari_export.write(root=tmp / "minari", study=study, segments=list(released.segments.values()))
        if with_clips:
            copy_clips(session=session, clip_dir=clip_dir, out=tmp, released=released, counts=counts, progress=progress)
        infos = arm_infos(study)
        meta = {
            "format": "prefstudy-release",
            "format_version": FORMAT_VERSION,
            "study": study.slug,
            "title": study.title,
            "definition_version": study.definition_version,
            "definition_hash": study.definition_hash,
            "versions": {
                str(v.version): v.definition_hash
                for v in session.scalars(
                    select(StudyVersion).where(StudyVersion.study_id == study.id).order_by(StudyVersion.version)
                )
            },
            "licence": study.licence,
            "created_at": datetime.now(UTC).isoformat(),
            "arms": [
                {
                    "name": a.name,
                    "env": a.env,
                    "algo": a.algo,
                    "segment_length": a.options.get("segment_length"),
                    "feedback_budget": a.options.get("feedback_budget"),
                    "queries_per_session": a.options.get("queries_per_session"),
                    "feedback_every": a.options.get("feedback_every"),
                    "steps": a.options.get("steps"),
                }
                for a in infos
            ],
            "counts": {
                "pairs": counts.pairs,
                "pairs_with_segments": counts.pairs_with_segments,
                "segments_not_uploaded": counts.segments_not_uploaded,
                "segments_mismatched": counts.segments_mismatched,
                "unreadable_segments": counts.unreadable_segments,
                "segments": len(released.segments),
                "participants": len(people),
                "controls": counts.controls,
                "clips": counts.clips,
            },
            "participant_hash": "p- + the first 16 hex digits of HMAC-SHA256(study salt, participant id); the salt "
            "stays in the study's database",
            "privileged_columns": PRIVILEGED,
            "label_convention": "y = probability that segment 1 is preferred: 0 segment 0, 1 segment 1, 0.5 equal, "
            "null can't tell; choice_shown as pressed, choice in segment terms (left = segment 0)",
            "with_clips": with_clips,
            "minari": datasets,
        }
        (tmp / "README.md").write_text(card.render(study=study, meta=meta, arms=infos, people=people, counts=counts))
        meta["files"] = {
            str(p.relative_to(tmp)): {"bytes": p.stat().st_size, "sha256": sha256_file(p)} for p in files(tmp)
        }
        (tmp / "release.json").write_text(json.dumps(meta, indent=2) + "\n")
        os.chmod(tmp, 0o755)
        fsync_tree(tmp)  # the files are on disk before the rename makes them the release
        check_out(out, force, guard)  # again: something may have appeared meanwhile
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            out.rename(old)
            try:
                tmp.rename(out)
            except BaseException:
                old.rename(out)  # the old release stays as it was
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
        fsync_dir(out.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if made_parent:
            with contextlib.suppress(OSError):
                out.parent.rmdir()  # only if still empty
        raise
    finally:
        session.rollback()  # the read-only snapshot ends (it wrote nothing)
    progress(f"wrote {out}")
    return ReleaseResult(out=out, counts=counts, minari=[d["dataset_id"] for d in datasets])
