"""Batch upload of pairs (POST /api/trainer/runs/{run}/sessions/{index}/pairs/batch): a chunk of pairs with their
segment arrays in one request, one token check and one write transaction; all or nothing, idempotent, the same
checks and messages as the one-pair endpoints; and the worker's client that uses it (falling back to the one-pair
endpoints on an older server). Both databases (the ``client`` fixture)."""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import pytest
from fastapi.responses import JSONResponse
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.core.all_models import PairSegments, QueryPair
from server.core.middleware import MAX_SEGMENT_BYTES
from tests.server.conftest import ADMIN, study_body, upload_clips
from tests.server.test_release import PIDS, arrays, claim, enter, npz

SIZE = 4
MAX_SEGMENTS_B64 = 5_333_336
"""The longest base64 text that can decode to MAX_SEGMENT_BYTES = 4,000,000 bytes: 4 * ceil(4,000,000 / 3)."""


def setup_run(client: TestClient, size: int = SIZE) -> tuple[str, dict[str, str], list[str]]:
    """A study with sessions of ``size`` pairs, a participant, their claimed run with session 0 open, two clips."""
    assert client.post("/api/admin/studies", json=study_body(queries_per_session=size, feedback_budget=size),
                       headers=ADMIN).status_code == 201  # fmt: skip
    enter(client, PIDS[0])
    base, h = claim(client)
    r = client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": size}, headers=h)
    assert r.status_code == 201, r.text
    return base, h, upload_clips(client, base, h, (100, 101))


def item(pos: int, shas: list[str], segments: bytes | None = None, seed: int | None = None) -> dict:
    s = pos if seed is None else seed
    return {"position": pos, "segment0": f"e{s}:t0", "segment1": f"e{s}:t5", "clip0": shas[0], "clip1": shas[1],
            "true_return0": 1.5, "true_return1": -2.0,
            "segments": None if segments is None else base64.b64encode(segments).decode()}  # fmt: skip


def stored(app) -> tuple[list[tuple], list[tuple]]:
    """Every stored pair (position, segments, clips, true returns) and every stored segment archive."""
    with app.state.sessionmaker() as s:
        pairs = s.execute(
            select(QueryPair.position, QueryPair.segment0, QueryPair.segment1, QueryPair.clip0, QueryPair.clip1,
                   QueryPair.true_return0, QueryPair.true_return1).order_by(QueryPair.position)
        ).all()  # fmt: skip
        segs = s.execute(
            select(PairSegments.position, PairSegments.segment0, PairSegments.segment1, PairSegments.data)
            .order_by(PairSegments.position)
        ).all()  # fmt: skip
    return [tuple(p) for p in pairs], [tuple(x) for x in segs]


def test_a_batch_stores_its_pairs_and_segments_once_and_a_repeat_stores_nothing(client, app):
    base, h, shas = setup_run(client)
    archives = [npz(arrays(k)) for k in range(3)]
    batch = {"pairs": [item(0, shas, archives[0]), item(1, shas, archives[1]), item(2, shas, None)]}
    r = client.post(f"{base}/sessions/0/pairs/batch", json=batch, headers=h)
    assert r.status_code == 200 and r.json() == {"created": [0, 1, 2]}, r.text
    pairs, segs = stored(app)
    assert pairs == [(k, f"e{k}:t0", f"e{k}:t5", shas[0], shas[1], 1.5, -2.0) for k in range(3)]
    assert segs == [(0, "e0:t0", "e0:t5", archives[0]), (1, "e1:t0", "e1:t5", archives[1])]  # as sent, byte for byte
    # a retry of the same chunk (its answer was lost): nothing new
    r = client.post(f"{base}/sessions/0/pairs/batch", json=batch, headers=h)
    assert r.status_code == 200 and r.json() == {"created": []}, r.text
    assert stored(app) == (pairs, segs)
    # a chunk that overlaps the stored ones and adds one: only the new one is created
    r = client.post(f"{base}/sessions/0/pairs/batch", json={"pairs": [item(2, shas), item(3, shas)]}, headers=h)
    assert r.status_code == 200 and r.json() == {"created": [3]}, r.text
    assert len(stored(app)[0]) == 4
    # the participant labels them as any uploaded pairs
    q = client.get("/api/me/next").json()
    assert q["state"] == "query" and q["query"]["position"] == 0 and q["next_query"]["position"] == 1
    # the one-pair endpoints agree that the places are taken by these pairs
    one = {k: v for k, v in item(1, shas).items() if k != "segments"}
    assert client.post(f"{base}/sessions/0/pairs", json=one, headers=h).status_code == 204


@pytest.mark.parametrize(
    ("change", "status", "detail"),
    [
        (lambda b, shas: b["pairs"][2].update(clip1="f" * 64), 422, f"pair at position 2: clip {'f' * 64} was not"),
        (lambda b, shas: b["pairs"][1].update(position=SIZE), 422, f"position {SIZE} outside session of {SIZE}"),
        (lambda b, shas: b["pairs"][2].update(position=0), 422, "the batch names a position more than once"),
        (lambda b, shas: b["pairs"][1].update(segments="not base64!"), 422,
         "pair at position 1: segments are not base64 (of the .npz archive)"),
        (lambda b, shas: b["pairs"][1].update(segments=base64.b64encode(npz(arrays(1, length=7))).decode()), 422,
         "pair at position 1: segments: "),
        (lambda b, shas: b["pairs"][1].update(segments=base64.b64encode(bytes(MAX_SEGMENT_BYTES + 1)).decode()), 413,
         f"pair at position 1: segment arrays larger than {MAX_SEGMENT_BYTES} bytes (compressed)"),
        (lambda b, shas: b["pairs"][0].update(position=-1), 422, None),  # the schema's own 422
        (lambda b, shas: b["pairs"][0].update(extra=1), 422, None),
        (lambda b, shas: b["pairs"][1].update(segment0=""), 422, (1, "segment0")),  # as PUT .../segments does
        (lambda b, shas: b["pairs"][2].update(segment1="e2\x00t5"), 422, (2, "segment1")),  # no NUL (PostgreSQL)
        (lambda b, shas: b["pairs"][1].update(segments="A" * (MAX_SEGMENTS_B64 + 4)), 422, (1, "segments")),
    ],
    ids=["missing clip", "outside the session", "position twice", "not base64", "wrong segment length",
         "segments too large", "negative position", "unknown field", "empty segment id", "NUL in a segment id",
         "segments text too long"],
)  # fmt: skip
def test_a_bad_pair_refuses_the_whole_batch_and_writes_nothing(client, app, change, status, detail):
    base, h, shas = setup_run(client)
    batch = {"pairs": [item(k, shas, npz(arrays(k))) for k in range(3)]}
    change(batch, shas)
    r = client.post(f"{base}/sessions/0/pairs/batch", json=batch, headers=h)
    assert r.status_code == status, r.text
    if isinstance(detail, tuple):  # the schema's 422, naming the pair and its field
        assert [e["loc"] for e in r.json()["detail"]] == [["body", "pairs", *detail]], r.text
    elif detail is not None:
        assert r.json()["detail"].startswith(detail), r.text
    assert stored(app) == ([], [])


def test_a_batch_that_conflicts_with_a_stored_pair_is_a_409_and_writes_nothing(client, app):
    base, h, shas = setup_run(client)
    r = client.post(f"{base}/sessions/0/pairs/batch", json={"pairs": [item(1, shas, npz(arrays(1)))]}, headers=h)
    assert r.status_code == 200, r.text
    before = stored(app)
    other = item(1, shas, npz(arrays(9)), seed=9)  # another pair at the stored place
    r = client.post(f"{base}/sessions/0/pairs/batch", json={"pairs": [item(0, shas, npz(arrays(0))), other]},
                    headers=h)  # fmt: skip
    assert r.status_code == 409, r.text
    run_id = base.rsplit("/", 1)[1]
    assert r.json()["detail"] == (
        f"session 0 of run {run_id} holds a pair of segments e1:t0, e1:t5 at position 1, not e9:t0, e9:t5"
    )
    assert stored(app) == before  # pair 0 of the refused chunk was not stored either


def test_another_runs_token_and_no_token_are_refused_and_write_nothing(client, app):
    _, h, shas = setup_run(client)
    enter(client, PIDS[1])
    base_b, h_b = claim(client)
    assert client.post(f"{base_b}/sessions", json={"index": 0, "step": 1, "size": SIZE}, headers=h_b).status_code == 201
    batch = {"pairs": [item(0, shas, npz(arrays(0)))]}
    r = client.post(f"{base_b}/sessions/0/pairs/batch", json=batch, headers=h)  # run A's token on run B
    assert r.status_code == 403, r.text
    r = client.post(f"{base_b}/sessions/0/pairs/batch", json=batch)
    assert r.status_code == 401, r.text
    assert stored(app) == ([], [])


def test_a_batch_over_the_body_limit_is_a_413(client, app):
    from server.core.middleware import MAX_BATCH_BYTES

    base, h, _ = setup_run(client)
    r = client.post(f"{base}/sessions/0/pairs/batch", content=b"{" + b" " * MAX_BATCH_BYTES + b"}",
                    headers={**h, "content-type": "application/json"})  # fmt: skip
    assert r.status_code == 413 and r.json()["detail"] == f"batch of pairs larger than {MAX_BATCH_BYTES} bytes"
    assert stored(app) == ([], [])


def run_client(http: TestClient, base: str, h: dict[str, str]):
    from trainer.study.client import RunClient, TrainerClient

    parent = TrainerClient("http://testserver", "w", retry_s=0.0)
    parent.http.close()
    parent.http = http  # type: ignore[assignment]
    rc = RunClient(parent, int(base.rsplit("/", 1)[1]), "tok")
    rc._base, rc._auth = base, h
    return rc


def test_the_workers_client_uploads_a_chunk_in_batches_within_its_limits(client, app, monkeypatch):
    import trainer.study.client as tc

    size = 7
    base, h, shas = setup_run(client, size=size)
    sent: list[tuple[str, str]] = []
    client.event_hooks["request"].append(lambda req: sent.append((req.method, req.url.path)))
    monkeypatch.setattr(tc, "BATCH_PAIRS", 3)
    rc = run_client(client, base, h)
    archives = [npz(arrays(k)) for k in range(size)]
    pairs = [({k: v for k, v in item(k, shas).items() if k != "segments"}, archives[k]) for k in range(size)]
    rc.add_pairs(0, pairs)
    assert sent == [("POST", f"{base}/sessions/0/pairs/batch")] * 3  # 3 + 3 + 1 pairs
    got_pairs, got_segs = stored(app)
    assert [p[0] for p in got_pairs] == list(range(size))
    assert [s[3] for s in got_segs] == archives
    # a byte budget smaller than two archives: one pair per request
    sent.clear()
    monkeypatch.setattr(tc, "BATCH_BYTES", len(base64.b64encode(archives[0])) + 1)
    rc.add_pairs(0, pairs[:2])  # a repeat: idempotent, nothing new
    assert sent == [("POST", f"{base}/sessions/0/pairs/batch")] * 2
    assert stored(app) == (got_pairs, got_segs)


def test_the_workers_client_falls_back_to_one_pair_requests_on_an_older_server(app, caplog):
    """An older server (this app, but the batch route answered as a server without it answers: FastAPI's plain 404):
    a warning once, then the pairs go up with the one-pair endpoints, segments first, and are stored the same."""

    async def older(scope, receive, send):
        if scope["type"] == "http" and scope["path"].endswith("/pairs/batch"):
            await JSONResponse({"detail": "Not Found"}, status_code=404)(scope, receive, send)
            return
        await app(scope, receive, send)

    with TestClient(older) as client:
        base, h, shas = setup_run(client)
        sent: list[tuple[str, str]] = []
        client.event_hooks["request"].append(lambda req: sent.append((req.method, req.url.path)))
        rc = run_client(client, base, h)
        archives = [npz(arrays(k)) for k in range(2)]
        pairs = [({k: v for k, v in item(k, shas).items() if k != "segments"}, archives[k]) for k in range(2)]
        with caplog.at_level("WARNING", logger="trainer.study.client"):
            rc.add_pairs(0, pairs)
            rc.add_pairs(0, pairs)  # the client remembers: no second try of the batch route
        assert [r.getMessage() for r in caplog.records].count(
            "the server takes no batches of pairs (an older server): pairs go up one by one"
        ) == 1
        pair_url, seg_url = f"{base}/sessions/0/pairs", f"{base}/sessions/0/pairs/{{}}/segments"
        one_by_one = [step for k in range(2) for step in (("PUT", seg_url.format(k)), ("POST", pair_url))]
        assert sent == [("POST", f"{base}/sessions/0/pairs/batch"), *one_by_one, *one_by_one]
        got_pairs, got_segs = stored(app)
        assert [p[0] for p in got_pairs] == [0, 1] and [s[3] for s in got_segs] == archives


def test_the_workers_client_falls_back_on_an_older_server_that_refuses_a_large_body(app, caplog, monkeypatch):
    """An older server's body limit knows no batch path: any body over 1,000,000 bytes there is its 413 "request body
    larger than 1000000 bytes", checked before routing; a smaller one its plain 404. The client's chunks stay under
    1 MB (each gets the 404: fallback); and a chunk over 1 MB (here: a raised byte budget) takes that exact 413 as
    "no batch endpoint" too. Either way every pair and archive is stored once, one by one."""
    import trainer.study.client as tc

    older_413 = {"detail": "request body larger than 1000000 bytes"}

    async def older(scope, receive, send):
        if scope["type"] == "http" and scope["path"].endswith("/pairs/batch"):
            length = int(dict(scope["headers"]).get(b"content-length", b"0"))
            answer = JSONResponse(older_413, 413) if length > 1_000_000 else JSONResponse({"detail": "Not Found"}, 404)
            await answer(scope, receive, send)
            return
        await app(scope, receive, send)

    size = 30
    archives = [npz(arrays(k, obs=400)) for k in range(size)]  # ~40 KB of base64 each: 1.2 MB in all
    assert sum(len(base64.b64encode(a)) for a in archives) > 1_000_000
    with TestClient(older) as client:
        base, h, shas = setup_run(client, size=size)
        sent: list[tuple[str, int]] = []
        client.event_hooks["request"].append(lambda req: sent.append((req.url.path, len(req.content))))
        pairs = [({k: v for k, v in item(k, shas).items() if k != "segments"}, archives[k]) for k in range(size)]
        with caplog.at_level("WARNING", logger="trainer.study.client"):
            run_client(client, base, h).add_pairs(0, pairs[:15])  # the client's own budget: under 1 MB, a 404
            monkeypatch.setattr(tc, "BATCH_BYTES", 8_000_000)
            run_client(client, base, h).add_pairs(0, pairs)  # a new client, one chunk of 1.2 MB: the 413
        batches = [n for path, n in sent if path.endswith("/pairs/batch")]
        assert len(batches) == 2 and batches[0] <= 1_000_000 < batches[1], batches
        assert [r.getMessage() for r in caplog.records].count(
            "the server takes no batches of pairs (an older server): pairs go up one by one"
        ) == 2
        got_pairs, got_segs = stored(app)
        assert [p[0] for p in got_pairs] == list(range(size)) and [s[3] for s in got_segs] == archives


def test_the_workers_client_keeps_each_request_under_its_byte_budget(client, app):
    """With the default budget, a session of 1.2 MB of archives goes up in batches whose bodies are each at most
    :data:`BATCH_BYTES` (the size counted is the body sent), all stored."""
    from trainer.study.client import BATCH_BYTES

    size = 30
    base, h, shas = setup_run(client, size=size)
    archives = [npz(arrays(k, obs=400)) for k in range(size)]
    sent: list[int] = []
    client.event_hooks["request"].append(lambda req: sent.append(len(req.content)))
    pairs = [({k: v for k, v in item(k, shas).items() if k != "segments"}, archives[k]) for k in range(size)]
    run_client(client, base, h).add_pairs(0, pairs)
    assert len(sent) >= 2 and max(sent) <= BATCH_BYTES and sum(sent) > 1_000_000, sent
    got_pairs, got_segs = stored(app)
    assert [p[0] for p in got_pairs] == list(range(size)) and [s[3] for s in got_segs] == archives


def query_session(m: int, behaviour: int = 2):
    """A worker's session of ``m`` pairs of 10-step segments (what RemoteTeacher.submit uploads)."""
    from trainer.buffer import Segments
    from trainer.queries import QueryPairs, QuerySession

    rng = np.random.default_rng(0)

    def segs(offset: int) -> Segments:
        obs, act = rng.normal(size=(m, 10, 39)), rng.uniform(-1, 1, (m, 10, 4))
        reward = rng.uniform(0, 1, (m, 10))
        f32 = np.float32
        return Segments(obs.astype(f32), act.astype(f32), reward.astype(f32), np.arange(m) + offset, np.zeros(m, int))

    z = np.zeros
    return QuerySession(0, 1, "uniform", QueryPairs(segs(0), segs(100)), z((m, 2, 3)), z((m, 2, 10, 5)),
                        z((behaviour, 3)), z((behaviour, 10, 5)), np.ones(behaviour, np.float32))  # fmt: skip


class _Recorder:
    """A RunClient that records the worker's calls (and says the session is new)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def create_session(self, index, step, size, render=None, margin=None):
        return {"pairs": 0}

    def put_clip(self, path, sha):
        self.calls.append(("clip", Path(path).name))

    def add_behaviour(self, index, clips, success):
        self.calls.append(("behaviour",))

    def add_pairs(self, index, pairs):
        self.calls.append(("pairs", [p["position"] for p, _ in pairs], [body is not None for _, body in pairs]))

    def add_pair(self, *a, **k):  # the one-pair calls: the worker must not use them any more
        raise AssertionError("add_pair called")

    put_segments = add_pair


class _Rendered:
    """A render pool whose renders are all done when the worker looks (a fast renderer, or a resumed worker)."""

    settings = None

    def __init__(self, out: Path) -> None:
        self.out = out

    def render_session(self, reqs, out_dir):
        from concurrent.futures import Future
        from types import SimpleNamespace

        futures = []
        for k, _ in enumerate(reqs):
            f: Future = Future()
            f.set_result(SimpleNamespace(clip0=self.out / f"{k}a", clip1=self.out / f"{k}b", sha256_0="a" * 64,
                                         sha256_1="b" * 64))  # fmt: skip
            futures.append(f)
        return futures


def test_the_worker_uploads_what_is_rendered_in_batches_with_its_segments(tmp_path):
    """RemoteTeacher.submit: with every render done when it looks, the first pair goes up alone and at once, then the
    pairs before the behaviour clips in one batch, each with its segment arrays; the behaviour clips just before the
    last pair; the oracle-only path the same."""
    from trainer.study.worker import RemoteTeacher

    m = 5
    rec = _Recorder()
    teacher = RemoteTeacher(rec, _Rendered(tmp_path), tmp_path, 10.0, "metaworld/window-open")  # type: ignore[arg-type]
    teacher.render_settings = lambda: None  # type: ignore[method-assign]
    session = query_session(m)
    teacher.submit(session)
    batches = [c for c in rec.calls if c[0] != "clip"]
    assert batches == [("pairs", [0], [True]), ("pairs", [1, 2, 3], [True] * 3), ("behaviour",),
                       ("pairs", [4], [True])]  # fmt: skip
    assert session.first_pair_up.is_set()

    rec = _Recorder()
    oracle = RemoteTeacher(rec, None, tmp_path, 10.0, "metaworld/window-open")  # type: ignore[arg-type]
    oracle.placeholder_clip = lambda: "c" * 64  # type: ignore[method-assign]
    oracle.submit(query_session(m))
    assert rec.calls == [("pairs", [0], [True]), ("pairs", [1, 2, 3], [True] * 3), ("behaviour",),
                         ("pairs", [4], [True])]  # fmt: skip


def test_the_first_pair_goes_up_with_its_clips_before_any_other_pairs_clips(tmp_path):
    """The participant waits for the session's first pair: with pair 1 (and the rest) already rendered when pair 0 is
    handled, pair 0's two clips and then pair 0 itself go up before any clip of pair 1 (render request 1: 1a, 1b)."""
    from trainer.study.worker import RemoteTeacher

    rec = _Recorder()
    teacher = RemoteTeacher(rec, _Rendered(tmp_path), tmp_path, 10.0, "metaworld/window-open")  # type: ignore[arg-type]
    teacher.render_settings = lambda: None  # type: ignore[method-assign]
    teacher.submit(query_session(4))
    assert rec.calls[:4] == [("clip", "0a"), ("clip", "0b"), ("pairs", [0], [True]), ("clip", "1a")]


def test_a_batch_draws_each_pairs_placement_as_the_one_pair_upload_does(client, app):
    """Randomised placement: a batch's pairs are swapped exactly as :func:`placement.is_swapped` draws for their
    places (the one-pair upload's rule), not all alike."""
    from server.core.all_models import Run
    from server.studies import placement

    assert client.post("/api/admin/studies", json=study_body(queries_per_session=8, feedback_budget=8,
                       randomise_placement=True), headers=ADMIN).status_code == 201  # fmt: skip
    enter(client, PIDS[0])
    base, h = claim(client)
    assert client.post(f"{base}/sessions", json={"index": 0, "step": 1, "size": 8}, headers=h).status_code == 201
    shas = upload_clips(client, base, h, (200, 201))
    r = client.post(f"{base}/sessions/0/pairs/batch", json={"pairs": [item(k, shas) for k in range(8)]}, headers=h)
    assert r.status_code == 200, r.text
    with app.state.sessionmaker() as s:
        run = s.get(Run, int(base.rsplit("/", 1)[1]))
        got = list(s.scalars(select(QueryPair.swapped).order_by(QueryPair.position)))
        want = [placement.is_swapped(session=s, run=run, session_index=0, position=k) for k in range(8)]
    assert got == want and len(set(want)) == 2  # both placements occur among the 8 (seeded: fixed)


def test_a_render_error_is_reported_even_when_the_upload_after_it_fails(tmp_path, caplog):
    """A render fails while rendered pairs wait: they are sent first; if that upload fails too (server down), the
    render error is what the worker raises, and the failed upload is logged (not the other way round)."""
    from trainer.study.client import ApiError
    from trainer.study.worker import RemoteTeacher

    class Failing(_Rendered):
        def render_session(self, reqs, out_dir):
            futures = super().render_session(reqs, out_dir)
            futures[2] = type(futures[2])()
            futures[2].set_exception(RuntimeError("render 2 failed"))
            return futures

    class Down(_Recorder):
        def add_pairs(self, index, pairs):
            super().add_pairs(index, pairs)
            if len([c for c in self.calls if c[0] == "pairs"]) > 1:
                raise ApiError(409, "the run has ended")

    rec = Down()
    teacher = RemoteTeacher(rec, Failing(tmp_path), tmp_path, 10.0, "metaworld/window-open")  # type: ignore[arg-type]
    teacher.render_settings = lambda: None  # type: ignore[method-assign]
    with caplog.at_level("ERROR", logger="prefstudy.worker"), pytest.raises(RuntimeError, match="render 2 failed"):
        teacher.submit(query_session(4))
    assert [c for c in rec.calls if c[0] == "pairs"] == [("pairs", [0], [True]), ("pairs", [1], [True])]
    assert [r.getMessage() for r in caplog.records] == ["session 0: the rendered pairs could not be uploaded"]
