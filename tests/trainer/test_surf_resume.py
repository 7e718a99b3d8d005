"""SURF's unlabelled pool, kept across feedback sessions, is checkpointed with the run: a stopped and resumed SURF
run goes on with the same pool and makes the same reward updates as an uninterrupted one; a checkpoint from before
the pool was saved still loads (the pool then starts afresh)."""

import csv
import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from trainer.aux_terms import PersistentPairPool, TermState
from trainer.config import TrainConfig
from trainer.pebble import train

from .test_pebble import tiny


def surf_cfg(out: Path, **kw) -> TrainConfig:
    # sessions at 1000, 1500 and 2000 (5 queries each); checkpoints at the episode ends 500, 1000, ..., 2500: the one
    # at 1500 is taken after the first session (whose pool it holds) and before the second
    # surf_tau 0.5: a low threshold, so pseudo-labels are kept and the pool shapes the loss at this scale
    surf = dict(steps=2500, feedback_every=500, feedback_budget=15, surf_reward_update=3, reward_batch=8,
                unlabelled_ratio=4, surf_tau=0.5, seed=5)  # fmt: skip
    return tiny(kw.pop("algo", "surf"), out, **(surf | kw))


@pytest.fixture(scope="module")
def ref(tmp_path_factory) -> Path:
    """The uninterrupted run both resume tests compare with."""
    return train(surf_cfg(tmp_path_factory.mktemp("surf") / "ref"))


def feedback(run: Path) -> list[dict[str, str]]:
    with (run / "feedback.csv").open() as f:
        return list(csv.DictReader(f))


def pool_of(run: Path) -> dict:
    return torch.load(run / "checkpoint.pt", weights_only=False)["term_state"]["surf_pool"]


def stop_after_second_session(run: Path):
    """Stops the run at its next step once the second session (at 1500, after the checkpoint there) is logged."""

    def stop() -> bool:
        path = run / "feedback.csv"
        return path.exists() and len(feedback(run)) >= 2

    return stop


def test_pool_state_dict_round_trip_by_hand():
    pool = PersistentPairPool(capacity=3, length=2)
    pool._x = torch.arange(2 * 3 * 2 * 1, dtype=torch.float32).reshape(2, 3, 2, 1)
    pool.sessions = 2
    state = TermState(surf_pool=pool)
    back = TermState()
    back.load_state_dict(state.state_dict())
    assert back.surf_pool is not None and back.surf_pool is not pool
    assert (back.surf_pool.capacity, back.surf_pool.length, back.surf_pool.sessions) == (3, 2, 2)
    assert torch.equal(back.surf_pool.get(), pool.get())
    empty = TermState(surf_pool=PersistentPairPool(4, 2))
    assert empty.state_dict() == {"surf_pool": {"capacity": 4, "length": 2, "sessions": 0, "x": None}}
    old = TermState(surf_pool=pool)
    old.load_state_dict(None)  # a checkpoint written before the pool was saved
    assert old.surf_pool is None


def test_a_restored_pool_takes_the_resumed_runs_capacity_and_refuses_another_segment_length(tmp_path):
    def restored(capacity=3, **kw) -> TermState:
        pool = PersistentPairPool(capacity=3, length=10)
        pool._x = torch.arange(2 * 3 * 10, dtype=torch.float32).reshape(2, 3, 10, 1)
        state = TermState()
        state.load_state_dict(TermState(surf_pool=pool).state_dict())
        state.fit_config(surf_cfg(tmp_path, surf_pool_size=capacity, **kw))
        return state

    x = torch.arange(2 * 3 * 10, dtype=torch.float32).reshape(2, 3, 10, 1)
    bigger = restored(capacity=5).surf_pool
    assert bigger is not None and bigger.capacity == 5 and torch.equal(bigger.get(), x)
    smaller = restored(capacity=2).surf_pool  # the oldest pair goes, as when the pool is full
    assert smaller is not None and smaller.capacity == 2 and torch.equal(smaller.get(), x[:, 1:])
    with pytest.raises(ValueError, match=r"holds 10-step segments, but --segment-length 10 with --surf-crop True"):
        restored(surf_crop=True)  # the crop stores 2 x SURF_CROP more steps per segment
    with pytest.raises(ValueError, match="--segment-length 12"):
        restored(segment_length=12)
    other = restored(algo="pebble")  # a pool a run of another algorithm does not use is left as it was
    assert other.surf_pool is not None and other.surf_pool.capacity == 3


def test_resumed_surf_run_keeps_its_pool_and_makes_the_same_reward_updates(tmp_path, ref):
    out = tmp_path / "stopped"
    train(surf_cfg(out), stop=stop_after_second_session(out))
    kept = torch.load(out / "checkpoint.pt", weights_only=False)
    assert kept["state"]["step"] == 1500 and kept["state"]["rounds"] == 1  # stopped after the checkpoint at 1500
    pool = kept["term_state"]["surf_pool"]
    assert pool["sessions"] == 1 and pool["x"].shape[:2] == (2, 4 * 5)  # the first session's 4 x 5 pairs
    # a resume whose pool segments would be stored at another length (here: the crop's margin) is refused, naming
    # the options, before any file changes
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(ValueError, match=r"SURF pool holds 10-step segments, but --segment-length 10 with --surf-crop"):
        train(replace(surf_cfg(out, surf_crop=True), resume=True))
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
    train(replace(surf_cfg(out), resume=True))
    # the same three reward updates (accuracy, cross-entropy, SURF's loss and gradient norms) and evaluations
    assert feedback(out) == feedback(ref) and len(feedback(ref)) == 3
    assert (out / "metrics.csv").read_text() == (ref / "metrics.csv").read_text()
    a, b = pool_of(out), pool_of(ref)
    assert a["sessions"] == b["sessions"] == 3 and torch.equal(a["x"], b["x"])
    assert a["x"].shape[1] == 3 * 4 * 5
    assert any(json.loads(r["aux_losses"])["surf"] > 0 for r in feedback(ref))  # the pool enters the loss


def test_a_checkpoint_without_the_pool_resumes_with_a_fresh_pool(tmp_path, ref):
    out = tmp_path / "old"
    train(surf_cfg(out), stop=stop_after_second_session(out))
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    del ckpt["term_state"]  # as a checkpoint written before the pool was saved
    torch.save(ckpt, out / "checkpoint.pt")
    train(replace(surf_cfg(out), resume=True))
    # it loads and finishes; the first session (before the checkpoint) is the same, the later ones learn from a
    # pool that lost the first session's pairs, so SURF's loss there differs
    got, want = feedback(out), feedback(ref)
    assert len(got) == 3 and got[0] == want[0]
    assert [r["feedback_used"] for r in got] == [r["feedback_used"] for r in want]
    assert got[1]["aux_losses"] != want[1]["aux_losses"]
    pool = pool_of(out)
    assert pool["sessions"] == 2 and pool["x"].shape[1] == 2 * 4 * 5
