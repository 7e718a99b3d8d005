"""Load on the study server: N simulated participants on loopback fetching next pairs and posting labels.

Starts `prefstudy serve` (a separate process) on SQLite and, when a PostgreSQL URL is given (or
PREFSTUDY_TEST_POSTGRES is set, as .ci/run sets it), on PostgreSQL too; uploads one session of pairs per
participant through the trainer API, then runs the participants concurrently for a bounded time (it stops by itself).
Prints p50/p99 latency of each request kind, throughput, errors, and lost or duplicated labels (acknowledged labels
checked against the database; all must be 0). Target: label p99 under 25 ms. The peer is the other database.

    python bench/server_load.py [--participants 50] [--seconds 30] [--postgres URL]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import hashlib
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import httpx

from server.cli import wait_healthy

ROOT = Path(__file__).resolve().parents[1]
ADMIN = {"Authorization": "Bearer bench-admin"}
WORKER = {"Authorization": "Bearer bench-worker"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fake_mp4(seed: int) -> tuple[str, bytes]:
    body = b"\x00\x00\x00\x18ftypisom" + hashlib.sha256(str(seed).encode()).digest() * 64
    return hashlib.sha256(body).hexdigest(), body


CLIPS = [fake_mp4(k) for k in range(2)]


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))] * 1000 if xs else float("nan")


class Timings:
    """Latencies (s) per request kind, and when each request started (s since this object was made)."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.lat: dict[str, list[float]] = defaultdict(list)
        self.at: dict[str, list[float]] = defaultdict(list)

    @contextlib.contextmanager
    def time(self, kind: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.lat[kind].append(time.perf_counter() - t)
            self.at[kind].append(t - self.t0)


async def add_pairs(
    http: httpx.AsyncClient, claim: dict, start: int, stop: int, timings: Timings | None = None
) -> None:
    """Upload pairs ``start`` to ``stop`` (positions) of session 0 of a claimed run, in order, as a worker does."""
    h = {"Authorization": f"Bearer {claim['token']}"}
    for pos in range(start, stop):
        body = {
            "position": pos,
            "segment0": f"a{pos}",
            "segment1": f"b{pos}",
            "clip0": CLIPS[0][0],
            "clip1": CLIPS[1][0],
        }
        with timings.time("pair") if timings else contextlib.nullcontext():
            r = await http.post(f"/api/trainer/runs/{claim['run_id']}/sessions/0/pairs", headers=h, json=body)
        r.raise_for_status()


async def setup(base: str, n: int, pairs: int, size: int | None = None) -> list[dict]:
    """A study, n consenting participants p0..p{n-1} and their claimed runs, each with session 0 of ``size``
    (default ``pairs``) pairs of which the first ``pairs`` are uploaded. Returns the claims: claims[i] is p{i}'s run."""
    size = size or pairs
    async with httpx.AsyncClient(base_url=base, timeout=60) as http:
        r = await http.post(
            "/api/admin/studies",
            headers=ADMIN,
            json={
                "slug": "load",
                "title": "load",
                "consent_text": "c",
                "task_text": "t",
                "feedback_budget": size,
                "queries_per_session": size,
                "allowed_answers": ["left", "right"],
                "require_signed_links": False,  # plain ?pid= entries
                "max_pending_runs": 1_000_000,
            },
        )
        r.raise_for_status()
    sem = asyncio.Semaphore(8)
    async with httpx.AsyncClient(base_url=base, timeout=60) as w:
        claims = []
        for i in range(n):  # one at a time, each run claimed right after its consent: claims[i] is p{i}'s run
            async with httpx.AsyncClient(base_url=base, timeout=60) as p:
                (await p.post("/api/studies/load/enter", json={"pid": f"p{i}"})).raise_for_status()
                (await p.post("/api/me/consent", json={"agree": True, "consent_version": "1"})).raise_for_status()
            r = await w.post("/api/trainer/claim", headers=WORKER, json={"worker_id": "bench"})
            r.raise_for_status()
            claims.append(r.json())

        async def upload(c: dict) -> None:
            async with sem:
                h = {"Authorization": f"Bearer {c['token']}"}
                rid = c["run_id"]
                for sha, body in CLIPS:
                    (await w.put(f"/api/trainer/runs/{rid}/clips/{sha}", content=body, headers=h)).raise_for_status()
                r = await w.post(
                    f"/api/trainer/runs/{rid}/sessions", json={"index": 0, "step": 0, "size": size}, headers=h
                )
                r.raise_for_status()
                await add_pairs(w, c, 0, pairs)

        await asyncio.gather(*(upload(c) for c in claims))
    return claims


async def participants(
    base: str, n: int, seconds: float, think_s: float, timings: Timings | None = None, progress: list[int] | None = None
) -> dict:
    """Participants p0..p{n-1} label until ``seconds`` have passed or their pairs run out. ``progress[i]``, when
    given, is kept at the number of pairs p{i} has been through; a participant whose next pair is not uploaded yet
    ("preparing") waits and counts as starved."""
    timings = timings or Timings()
    lat = timings.lat
    errors: list[str] = []
    acked: set[int] = set()
    dup_acks = starved = 0
    ended: list[str] = []
    stop_at = time.monotonic() + seconds

    async def one(i: int) -> None:
        nonlocal dup_acks, starved
        rnd = random.Random(i)
        async with httpx.AsyncClient(base_url=base, timeout=30) as p:
            (await p.post("/api/studies/load/enter", json={"pid": f"p{i}"})).raise_for_status()
            while time.monotonic() < stop_at:
                try:
                    with timings.time("next"):
                        r = await p.get("/api/me/next")
                except httpx.TransportError as e:
                    errors.append(f"next {type(e).__name__}")
                    continue
                if r.status_code != 200:
                    errors.append(f"next {r.status_code}")
                    continue
                nxt = r.json()
                if nxt["state"] == "preparing":  # the next pair is not uploaded yet
                    starved += 1
                    await asyncio.sleep(max(think_s, 0.1))
                    continue
                if nxt["state"] != "query":
                    ended.append(nxt["state"])
                    return  # this participant labelled every pair
                q = nxt["query"]["query_id"]
                try:
                    with timings.time("label"):
                        r = await p.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 500})
                except httpx.TransportError as e:
                    errors.append(f"label {type(e).__name__}")
                    continue
                if progress is not None:
                    progress[i] = nxt["query"]["position"] + 1
                if think_s:
                    await asyncio.sleep(rnd.uniform(0.5, 1.5) * think_s)  # a person watching the next pair
                if r.status_code == 201:
                    acked.add(q)
                elif r.status_code == 200:
                    dup_acks += 1
                else:
                    errors.append(f"label {r.status_code}")

    t0 = time.monotonic()
    await asyncio.gather(*(one(i) for i in range(n)))
    wall = time.monotonic() - t0
    async with httpx.AsyncClient(base_url=base, timeout=60) as a:
        export = (await a.get("/api/admin/export/labels", params={"format": "json"}, headers=ADMIN)).json()
        stored = [row["query_id"] for row in export["rows"]]
    return {
        "lat": lat,
        "timings": timings,
        "errors": errors,
        "acked": acked,
        "stored": stored,
        "dup_acks": dup_acks,
        "starved": starved,
        "ended": ended,
        "wall": wall,
    }


@contextlib.contextmanager
def serve(url: str) -> Iterator[tuple[str, subprocess.Popen]]:
    """`prefstudy serve` on ``url`` as a separate process, on a free loopback port; yields (base URL, process)."""
    data = Path(tempfile.mkdtemp(prefix="prefstudy-load-"))
    port = free_port()
    env = {
        **os.environ,
        "PREFSTUDY_DATABASE_URL": url,
        "PREFSTUDY_DATA_DIR": str(data),
        "PREFSTUDY_ADMIN_TOKEN": "bench-admin",
        "PREFSTUDY_WORKER_TOKEN": "bench-worker",
        "PREFSTUDY_ENTRY_BURST": "1000000",  # every simulated participant enters from this one address
    }
    server = subprocess.Popen([sys.executable, "-m", "prefstudy", "serve", "--port", str(port)], env=env, cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(base, server, 120)
        yield base, server
    finally:
        server.terminate()
        server.wait(timeout=20)


def summarize(name: str, res: dict) -> dict:
    """Print one line of a run's results (``participants``' answer); lost and duplicated labels come from comparing
    acknowledged labels with the database."""
    stored = res["stored"]
    lost = len(res["acked"] - set(stored))
    dup = len(stored) - len(set(stored))
    lab, nxt = res["lat"]["label"], res["lat"]["next"]
    print(
        f"{name:10s} labels {len(lab):6d} in {res['wall']:5.1f} s ({len(lab) / res['wall']:6.1f}/s) | "
        f"label p50 {pct(lab, 0.5):5.1f} ms p99 {pct(lab, 0.99):6.1f} ms | next p50 {pct(nxt, 0.5):5.1f} ms "
        f"p99 {pct(nxt, 0.99):6.1f} ms | errors {len(res['errors'])} lost {lost} duplicated {dup}",
        flush=True,
    )
    return {
        "p99": pct(lab, 0.99),
        "rate": len(lab) / res["wall"],
        "errors": len(res["errors"]),
        "lost": lost,
        "dup": dup,
    }


def load_one_database(name: str, url: str, n: int, seconds: float, pairs: int, think_s: float) -> dict:
    with serve(url) as (base, _):
        asyncio.run(setup(base, n, pairs))
        res = asyncio.run(participants(base, n, seconds, think_s))
    return summarize(name, res)


@contextlib.contextmanager
def postgres_database(admin_url: str) -> Iterator[str]:
    """A fresh database on the PostgreSQL server of ``admin_url``, dropped afterwards; yields its URL."""
    from sqlalchemy import create_engine, text

    name = f"prefstudy_load_{uuid.uuid4().hex[:8]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield admin_url.rsplit("/", 1)[0] + f"/{name}"
    finally:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--participants", type=int, default=50)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--pairs", type=int, default=100, help="pairs per participant's session")
    p.add_argument(
        "--think-s",
        type=float,
        default=1.0,
        help="mean seconds a participant takes per pair (0 = as fast as the server answers)",
    )
    p.add_argument(
        "--postgres",
        default=os.environ.get("PREFSTUDY_TEST_POSTGRES", ""),
        help="admin URL of a PostgreSQL server (a fresh database is made for the run)",
    )
    args = p.parse_args()
    print(
        f"{args.participants} participants for at most {args.seconds:.0f} s on loopback, "
        f"{args.think_s:.1f} s per pair on average"
    )
    out = {
        "sqlite": load_one_database(
            "SQLite",
            f"sqlite:///{tempfile.mkdtemp()}/load.db",
            args.participants,
            args.seconds,
            args.pairs,
            args.think_s,
        )
    }
    if args.postgres:
        with postgres_database(args.postgres) as url:
            out["postgres"] = load_one_database(
                "PostgreSQL", url, args.participants, args.seconds, args.pairs, args.think_s
            )
    for k, v in out.items():
        print(f"{k}: label p99 {v['p99']:.1f} ms (target < 25 ms: {'met' if v['p99'] < 25 else 'missed'})")
    if "postgres" in out:
        print(f"throughput ratio PostgreSQL / SQLite: {out['postgres']['rate'] / out['sqlite']['rate']:.2f}")


if __name__ == "__main__":
    main()
