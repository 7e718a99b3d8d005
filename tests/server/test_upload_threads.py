"""Workers' uploads of segment arrays (the batch of pairs, one pair's segments) run one at a time
(server/core/routing.py ``UPLOAD_THREADS``), and the workers' other requests are answered beside them. Both
databases (the ``client`` fixture)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

from fastapi.testclient import TestClient

from server.queries import uploads
from tests.server.test_pairs_batch import item, setup_run
from tests.server.test_release import arrays, npz, seg_url


def test_uploads_of_segment_arrays_run_one_at_a_time_beside_the_workers_other_requests(
    client: TestClient, app, monkeypatch
):
    base, h, shas = setup_run(client, size=6)
    guard = threading.Lock()
    inside, most = [0], [0]
    first_in = threading.Event()
    look_answered = threading.Event()
    released_by_look: list[bool] = []

    def tracked(fn):
        def run(**kw):
            with guard:
                inside[0] += 1
                most[0] = max(most[0], inside[0])
                first = not first_in.is_set()
                first_in.set()
            try:
                if first:  # held until a worker's other request has been answered meanwhile
                    released_by_look.append(look_answered.wait(10))  # False: it waited out its 10 s instead
                else:
                    time.sleep(0.05)  # long enough for any other upload let in beside it to overlap
                return fn(**kw)
            finally:
                with guard:
                    inside[0] -= 1

        return run

    monkeypatch.setattr(uploads, "add_pairs", tracked(uploads.add_pairs))
    monkeypatch.setattr(uploads, "store_segments", tracked(uploads.store_segments))

    def batch(pos: int) -> int:
        body = {"pairs": [item(pos, shas, npz(arrays(pos)))]}
        return client.post(f"{base}/sessions/0/pairs/batch", json=body, headers=h).status_code

    def segments(pos: int) -> int:
        url = f"{seg_url(base, 0, pos)}?segment0=e{pos}:t0&segment1=e{pos}:t5"
        return client.put(url, content=npz(arrays(pos)), headers=h).status_code

    with ThreadPoolExecutor(6) as pool:
        answers = [pool.submit(batch, 0)]
        assert first_in.wait(10)
        answers += [pool.submit(batch, p) for p in (1, 2)] + [pool.submit(segments, p) for p in (3, 4, 5)]
        time.sleep(0.2)  # the others reach the server and queue
        look = client.get(f"{base}/sessions/0/labels", headers=h)  # a worker's look at its labels: not queued
        with guard:
            still_inside = inside[0]
        look_answered.set()
        codes = [a.result(timeout=30) for a in answers]
    assert look.status_code == 200, look.text
    assert still_inside == 1  # answered while the first upload was still running
    assert released_by_look == [True]  # the first upload was held by the look, not by a timeout
    assert codes == [200, 200, 200, 201, 201, 201]
    assert most[0] == 1
