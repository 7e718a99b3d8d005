"""How a worker names the end of a run (what the server stores as the run's phase and the participant's
finish_reason, and what a study's counts are read with), and how it avoids training a run it no longer holds."""

from __future__ import annotations

import http.server
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from trainer.buffer import Segments
from trainer.config import TrainConfig
from trainer.queries import QueryPairs, QuerySession
from trainer.study.client import TrainerClient
from trainer.study.worker import ClaimTag, Heartbeat, RemoteTeacher, RunDirLock, WrongPairs, end_reason


def test_end_reason_tells_budget_from_steps() -> None:
    pebble = TrainConfig(algo="pebble", env="metaworld/window-open", feedback_budget=40)
    assert end_reason(True, pebble, 12) == "participant ended"  # even with budget left, or spent
    assert end_reason(True, pebble, 40) == "participant ended"
    assert end_reason(False, pebble, 40) == "budget"  # spent exactly
    assert end_reason(False, pebble, 39) == "steps"  # the step limit came first: the count is a lower bound
    assert end_reason(False, pebble, 0) == "steps"
    sac = TrainConfig(algo="sac", env="metaworld/window-open", feedback_budget=0)
    assert end_reason(False, sac, 0) == "steps"  # SAC asks nobody: its runs end by steps


# ---- reliability: the heartbeat, the run-directory lock, labels checked against the pairs asked


class _Heartbeats(http.server.BaseHTTPRequestHandler):
    def do_POST(self):
        self.rfile.read(int(self.headers.get("content-length", 0)))
        body = b'{"stop": false}'
        self.send_response(200)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


def test_heartbeat_stops_training_when_the_server_is_away_for_a_lease():
    """The server answers, then goes away for longer than the client's retry window (shortened here): no error
    escapes the heartbeat thread, and once no beat has succeeded for a whole lease the run is given up (stop, lost,
    and the teacher's wait cancelled) before another worker could take it over."""
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Heartbeats)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    client = TrainerClient(f"http://127.0.0.1:{srv.server_address[1]}", "t", retry_s=0.2, timeout_s=1.0)
    hb = Heartbeat(client.run(1, "token"), lease_s=1.2)
    cancelled = threading.Event()
    hb.on_lost.append(cancelled.set)
    hb.beat()
    assert not hb.stop.is_set()
    hb.start()
    srv.shutdown()
    srv.server_close()  # the server is gone: every beat now fails with a transport error after the retry window
    assert hb.lost.wait(10.0), "the heartbeat never gave the run up"
    assert hb.stop.is_set() and cancelled.is_set()
    assert hb.is_alive()  # the thread survived the errors (it ends when the worker closes it)
    hb.close()
    client.close()


def test_run_directory_lock_keeps_a_second_worker_out(tmp_path):
    first, second = RunDirLock(tmp_path / "run-1"), RunDirLock(tmp_path / "run-1")
    assert first.acquire(timeout_s=0.1)
    t0 = time.monotonic()
    assert not second.acquire(timeout_s=0.3)  # held: the second waits, then leaves the run alone
    assert time.monotonic() - t0 >= 0.3
    first.release()
    assert second.acquire(timeout_s=0.1)
    second.release()


class _Labels:
    """A run client whose server holds labels for other segments than the session asked (a re-uploaded session)."""

    run_id = 7

    def __init__(self, segment0: str) -> None:
        self.segment0 = segment0

    def session_labels(self, index: int, wait_s: float) -> dict:
        lab = {"position": 0, "segment0": self.segment0, "segment1": "e2:t5", "y": 1.0}
        return {"complete": True, "participant_finished": False, "labels": [lab]}


def one_pair_session() -> QuerySession:
    def segs(episode: int, start: int) -> Segments:
        z = np.zeros((1, 3, 2), np.float32)
        return Segments(z, z, np.zeros((1, 3), np.float32), np.array([episode]), np.array([start]))

    z = np.zeros((1, 2, 4))
    return QuerySession(0, 1000, "uniform", QueryPairs(segs(1, 0), segs(2, 5)), z, np.zeros((1, 2, 3, 4)), z[0], z, z)


def test_labels_for_other_segments_are_never_trained_on():
    session = one_pair_session()
    assert session.segment_ids() == [("e1:t0", "e2:t5")]
    ok = RemoteTeacher(_Labels("e1:t0"), None, Path("."), 10.0, "metaworld/window-open")  # type: ignore[arg-type]
    assert ok.collect(session).labels.tolist() == [1.0]
    wrong = RemoteTeacher(_Labels("e9:t9"), None, Path("."), 10.0, "metaworld/window-open")  # type: ignore[arg-type]
    with pytest.raises(WrongPairs, match="segments"):
        wrong.collect(session)


def test_claim_tag_tells_a_worker_its_run_directory_was_taken_over(tmp_path):
    first = ClaimTag(tmp_path, {"run_id": 3, "token": "first-token"})
    assert first.still_ours()
    second = ClaimTag(tmp_path, {"run_id": 3, "token": "second-token"})  # the run's next claim
    assert second.still_ours() and not first.still_ours()
    assert "second-token" not in (tmp_path / "claim.json").read_text()  # only a hash of the token is kept
