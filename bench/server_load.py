"""Load on the study server: N simulated participants and their workers on loopback.

Starts `prefstudy serve` (a separate process) on SQLite and, when a PostgreSQL URL is given (or
PREFSTUDY_TEST_POSTGRES is set, as .ci/run sets it), on PostgreSQL too, in the same run. It makes one study with a
claimed run per participant; then, for a bounded time (it stops by itself), the participants fetch their next pair and
post labels (about one pair per --think-s seconds each, as people do), while a simulated worker per run does what a
trainer worker does meanwhile: it keeps --ahead pairs uploaded ahead of its participant (in chunks of --chunk, each in
one request as trainer/study/client.py sends them; --uploads single: one request per pair, as workers before the batch
upload did) and holds a long-poll open for the session's labels (GET .../labels?wait=20, renewed when it returns).

Prints, per database: p50/p99 latency of each request kind (next, label, upload request, long-poll), requests/s, the
server's CPU seconds per request (utime + stime of the server processes over the measured phase, from /proc), the
load generator's own (this process, every simulated client: it shares the machine's cores with the server), how busy
the whole machine was, errors, and lost or duplicated labels (acknowledged labels checked against the database; all
must be 0). The load generator keeps its own delays out of the measurement as far as it can: every client is made
before the clock starts, and its garbage collector is off during the measured phase (:class:`GcPauses`); it reports
its event loop's lag, and for each second with next/label requests over 100 ms how busy the machine was and how much
of it the host of this virtual machine stole. On PostgreSQL it reports what the server did of its own accord in the
run's database (autovacuum, autoanalyze, checkpoints) and the latencies around it. Ends with one line ``label p99
ms: sqlite=X postgresql=Y``. Target with 50 participants: label p99 <= 25
ms and next p99 <= 25 ms. The peer is the other database.

--prefill N first fills the tables with N labels of another study (N/100 participants with a run, a session and 100
labelled pairs each; one INSERT ... SELECT per table), so that the same load can be measured on grown tables.
--profile DIR records the server with py-spy (raw collapsed stacks, DIR/<database>.txt) during the measured phase and
prints the functions with the most samples (their own, and including what they call).

    python bench/server_load.py [--participants 50] [--seconds 30] [--postgres URL] [--prefill 1000000]
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import functools
import gc
import hashlib
import io
import json
import math
import os
import random
import socket
import ssl
import subprocess
import sys
import tempfile
import time
import uuid
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httptools
import httpx
import numpy as np

from server.cli import wait_healthy

ROOT = Path(__file__).resolve().parents[1]
ADMIN = {"Authorization": "Bearer bench-admin"}
WORKER = {"Authorization": "Bearer bench-worker"}
MAX_SESSION = 1000  # the trainer API's largest feedback session (SessionIn.size)
BATCH_PAIRS = 100  # the most pairs of one batch upload (server/queries/schemas.py: MAX_BATCH_PAIRS)


def add_segment_steps(p: argparse.ArgumentParser) -> None:
    """The option of the simulated workers' segment arrays (this benchmark's and bench/soak.py's)."""
    p.add_argument(
        "--segment-steps",
        type=int,
        default=50,
        help="steps per segment of each uploaded pair's arrays (a study's default segment_length); 0: no arrays",
    )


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
    """Latencies (s) per request kind, and when each request started (s since this object was made); and the
    server's own part of them (its Server-Timing header, s), where recorded."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.wall0 = time.time()  # the same moment as Unix time (to place the database's own events in the run)
        self.lat: dict[str, list[float]] = defaultdict(list)
        self.at: dict[str, list[float]] = defaultdict(list)
        self.app: dict[str, list[float]] = defaultdict(list)
        self.phases: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        self.rows: dict[str, list[dict[str, float]]] = defaultdict(list)

    def server(self, kind: str, r: httpx.Response) -> None:
        """Record the server's Server-Timing of a response: the app's time, and the hot routes' phases (their wait
        for a thread, the work and its CPU time, the hand-back)."""
        row: dict[str, float] = {"total": self.lat[kind][-1]} if self.lat[kind] else {}
        for metric in r.headers.get("server-timing", "").split(","):
            name, _, dur = metric.strip().partition(";dur=")
            if not dur:
                continue
            row[name] = float(dur) / 1000
            if name == "app":
                self.app[kind].append(row[name])
            else:
                self.phases[kind][name].append(row[name])
        if "total" in row and "app" in row:
            row["outside the app"] = row["total"] - row["app"]
            self.rows[kind].append(row)

    def slowest(self, kind: str, q: float = 0.99) -> tuple[int, dict[str, float]]:
        """How many requests of ``kind`` took at least the ``q`` quantile of the latency, and the mean of each part
        of their time (s): where a slow request's time went."""
        rows = self.rows.get(kind, [])
        if not rows:
            return 0, {}
        cut = sorted(r["total"] for r in rows)[min(len(rows) - 1, int(q * len(rows)))]
        slow = [r for r in rows if r["total"] >= cut]
        names = dict.fromkeys(n for r in slow for n in r)
        return len(slow), {n: sum(r.get(n, 0.0) for r in slow) / len(slow) for n in names}

    @contextlib.contextmanager
    def time(self, kind: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.lat[kind].append(time.perf_counter() - t)
            self.at[kind].append(t - self.t0)


OBS_DIM, ACT_DIM = 39, 4
"""A Meta-World task's observation and action sizes: the segment arrays of the simulated workers' pairs."""


def segment_archive(steps: int, seed: int = 0) -> bytes | None:
    """One pair's segment arrays as a worker uploads them (trainer/study/worker.py: segment_arrays), ``steps`` steps
    per segment of random float32 values (deflate barely shrinks them; a real trajectory's may compress better, which
    this does not measure); None for ``steps`` 0."""
    if steps <= 0:
        return None
    rng = np.random.default_rng(seed)
    arrays = {}
    for k in "01":
        arrays[f"obs{k}"] = rng.standard_normal((steps, OBS_DIM), dtype=np.float32)
        arrays[f"act{k}"] = rng.uniform(-1, 1, (steps, ACT_DIM)).astype(np.float32)
        arrays[f"reward{k}"] = rng.uniform(0, 10, steps).astype(np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


@dataclass(frozen=True)
class Uploads:
    """How the simulated workers upload pairs: they keep ``ahead`` unlabelled pairs uploaded, ``chunk`` at a time,
    each pair with the segment ``archive`` (one archive for every pair: the server stores what it is sent; None: no
    arrays, as the benchmark ran before the tenth pass), in one request per chunk (POST .../pairs/batch, as
    trainer/study/client.py does) or with ``single`` one request per pair (a segment upload first, where there is an
    archive: the workers before the batch upload)."""

    ahead: int = 20
    chunk: int = 10
    archive: bytes | None = None
    single: bool = False
    steps: int = 0
    """Steps per segment of the archive (the study's ``segment_length``, which the server checks it against)."""

    @classmethod
    def of(cls, args: argparse.Namespace) -> Uploads:
        single = getattr(args, "uploads", "batch") == "single"
        steps = max(0, args.segment_steps)
        return cls(args.ahead, args.chunk, segment_archive(steps), single, steps)

    @functools.cached_property
    def archive_b64(self) -> str | None:
        return None if self.archive is None else base64.b64encode(self.archive).decode("ascii")


async def add_pairs(
    http: httpx.AsyncClient, claim: dict, start: int, stop: int, uploads: Uploads, timings: Timings | None = None
) -> None:
    """Upload pairs ``start`` to ``stop`` (positions) of session 0 of a claimed run, in order, as ``uploads`` says.
    Timed as kind "pair": one upload request (with ``single``, the pair's request, its segments' request before
    it untimed)."""
    h = {"Authorization": f"Bearer {claim['token']}"}
    url = f"/api/trainer/runs/{claim['run_id']}/sessions/0/pairs"
    bodies = [
        {"position": pos, "segment0": f"a{pos}", "segment1": f"b{pos}", "clip0": CLIPS[0][0], "clip1": CLIPS[1][0]}
        for pos in range(start, stop)
    ]
    if uploads.single:
        for body in bodies:
            if uploads.archive is not None:
                params = {"segment0": body["segment0"], "segment1": body["segment1"]}
                seg = f"{url}/{body['position']}/segments"
                (await http.put(seg, params=params, content=uploads.archive, headers=h)).raise_for_status()
            with timings.time("pair") if timings else contextlib.nullcontext():
                r = await http.post(url, headers=h, json=body)
            r.raise_for_status()
        return
    for k in range(0, len(bodies), BATCH_PAIRS):
        batch = {"pairs": [{**b, "segments": uploads.archive_b64} for b in bodies[k : k + BATCH_PAIRS]]}
        with timings.time("pair") if timings else contextlib.nullcontext():
            r = await http.post(f"{url}/batch", headers=h, json=batch)
        r.raise_for_status()


async def setup(base: str, n: int, pairs: int, size: int | None = None, uploads: Uploads = Uploads()) -> list[dict]:
    """A study, n consenting participants p0..p{n-1} and their claimed runs, each with session 0 of ``size``
    (default ``pairs``) pairs of which the first ``pairs`` are uploaded (as ``uploads`` says). Returns the claims:
    claims[i] is p{i}'s run, with p{i}'s session cookie under "cookies" (an unsigned pid entry cannot be repeated
    without it)."""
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
                **({"segment_length": uploads.steps} if uploads.archive is not None else {}),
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
                cookies = dict(p.cookies)
            r = await w.post("/api/trainer/claim", headers=WORKER, json={"worker_id": "bench"})
            r.raise_for_status()
            claims.append({**r.json(), "cookies": cookies})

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
                await add_pairs(w, c, 0, pairs, uploads)

        await asyncio.gather(*(upload(c) for c in claims))
    return claims


async def participants(
    base: str,
    claims: list[dict],
    seconds: float,
    think_s: float,
    timings: Timings | None = None,
    progress: list[int] | None = None,
    clients: list[httpx.AsyncClient] | None = None,
) -> dict:
    """Participants p0..p{n-1} (with the cookies of ``setup``'s claims) label until ``seconds`` have passed or their
    pairs run out. ``progress[i]``, when given, is kept at the number of pairs p{i} has been through; a participant
    whose next pair is not uploaded yet ("preparing") waits and counts as starved. Each participant starts at a
    random moment of the first ``think_s`` seconds. ``clients``: their HTTP clients (:func:`participant_clients`),
    made beforehand; closed here."""
    timings = timings or Timings()
    lat = timings.lat
    errors: list[str] = []
    acked: set[int] = set()
    dup_acks = starved = 0
    ended: list[str] = []
    stop_at = time.monotonic() + seconds

    if clients is None:
        clients = participant_clients(base, claims)

    async def one(i: int) -> None:
        nonlocal dup_acks, starved
        rnd = random.Random(i)
        await asyncio.sleep(rnd.uniform(0.0, think_s))  # people do not all arrive at one instant
        async with clients[i] as p:
            while time.monotonic() < stop_at:
                try:
                    with timings.time("next"):
                        r = await p.get("/api/me/next")
                except httpx.TransportError as e:
                    errors.append(f"next {type(e).__name__}")
                    continue
                timings.server("next", r)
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
                timings.server("label", r)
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
    await asyncio.gather(*(one(i) for i in range(len(claims))))
    wall = time.monotonic() - t0
    async with httpx.AsyncClient(base_url=base, timeout=60) as a:
        r = await a.get("/api/admin/studies/load/export/labels", params={"format": "json"}, headers=ADMIN)
        export = r.raise_for_status().json()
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


class LightResponse:
    """What the participants' loop reads of an answer: status, headers (names in lower case), body."""

    __slots__ = ("content", "headers", "status_code")

    def __init__(self, status_code: int, headers: dict[str, str], content: bytes) -> None:
        self.status_code, self.headers, self.content = status_code, headers, content

    def json(self) -> Any:
        return json.loads(self.content)


class _Answer:
    """httptools' callbacks for one response."""

    def __init__(self) -> None:
        self.headers: dict[str, str] = {}
        self.body: list[bytes] = []
        self.complete = False

    def on_header(self, name: bytes, value: bytes) -> None:
        self.headers[name.decode("latin-1").lower()] = value.decode("latin-1")

    def on_body(self, body: bytes) -> None:
        self.body.append(body)

    def on_message_complete(self) -> None:
        self.complete = True


class LightClient:
    """A participant's HTTP/1.1 client for the load generator: one keep-alive connection to a loopback server, the
    participant's cookie, JSON in and out, the response parsed by httptools (uvicorn's parser). It is a tenth of
    httpx's CPU per request (0.10-0.11 ms against 1.06-1.25 ms, GET next in a loop on this machine), and the load
    generator shares the server's two cores: what the simulated browsers cost is kept out of the server's latency
    as far as it can be (the workers keep httpx, the worker's own client). Not a general client: no redirects,
    TLS or chunked requests; a connection the server closed is opened again once."""

    def __init__(self, base: str, cookies: dict[str, str], timeout: float = 30.0) -> None:
        url = httpx.URL(base)
        self.host, self.port = url.host, url.port or 80
        self.cookie = "; ".join(f"{k}={v}" for k, v in cookies.items())
        self.timeout = timeout
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def __aenter__(self) -> LightClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.reader = self.writer = None

    async def get(self, path: str) -> LightResponse:
        return await self.request("GET", path)

    async def post(self, path: str, json: Any = None) -> LightResponse:
        return await self.request("POST", path, json)

    async def request(self, method: str, path: str, body: Any = None) -> LightResponse:
        data = b"" if body is None else json.dumps(body).encode()
        head = (
            f"{method} {path} HTTP/1.1\r\nhost: {self.host}:{self.port}\r\naccept: */*\r\n"
            f"cookie: {self.cookie}\r\ncontent-length: {len(data)}\r\n"
            + ("content-type: application/json\r\n" if body is not None else "")
        )
        message = head.encode() + b"\r\n" + data
        async with asyncio.timeout(self.timeout):
            for again in (False, True):
                try:
                    return await self._exchange(message)
                except (OSError, asyncio.IncompleteReadError, httptools.HttpParserError) as e:
                    await self.aclose()
                    if again:
                        raise httpx.TransportError(f"{type(e).__name__}: {e}") from e
        raise AssertionError("unreachable")

    async def _exchange(self, message: bytes) -> LightResponse:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        self.writer.write(message)
        answer = _Answer()
        parser = httptools.HttpResponseParser(answer)
        while not answer.complete:
            chunk = await self.reader.read(65536)
            if not chunk:
                raise ConnectionResetError("the server closed the connection")
            parser.feed_data(chunk)
        if answer.headers.get("connection", "").lower() == "close":
            await self.aclose()
        return LightResponse(parser.get_status_code(), answer.headers, b"".join(answer.body))


CLIENTS = ("light", "httpx")
"""The participants' HTTP clients (--client): :class:`LightClient`, or httpx as before the ninth pass."""


def participant_clients(
    base: str, claims: list[dict], ssl_ctx: ssl.SSLContext | None = None, kind: str = "light"
) -> list[Any]:
    """Every participant's client, made before the clock starts: a :class:`LightClient`, or with ``kind`` "httpx"
    an ``httpx.AsyncClient`` (making one loads the CA bundle: ~50 ms of this process's event loop each, which would
    show as the server's latency), sharing one SSL context."""
    if kind == "light":
        return [LightClient(base, c["cookies"]) for c in claims]
    verify = ssl_ctx or httpx.create_ssl_context()
    return [httpx.AsyncClient(base_url=base, timeout=30, cookies=c["cookies"], verify=verify) for c in claims]


async def feed(
    base: str,
    claims: list[dict],
    progress: list[int],
    uploaded: list[int],
    *,
    size: int,
    uploads: Uploads,
    stop_at: float,
    timings: Timings,
    client: httpx.AsyncClient | None = None,
) -> list[str]:
    """A worker per run (claims[i] is participant i's): once only ``ahead - chunk`` of its uploaded pairs are left
    unlabelled, it uploads the next ``chunk`` (``uploads``), up to the session's ``size``. Returns its errors.
    ``client``: the workers' HTTP client, made beforehand; closed here."""
    errors: list[str] = []
    ahead, chunk = uploads.ahead, uploads.chunk

    async def one(i: int, claim: dict, w: httpx.AsyncClient) -> None:
        while time.monotonic() < stop_at:
            if uploaded[i] < size and uploaded[i] - progress[i] <= ahead - chunk:
                stop = min(size, uploaded[i] + chunk)
                try:
                    await add_pairs(w, claim, uploaded[i], stop, uploads, timings)
                    uploaded[i] = stop
                except httpx.HTTPError as e:  # a status error or a transport error: counted, then tried again
                    errors.append(f"pair {type(e).__name__}")
                    await asyncio.sleep(1.0)
            else:
                await asyncio.sleep(0.5)

    async with client or httpx.AsyncClient(base_url=base, timeout=30) as w:
        await asyncio.gather(*(one(i, c, w) for i, c in enumerate(claims)))
    return errors


async def long_polls(
    base: str,
    claims: list[dict],
    *,
    stop_at: float,
    wait_s: float,
    timings: Timings,
    client: httpx.AsyncClient | None = None,
) -> list[str]:
    """Each run's worker waits for its session's labels as the trainer does: a long-poll held open by the server
    (at most its long-poll limit), renewed as soon as it returns, until ``stop_at``; the workers' first long-polls
    are spread over ``wait_s`` (they were not started at one instant). Returns its errors. ``client``: made
    beforehand (with a timeout of at least ``wait_s`` + 30 s); closed here."""
    errors: list[str] = []

    async def one(claim: dict, w: httpx.AsyncClient) -> None:
        h = {"Authorization": f"Bearer {claim['token']}"}
        url = f"/api/trainer/runs/{claim['run_id']}/sessions/0/labels"
        # workers do not start in step: each one's first long-poll is somewhere in the first wait_s seconds
        await asyncio.sleep(random.Random(claim["run_id"]).uniform(0.0, wait_s))
        while time.monotonic() < stop_at:
            wait = min(wait_s, max(0.0, stop_at - time.monotonic()))
            try:
                with timings.time("longpoll"):
                    r = await w.get(url, params={"wait": wait}, headers=h)
                r.raise_for_status()
            except httpx.HTTPError as e:
                errors.append(f"longpoll {type(e).__name__}")
                await asyncio.sleep(1.0)

    async with client or httpx.AsyncClient(base_url=base, timeout=wait_s + 30) as w:
        await asyncio.gather(*(one(c, w) for c in claims))
    return errors


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process and of its descendants that are still running (a server with several
    worker processes), from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    children: dict[int, list[int]] = defaultdict(list)
    stats: dict[int, list[str]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                raw = (d / "stat").read_text()
            except OSError:
                continue
            fields = raw[raw.rindex(")") + 2 :].split()  # after "pid (comm) "
            stats[int(d.name)] = fields
            children[int(fields[1])].append(int(d.name))
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        if p in stats:
            total += (int(stats[p][11]) + int(stats[p][12])) / tick  # utime, stime
        todo.extend(children.get(p, []))
    return total


def own_cpu_seconds() -> float:
    """User + system CPU seconds of this process (the load generator: every simulated client), all threads."""
    t = os.times()
    return t.user + t.system


def machine_cpu_seconds() -> tuple[float, float, float]:
    """The whole machine's busy, idle and stolen CPU seconds since boot, summed over its cores (/proc/stat); stolen:
    time a virtual machine's cores were ready to run but the host ran something else."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    tick = os.sysconf("SC_CLK_TCK")
    idle, steal = fields[3] + fields[4], fields[7]  # idle + iowait; steal
    return (sum(fields[:8]) - idle - steal) / tick, idle / tick, steal / tick


@contextlib.contextmanager
def serve(url: str, server_args: tuple[str, ...] = ()) -> Iterator[tuple[str, subprocess.Popen]]:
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
    server = subprocess.Popen(
        [sys.executable, "-m", "prefstudy", "serve", "--port", str(port), *server_args], env=env, cwd=ROOT
    )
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
        "next_p99": pct(nxt, 0.99),
        "rate": len(lab) / res["wall"],
        "errors": len(res["errors"]),
        "lost": lost,
        "dup": dup,
    }


# ---- PostgreSQL's own work during a run


def pg_checkpoints(url: str) -> int:
    """Checkpoints the PostgreSQL server has made since its statistics were reset (timed and requested)."""
    from sqlalchemy import create_engine

    engine = create_engine(url)
    try:
        with engine.connect() as c:
            q = "SELECT checkpoints_timed + checkpoints_req FROM pg_stat_bgwriter"
            return int(c.exec_driver_sql(q).scalar_one())
    finally:
        engine.dispose()


def pg_maintenance(url: str, wall0: float, checkpoints: int) -> tuple[str, list[float]]:
    """What PostgreSQL did of its own accord in the run's database after the measured phase began (Unix time
    ``wall0``): each table's latest autovacuum and autoanalyze, by second of the run (when it ended) and how many
    there were; and the server's ``checkpoints`` in the meantime (any database's). Returns that line and the
    seconds of the run at which the autovacuums and autoanalyzes ended."""
    from sqlalchemy import create_engine

    engine = create_engine(url)
    q = (
        "SELECT relname, extract(epoch FROM last_autovacuum), autovacuum_count, extract(epoch FROM last_autoanalyze), "
        "autoanalyze_count FROM pg_stat_user_tables ORDER BY relname"
    )
    try:
        with engine.connect() as c:
            rows = c.exec_driver_sql(q).all()
    finally:
        engine.dispose()
    events = []
    for rel, vac_at, vacs, an_at, ans in rows:
        for what, at, k in (("autovacuum", vac_at, vacs), ("autoanalyze", an_at, ans)):
            if at is not None and float(at) >= wall0:
                events.append((float(at) - wall0, f"{what} {rel} (x{k}) ended at second {float(at) - wall0:.1f}"))
    listed = "; ".join(e for _, e in sorted(events)) or "no autovacuum or autoanalyze of its tables"
    return f"{listed}; {checkpoints} checkpoint(s) of the server", sorted({round(at, 1) for at, _ in events})


# ---- pre-filling the tables


def prefill(url: str, labels: int) -> None:
    """Fill the tables with ``labels`` labels of a study of their own (study ``prefill``, made beforehand through the
    API): labels/100 finished participants, each with a run, one labelled session and 100 labelled pairs. One
    INSERT ... SELECT per table over a generated series of numbers (a recursive CTE on SQLite)."""
    from sqlalchemy import bindparam, create_engine, text

    from server.core.models_base import UTCDateTime, utcnow

    per = 100
    people = max(1, math.ceil(labels / per))
    engine = create_engine(url)
    pg = engine.dialect.name == "postgresql"

    def nums(n: int) -> str:
        if pg:
            return f"(SELECT g AS n FROM generate_series(0, {n - 1}) AS g)"
        return f"(WITH RECURSIVE s(n) AS (SELECT 0 UNION ALL SELECT n + 1 FROM s WHERE n < {n - 1}) SELECT n FROM s)"

    now = bindparam("now", utcnow(), type_=UTCDateTime())
    t = time.monotonic()
    with engine.begin() as c:
        sid = c.execute(text("SELECT id FROM studies WHERE slug = 'prefill'")).scalar_one()
        c.execute(
            text("INSERT INTO clips (sha256, size, created_at) VALUES (:sha, 1, :now)").bindparams(now),
            {"sha": "f" * 64},
        )
        c.execute(
            text(
                "INSERT INTO participants (study_id, external_id, consent_at, consent_version, finished_at, "
                "finish_reason, session_nonce, created_at) "
                f"SELECT :sid, 'f' || n, :now, '1', :now, 'complete', 'x', :now FROM {nums(people)} AS q"
            ).bindparams(now),
            {"sid": sid},
        )
        c.execute(
            text(
                "INSERT INTO runs (study_id, participant_id, status, phase, step, feedback_used, progress, claims, "
                "created_at, updated_at, finished_at) "
                f"SELECT :sid, id, 'finished', 'done', 0, {per}, '{{}}', 1, :now, :now, :now "
                "FROM participants WHERE study_id = :sid"
            ).bindparams(now),
            {"sid": sid},
        )
        c.execute(
            text(
                'INSERT INTO feedback_sessions (run_id, "index", step, size, status, decision, created_at, '
                f"completed_at) SELECT id, 0, 0, {per}, 'decided', 'complete', :now, :now FROM runs "
                "WHERE study_id = :sid"
            ).bindparams(now),
            {"sid": sid},
        )
        c.execute(
            text(
                "INSERT INTO query_pairs (session_id, run_id, position, segment0, segment1, clip0, clip1, labelled, "
                f"created_at) SELECT fs.id, fs.run_id, q.n, 'a', 'b', :sha, :sha, {'true' if pg else '1'}, :now "
                f"FROM feedback_sessions fs JOIN runs r ON r.id = fs.run_id CROSS JOIN {nums(per)} AS q "
                "WHERE r.study_id = :sid"
            ).bindparams(now),
            {"sid": sid, "sha": "f" * 64},
        )
        c.execute(
            text(
                "INSERT INTO labels (query_id, participant_id, choice, y, response_ms, created_at) "
                "SELECT qp.id, r.participant_id, 'left', 0.0, 500, :now FROM query_pairs qp "
                "JOIN runs r ON r.id = qp.run_id WHERE r.study_id = :sid"
            ).bindparams(now),
            {"sid": sid},
        )
    # fresh statistics, as autovacuum's analyze would have them after such growth; on PostgreSQL the tables vacuumed
    # as well, as autovacuum would have vacuumed them while they grew: otherwise its first vacuum of the million
    # inserted rows (autovacuum_vacuum_insert_threshold) runs during the measured phase (seconds 12 to 19 of a run,
    # 2026-12-24 21:13 UTC), which no study whose tables grew over weeks sees
    with engine.connect() as c:
        c.execution_options(isolation_level="AUTOCOMMIT").exec_driver_sql("VACUUM (ANALYZE)" if pg else "ANALYZE")
        n = c.exec_driver_sql("SELECT count(*) FROM labels").scalar_one()
    engine.dispose()
    print(f"prefill: {n} labels ({people} participants) in {time.monotonic() - t:.1f} s", flush=True)


async def make_prefill_study(base: str) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=60) as http:
        body = {"slug": "prefill", "title": "prefill", "consent_text": "c", "task_text": "t"}
        (await http.post("/api/admin/studies", headers=ADMIN, json=body)).raise_for_status()


# ---- query plans


def explain(url: str) -> None:
    """EXPLAIN ANALYZE (SQLite: EXPLAIN QUERY PLAN) of the hot path's statements, as the server builds them, for
    participant p0 of the load study; the writes are rolled back."""
    from datetime import UTC, datetime

    from sqlalchemy import create_engine, select
    from sqlalchemy.orm import Session

    from server.labels.service import _store_label
    from server.participants.models import Participant
    from server.queries.models import UNLABELLED, FeedbackSession, QueryPair
    from server.queries.service import _pending_statement, current_run_id, load_participant
    from server.studies.models import Study

    engine = create_engine(url)
    pg = engine.dialect.name == "postgresql"
    plans: list[tuple[str, object]] = []
    with Session(engine) as s:
        pid = s.scalar(
            select(Participant.id)
            .join(Study, Study.id == Participant.study_id)
            .where(Study.slug == "load", Participant.external_id == "p0")
        )
        assert pid is not None, "the load study's participant p0"
        state = load_participant(session=s, participant_id=pid)
        assert state.run is not None and state.fs is not None
        pair = s.scalar(select(QueryPair).where(QueryPair.session_id == state.fs.id, UNLABELLED).limit(1))
        assert pair is not None
        # the statements themselves, captured as the server sends them
        captured: list[tuple[str, object]] = []

        def grab(_c: object, _cur: object, statement: str, params: object, _ctx: object, _many: bool) -> None:
            captured.append((statement, params))

        from sqlalchemy import event

        event.listen(engine, "before_cursor_execute", grab)
        load_participant(session=s, participant_id=pid)  # GET next's read
        load_participant(session=s, participant_id=pid, query_id=pair.id)  # POST label's
        s.execute(_pending_statement(), {"sid": state.fs.id}).all()  # GET next's pending pairs
        now = datetime.now(UTC)
        values = {"participant_id": pid, "choice": "left", "y": 0.0, "response_ms": 1, "goal_answer": None,
                  "definition_hash": None, "created_at": now}  # fmt: skip
        # the write as the server sends it
        _store_label(s, participant=state.participant, pair=pair, run_id=state.run.id, values=values, now=now)
        s.execute(select(FeedbackSession.id).where(FeedbackSession.run_id == current_run_id(pid)))
        event.remove(engine, "before_cursor_execute", grab)
        s.rollback()
        plans = [(st, pa) for st, pa in captured if not st.startswith(("BEGIN", "SAVEPOINT"))]
    with engine.connect() as c:
        for statement, params in plans:
            head = " ".join(statement.split())[:110]
            prefix = "EXPLAIN (ANALYZE, BUFFERS, COSTS OFF) " if pg else "EXPLAIN QUERY PLAN "
            rows = c.exec_driver_sql(prefix + statement, params).all()  # type: ignore[arg-type]
            print(f"-- {head}")
            for r in rows:
                print("   " + (str(r[0]) if pg else str(r[-1])))
        c.rollback()
    engine.dispose()


# ---- profile


IDLE_LEAVES = ("Condition.wait", "EpollSelector.select", "Lock.acquire", "Event.wait")
"""Leaf frames of a thread that is waiting, not working (idle pool threads, the event loop's select)."""


def summarize_profile(path: Path, top: int = 15) -> list[tuple[float, str]]:
    """The functions with most samples in a py-spy raw (collapsed) profile of busy threads (stacks whose leaf is a
    wait are left out): their own samples, and those including their callees (each frame once per stack). Returns
    the inclusive list (share of busy samples, frame)."""
    own: Counter[str] = Counter()
    incl: Counter[str] = Counter()
    total = idle = 0
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        k = int(count)
        frames = []
        for f in stack.split(";"):
            name, _, where = f.partition(" (")
            frames.append(f"{name} ({where.rsplit('/', 1)[-1]}" if where else name)
        if frames[-1].split(" (")[0] in IDLE_LEAVES:
            idle += k
            continue
        total += k
        own[frames[-1]] += k
        for f in set(frames):
            incl[f] += k
    if not total:
        print(f"profile {path}: no busy samples")
        return []
    print(f"profile {path}: {total} busy samples ({idle} idle left out); own time:")
    for f, k in own.most_common(top):
        print(f"  {100 * k / total:5.1f}%  {f}")
    print("including callees (frames under 90% of the busy samples):")
    rows = [(100 * k / total, f) for f, k in incl.most_common() if k < 0.9 * total]
    for share, f in rows[: top + 10]:
        print(f"  {share:5.1f}%  {f}")
    print("by request kind and layer (first matching rule of PROFILE_KINDS; request threads, then the event loop):")
    for share, kind in profile_kinds(path):
        print(f"  {share:5.1f}%  {kind}")
    return rows


PROFILE_KINDS = (
    # (what, a pattern of the stack): request threads by the request they serve, then the event loop's layers
    ("thread: GET next", r"next_for_cookie|next_query_from_columns|_next_view_json"),
    ("thread: POST label", r"server/labels/service\.py"),
    ("thread: pair uploads (one-pair and batch)", r"add_pairs? \(server/queries/(router|service|uploads)"),
    ("thread: segment uploads", r"store_segments"),
    ("thread: long-polls' looks at the database", r"check \(server/queries/router"),
    ("thread: the run token's check", r"authenticate_run"),
    ("thread: handing results back (anyio)", r"WorkerThread\.run \(anyio/_backends/_asyncio\.py:1133\)$"),
    ("loop: long-poll coroutines", r"session_labels \(server/queries/router"),
    ("loop: FastAPI dependency solving", r"solve_dependencies"),
    ("loop: request body reading and validation", r"request_body_to_args|Request\.(json|body)|_validate"),
    ("loop: response serialization", r"serialize_response|jsonable_encoder|dump_json"),
    ("loop: hand-off to the thread pool (anyio)", r"run_sync|CapacityLimiter|run_in_threadpool"),
    ("loop: routing and middleware", r"Router\.|APIRouter|Middleware|middleware"),
    ("loop: uvicorn and httptools", r"uvicorn"),
)


def profile_kinds(path: Path) -> list[tuple[float, str]]:
    """Shares of a py-spy raw profile's samples (idle leaves left out) by :data:`PROFILE_KINDS`, largest first."""
    import re

    rules = [(what, re.compile(rx)) for what, rx in PROFILE_KINDS]
    got: Counter[str] = Counter()
    total = 0
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit() or stack.rsplit(";", 1)[-1].split(" (")[0] in IDLE_LEAVES:
            continue
        total += int(count)
        thread = "Thread._bootstrap" in stack
        for what, rx in rules:
            if what.startswith("thread" if thread else "loop") and rx.search(stack):
                got[what] += int(count)
                break
        else:
            got["thread: other" if thread else "loop: other"] += int(count)
    return [(100 * k / total, what) for what, k in got.most_common()] if total else []


# ---- one database


def load_one_database(name: str, url: str, args: argparse.Namespace) -> dict:
    n, think_s = args.participants, args.think_s
    # pairs a participant can need: at most one per 0.5 x think_s; up front when they label as fast as possible
    if think_s > 0 and not args.participants_only:
        size = min(MAX_SESSION, math.ceil(args.seconds / (0.5 * think_s)) + args.ahead + args.chunk)
        first = args.ahead
    else:
        size = first = args.pairs if think_s <= 0 else min(MAX_SESSION, math.ceil(args.seconds / (0.5 * think_s)) + 5)
    processes = args.workers if name == "PostgreSQL" else 1  # SQLite has one writer: one server process
    server_args = ("--workers", str(processes)) if processes > 1 else ()
    with serve(url, server_args) as (base, server):
        if args.prefill:
            asyncio.run(make_prefill_study(base))
            prefill(url, args.prefill)
        claims = asyncio.run(setup(base, n, first, size=size, uploads=Uploads.of(args)))
        prof = None
        if args.profile:
            args.profile.mkdir(parents=True, exist_ok=True)
            out = args.profile / f"{name.lower()}.txt"
            prof = subprocess.Popen(
                ["py-spy", "record", "--pid", str(server.pid), "--format", "raw", "-o", str(out), "--nonblocking"]
                + (["--subprocesses"] if processes > 1 else [])
                + (["--gil"] if args.profile_gil else []),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        pg = url.startswith("postgresql")
        checkpoints0 = pg_checkpoints(url) if pg else 0
        cpu0, own0, machine0 = cpu_seconds(server.pid), own_cpu_seconds(), machine_cpu_seconds()
        res = asyncio.run(measure(base, claims, args, size))
        cpu = cpu_seconds(server.pid) - cpu0
        own = own_cpu_seconds() - own0
        machine = [b - a for a, b in zip(machine0, machine_cpu_seconds(), strict=True)]
        if prof is not None:
            prof.send_signal(2)  # SIGINT: py-spy writes its profile and exits
            prof.wait(timeout=60)
        if pg:
            maintenance, maintained_at = pg_maintenance(url, res["timings"].wall0, pg_checkpoints(url) - checkpoints0)
    if args.explain:
        explain(url)
    s = summarize(name, res)
    timings: Timings = res["timings"]
    requests = sum(len(v) for v in timings.lat.values())
    for kind in ("next", "label", "pair", "longpoll"):
        xs, app = timings.lat.get(kind, []), timings.app.get(kind, [])
        inside = (
            f" | in the server (Server-Timing) p50 {pct(app, 0.5):6.1f} ms p99 {pct(app, 0.99):7.1f} ms" if app else ""
        )
        print(f"{name:10s} {kind:8s} n {len(xs):6d}  p50 {pct(xs, 0.5):8.1f} ms  p99 {pct(xs, 0.99):8.1f} ms{inside}")
        phases = timings.phases.get(kind, {})
        if phases:
            print(
                f"{name:10s} {kind:8s} phases in the server, p50 / p99 ms: "
                + ", ".join(f"{p} {pct(v, 0.5):.1f} / {pct(v, 0.99):.1f}" for p, v in phases.items())
            )
            n_slow, mean = timings.slowest(kind)
            print(
                f"{name:10s} {kind:8s} the {n_slow} slowest (at or over p99), mean ms: "
                + ", ".join(f"{p} {v * 1000:.1f}" for p, v in mean.items())
            )
    slow = sorted(
        at
        for kind in ("next", "label")
        for at, lat in zip(timings.at[kind], timings.lat[kind], strict=True)
        if lat > 0.1
    )
    if slow:
        per_s = Counter(int(a) for a in slow)
        print(f"{name:10s} next/label slower than 100 ms, by second of the run: {dict(sorted(per_s.items()))}")
        seconds = res["per_second"]
        for sec in sorted(per_s):
            row = seconds.get(sec, {})
            print(
                f"{name:10s}   second {sec}: {per_s[sec]} slow; the machine {100 * row.get('busy', math.nan):.0f}% "
                f"busy, {100 * row.get('steal', math.nan):.0f}% stolen by the host; the load generator's lag up to "
                f"{1000 * row.get('lag', math.nan):.1f} ms"
            )
    stolen = {k: round(100 * v["steal"]) for k, v in sorted(res["per_second"].items()) if v.get("steal", 0) >= 0.1}
    if stolen:
        print(f"{name:10s} seconds in which the host stole 10% or more of the cores (%): {stolen}")
    extra = res["feed_errors"] + res["poll_errors"]
    lag = res["client_lag"]
    print(
        f"{name:10s} the client's own event-loop lag: p50 {pct(lag, 0.5):.1f} ms p99 {pct(lag, 0.99):.1f} ms "
        f"max {pct(lag, 1.0):.1f} ms; its garbage collector: {res['client_gc']}"
    )
    print(
        f"{name:10s} {requests / res['wall']:.1f} requests/s, server CPU {cpu:.1f} s = "
        f"{1000 * cpu / max(1, requests):.2f} ms per request | worker errors {len(extra)} | starved {res['starved']}",
        flush=True,
    )
    busy, steal, total = machine[0], machine[2], sum(machine)
    print(
        f"{name:10s} load generator (this process: {n} participants' and workers' "
        f"clients) CPU {own:.1f} s = {1000 * own / max(1, requests):.2f} ms per request; the whole machine "
        f"{100 * busy / max(total, 1e-9):.0f}% busy ({os.cpu_count()} cores: server, PostgreSQL, load generator, "
        f"anything else), {100 * steal / max(total, 1e-9):.0f}% stolen by the host of this virtual machine",
        flush=True,
    )
    if pg:
        print(f"{name:10s} PostgreSQL's own work during the run: {maintenance}", flush=True)
        both = [
            (at, lat) for kind in ("next", "label") for at, lat in zip(timings.at[kind], timings.lat[kind], strict=True)
        ]
        for end in maintained_at:  # the requests begun in the 2 s before its end and the second after
            near = [lat for at, lat in both if end - 2 <= at < end + 1]
            print(
                f"{name:10s}   around the end of that work (second {end - 2:.1f} to {end + 1:.1f}): "
                f"{len(near)} next/label, "
                f"p99 {pct(near, 0.99):.1f} ms, slowest {pct(near, 1.0):.1f} ms (the whole run: p99 "
                f"{pct([lat for _, lat in both], 0.99):.1f} ms)",
                flush=True,
            )
    if res["errors"] or extra:
        print(f"{name}: errors by kind: {dict(Counter(res['errors'] + extra))}", flush=True)
    if args.profile:
        summarize_profile(args.profile / f"{name.lower()}.txt")
    s["errors"] += len(extra)
    s["cpu_ms_per_request"] = 1000 * cpu / max(1, requests)
    s["client_cpu_ms_per_request"] = 1000 * own / max(1, requests)
    return s


async def measure(base: str, claims: list[dict], args: argparse.Namespace, size: int) -> dict:
    n = len(claims)
    # every client made before the clock starts (each one made loads the CA bundle: ~50 ms of this event loop), then
    # this process's collector kept out of the measured phase (:class:`GcPauses`)
    ssl_ctx = httpx.create_ssl_context()
    clients = participant_clients(base, claims, ssl_ctx, args.client)
    wait_s = 20.0  # the workers' first long-polls spread over this
    uploads = Uploads.of(args)
    if not args.participants_only:
        feeder = httpx.AsyncClient(base_url=base, timeout=30, verify=ssl_ctx)
        poller = httpx.AsyncClient(base_url=base, timeout=wait_s + 30, verify=ssl_ctx)
    with GcPauses() as pauses:
        timings = Timings()
        progress, uploaded = [0] * n, [args.ahead if args.think_s > 0 else size] * n
        stop_at = time.monotonic() + args.seconds
        lag: list[float] = []
        per_second: dict[int, dict[str, float]] = {}
        ticker = asyncio.create_task(loop_lag(stop_at, lag, timings=timings, seconds=per_second))
        run = participants(
            base, claims, args.seconds, args.think_s, timings=timings, progress=progress, clients=clients
        )
        if args.participants_only:
            res = await run
            res["feed_errors"], res["poll_errors"] = [], []
        else:
            res, res["feed_errors"], res["poll_errors"] = await asyncio.gather(
                run,
                feed(
                    base,
                    claims,
                    progress,
                    uploaded,
                    size=size,
                    uploads=uploads,
                    stop_at=stop_at,
                    timings=timings,
                    client=feeder,
                ),
                long_polls(base, claims, stop_at=stop_at, wait_s=wait_s, timings=timings, client=poller),
            )
        ticker.cancel()
    res["client_lag"] = lag
    res["per_second"] = per_second
    res["client_gc"] = pauses
    return res


class GcPauses:
    """This process's (the load generator's) garbage collector kept out of the measured phase: entering collects,
    freezes what the process holds (the set-up's objects, the clients) and turns automatic collections off; leaving
    turns them on again and unfreezes. With the collector on and the objects frozen, the generator still paused for
    a full collection of 20-27 ms once in a 30 s run (10 to 14 middle-generation passes of 2-3 ms besides), every
    request in flight timed that much slower. What the run leaves for the collector (its cyclic garbage) is
    reported: ``tracked`` is the number of objects the collector tracks, when the phase began and when it ended.
    Collections made anyway (an explicit ``gc.collect()``) are counted and timed."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.seconds = [0.0, 0.0, 0.0]
        self.longest = 0.0
        self.tracked = (0, 0)
        self.frozen = 0
        self._t = 0.0

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t = time.perf_counter()
            return
        dt = time.perf_counter() - self._t
        g = info["generation"]
        self.count[g] += 1
        self.seconds[g] += dt
        self.longest = max(self.longest, dt)

    def __enter__(self) -> GcPauses:
        gc.collect()
        gc.freeze()
        gc.disable()
        self.frozen = gc.get_freeze_count()
        self.tracked = (len(gc.get_objects()), 0)
        gc.callbacks.append(self._callback)
        return self

    def __exit__(self, *exc: object) -> None:
        gc.callbacks.remove(self._callback)
        self.tracked = (self.tracked[0], len(gc.get_objects()))
        gc.enable()
        gc.unfreeze()

    def __str__(self) -> str:
        made = sum(self.count)
        during = f"{made} made, longest {1000 * self.longest:.1f} ms" if made else "none"
        return (
            f"off during the run (collections: {during}); objects it tracks besides the "
            f"{self.frozen} frozen: {self.tracked[0]} at the start, {self.tracked[1]} at the end"
        )


async def loop_lag(
    stop_at: float,
    out: list[float],
    every: float = 0.05,
    timings: Timings | None = None,
    seconds: dict[int, dict[str, float]] | None = None,
) -> None:
    """How late this (the client's) event loop wakes up from a sleep of ``every`` seconds: a busy client measures
    its own delays as the server's. With ``timings`` and ``seconds``: per second of the run (``timings``' clock), the
    largest lag ("lag") and the shares of the machine's cores busy ("busy") and stolen by the host of this virtual
    machine ("steal", /proc/stat read once a second), to tell a slow second of the server's from one of the host's."""
    last_s, last_cpu = 0, machine_cpu_seconds()
    while time.monotonic() < stop_at:
        t = time.perf_counter()
        await asyncio.sleep(every)
        lag = time.perf_counter() - t - every
        out.append(lag)
        if timings is None or seconds is None:
            continue
        now_s = int(time.perf_counter() - timings.t0)
        row = seconds.setdefault(now_s, {"lag": 0.0})
        row["lag"] = max(row["lag"], lag)
        if now_s != last_s:
            cpu = machine_cpu_seconds()
            busy, idle, steal = (b - a for a, b in zip(last_cpu, cpu, strict=True))
            total = max(busy + idle + steal, 1e-9)
            seconds.setdefault(last_s, {"lag": 0.0}).update(busy=busy / total, steal=steal / total)
            last_s, last_cpu = now_s, cpu


@contextlib.contextmanager
def postgres_database(admin_url: str) -> Iterator[str]:
    """A fresh database on the PostgreSQL server of ``admin_url``, dropped afterwards; yields its URL."""
    from sqlalchemy import create_engine, text

    from server.core.db import drop_database

    name = f"prefstudy_load_{uuid.uuid4().hex[:8]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield admin_url.rsplit("/", 1)[0] + f"/{name}"
    finally:
        drop_database(admin, name)  # tried again while an autovacuum worker it cannot end is still in it
        admin.dispose()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--participants", type=int, default=50)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--pairs", type=int, default=100, help="pairs per participant's session with --think-s 0")
    p.add_argument(
        "--think-s",
        type=float,
        default=1.0,
        help="mean seconds a participant takes per pair (0 = as fast as the server answers, all pairs up front)",
    )
    p.add_argument("--ahead", type=int, default=20, help="unlabelled pairs each simulated worker keeps uploaded")
    p.add_argument("--chunk", type=int, default=10, help="pairs a simulated worker uploads at a time")
    add_segment_steps(p)
    p.add_argument(
        "--uploads",
        choices=("batch", "single"),
        default="batch",
        help="the simulated workers upload a chunk in one request (as trainer/study/client.py does), or pair by pair",
    )
    p.add_argument(
        "--participants-only",
        action="store_true",
        help="no workers' uploads and long-polls (every pair uploaded up front): the participants' load alone",
    )
    p.add_argument(
        "--client",
        choices=CLIENTS,
        default="light",
        help="the participants' HTTP client: light (LightClient: a tenth of httpx's CPU per request) or httpx",
    )
    p.add_argument("--explain", action="store_true", help="print the hot statements' query plans after the load")
    p.add_argument("--prefill", type=int, default=0, help="labels of another study put in the tables first")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="server processes on PostgreSQL (prefstudy serve --workers; SQLite is always served by one)",
    )
    p.add_argument("--databases", default="sqlite,postgres", help="comma-separated: sqlite, postgres (or postgresql)")
    p.add_argument("--profile", type=Path, help="record the server with py-spy into this directory")
    p.add_argument("--profile-gil", action="store_true", help="profile only threads holding the GIL (CPU time)")
    p.add_argument(
        "--postgres",
        default=os.environ.get("PREFSTUDY_TEST_POSTGRES", ""),
        help="admin URL of a PostgreSQL server (a fresh database is made for the run)",
    )
    args = p.parse_args()
    dbs = [{"postgresql": "postgres"}.get(d.strip(), d.strip()) for d in args.databases.split(",") if d.strip()]
    unknown = sorted(set(dbs) - {"sqlite", "postgres"})
    if unknown or not dbs:
        p.error(f"--databases takes sqlite and postgres (or postgresql), not {', '.join(unknown) or 'nothing'}")
    if "postgres" in dbs and not args.postgres:
        p.error("--databases postgres needs --postgres URL or PREFSTUDY_TEST_POSTGRES")
    if not 0 < args.chunk < args.ahead:
        p.error("--chunk must be at least 1 and smaller than --ahead")
    print(
        f"{args.participants} participants and their workers for {args.seconds:.0f} s on loopback, "
        f"{args.think_s:.1f} s per pair on average, tables pre-filled with {args.prefill} labels, the participants' "
        f"client: {args.client}",
        flush=True,
    )
    out = {}
    if "sqlite" in dbs:
        out["sqlite"] = load_one_database("SQLite", f"sqlite:///{tempfile.mkdtemp()}/load.db", args)
    if "postgres" in dbs and args.postgres:
        with postgres_database(args.postgres) as url:
            out["postgresql"] = load_one_database("PostgreSQL", url, args)
    for k, v in out.items():
        met = v["p99"] <= 25 and v["next_p99"] <= 25
        print(
            f"{k}: label p99 {v['p99']:.1f} ms, next p99 {v['next_p99']:.1f} ms, {v['cpu_ms_per_request']:.2f} ms "
            f"CPU per request (load generator {v['client_cpu_ms_per_request']:.2f} ms) "
            f"(target <= 25 ms: {'met' if met else 'missed'})"
        )
    if "postgresql" in out and "sqlite" in out:
        print(f"throughput ratio PostgreSQL / SQLite: {out['postgresql']['rate'] / out['sqlite']['rate']:.2f}")
    print("label p99 ms: " + " ".join(f"{k}={v['p99']:.1f}" for k, v in out.items()), flush=True)


if __name__ == "__main__":
    main()
