"""How a worker names the end of a run (what the server stores as the run's phase and the participant's
finish_reason, and what a study's counts are read with)."""

from __future__ import annotations

from trainer.config import TrainConfig
from trainer.study.worker import end_reason


def test_end_reason_tells_budget_from_steps() -> None:
    pebble = TrainConfig(algo="pebble", env="metaworld/window-open", feedback_budget=40)
    assert end_reason(True, pebble, 12) == "participant ended"  # even with budget left, or spent
    assert end_reason(True, pebble, 40) == "participant ended"
    assert end_reason(False, pebble, 40) == "budget"  # spent exactly
    assert end_reason(False, pebble, 39) == "steps"  # the step limit came first: the count is a lower bound
    assert end_reason(False, pebble, 0) == "steps"
    sac = TrainConfig(algo="sac", env="metaworld/window-open", feedback_budget=0)
    assert end_reason(False, sac, 0) == "steps"  # SAC asks nobody: its runs end by steps
