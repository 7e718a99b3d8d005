"""Import every model so Base.metadata knows every table (Alembic and tests use this)."""

from server.core.db import Base
from server.labels.models import Label
from server.participants.models import Participant
from server.queries.models import BehaviourClip, Clip, FeedbackSession, PairSegments, QueryPair
from server.runs.models import Run, RunMetric
from server.studies.models import ControlPair, Study, StudyVersion

__all__ = [
    "Base",
    "BehaviourClip",
    "Clip",
    "ControlPair",
    "FeedbackSession",
    "Label",
    "PairSegments",
    "Participant",
    "QueryPair",
    "Run",
    "RunMetric",
    "Study",
    "StudyVersion",
]
