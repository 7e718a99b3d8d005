"""Left/right placement of a pair's two clips (study setting ``randomise_placement``).

Whether segment 1 is shown on the left is drawn once per pair, when its worker uploads it, by
``random.Random(f"{assignment_seed}:{participant}:{run sequence}:{session}:{position}")`` (seeded per participant, the
same for an upload repeated by a resumed worker) and recorded on the pair (``query_pairs.swapped``). The participant's
choice is stored as pressed (what was shown); the label a worker reads (``y``, the probability that segment 1 is
preferred) is what was meant: on a swapped pair, left means segment 1.
"""

from __future__ import annotations

import random

from sqlalchemy.orm import Session

from server.labels.models import CHOICES
from server.runs.models import Run, RunColumns
from server.studies.models import Study


def is_swapped(*, session: Session, run: Run, session_index: int, position: int) -> bool:
    return swapped(session.get(Study, run.study_id), run=run, session_index=session_index, position=position)


def swapped(study: Study | None, *, run: Run | RunColumns, session_index: int, position: int) -> bool:
    """:func:`is_swapped` with the run's study at hand (a batch of pairs draws for each of its pairs)."""
    if study is None or not study.randomise_placement:
        return False
    key = f"{study.assignment_seed}:{run.participant_id}:{run.sequence}:{session_index}:{position}"
    return random.Random(key).random() < 0.5


def meant(choice: str, swapped: bool) -> str:
    """The choice in segment terms (left = segment 0) of ``choice`` as pressed on a pair shown ``swapped``."""
    if not swapped:
        return choice
    return {"left": "right", "right": "left"}.get(choice, choice)


def meant_y(choice: str, swapped: bool) -> float | None:
    return CHOICES[meant(choice, swapped)]
