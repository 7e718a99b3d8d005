"""Rows the hot path reads on every request but that (almost) never change, kept per server process: a study's row
(its answers, its completion link, its design). A cached row is detached from any session and shared by threads:
read it, never change it. A study updated through the ORM in this process is forgotten at once (a mapper event);
one edited by another process is seen after at most ``ttl_s`` seconds."""

from __future__ import annotations

import threading
import time
import weakref

from sqlalchemy import Engine, event
from sqlalchemy.orm import Session

from server.studies.models import Study


class StudyCache:
    """Studies by id, per database (engine): two apps of one process (tests) never share rows."""

    def __init__(self, ttl_s: float = 5.0) -> None:
        self.ttl_s = ttl_s
        self._rows: weakref.WeakKeyDictionary[Engine, dict[int, tuple[float, Study]]] = weakref.WeakKeyDictionary()
        self._lock = threading.Lock()

    def get(self, session: Session, study_id: int) -> Study:
        """The study (LookupError if there is none: a participant's study is never deleted, by foreign key)."""
        engine = session.get_bind()
        assert isinstance(engine, Engine)
        hit = self.cached(engine, study_id)
        if hit is not None:
            return hit
        now = time.monotonic()
        study = session.get(Study, study_id)
        if study is None:
            raise LookupError(f"no study {study_id}")
        session.expunge(study)
        with self._lock:
            self._rows.setdefault(engine, {})[study_id] = (now, study)
        return study

    def cached(self, engine: Engine, study_id: int) -> Study | None:
        """The study if this process holds it, still fresh; None otherwise (:meth:`get` reads it)."""
        with self._lock:
            hit = self._rows.get(engine, {}).get(study_id)
        return hit[1] if hit is not None and time.monotonic() - hit[0] < self.ttl_s else None

    def forget(self, study_id: int) -> None:
        """Drop a study in every database: the next request reads it again."""
        with self._lock:
            for rows in self._rows.values():
                rows.pop(study_id, None)


studies = StudyCache()
"""The process's study cache."""


@event.listens_for(Study, "after_update")
@event.listens_for(Study, "after_delete")
def _forget_changed(_mapper: object, _conn: object, target: Study) -> None:
    studies.forget(target.id)
