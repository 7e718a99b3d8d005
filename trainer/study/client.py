"""HTTP client of the study server's trainer API (the trainer and the server share only this API).

Every call retries connection failures and 5xx answers with backoff for up to ``retry_s`` seconds, so a worker
rides out a server restart; 4xx answers raise :class:`ApiError` at once.
"""

from __future__ import annotations

import base64
import json
import logging
import time
from pathlib import Path
from typing import Any

import httpx

log = logging.getLogger(__name__)
BATCH_PAIRS = 50
"""Most pairs :meth:`RunClient.add_pairs` sends in one request (the server takes up to 100)."""
BATCH_BYTES = 950_000
"""Most bytes of JSON body it sends in one request (the server takes bodies up to 16 MB). Kept under 1 MB for two
reasons: one request is one write transaction on the server, which holds SQLite's only writer lock while it stores
the chunk's archives (a participant's label waits behind it), and ~1 MB is ~25 Meta-World pairs, enough to pay for
the request's fixed cost; and a server from before the batch upload refuses any body over 1,000,000 bytes on a path
it does not know with a 413 before it routes it, where a small chunk gets the 404 that tells the client to fall
back. A single pair larger than this goes alone."""
OLDER_SERVER_413 = "request body larger than 1000000 bytes"
"""What a server from before the batch upload answers (413) to a body over 1 MB on the batch path, which it does
not know (a current server names the batch in its 413)."""


class ApiError(RuntimeError):
    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"{status}: {detail}")
        self.status, self.detail = status, detail


class RunLost(ApiError):
    """The run's token no longer holds it (another worker claimed it after our lease expired)."""


def _detail(r: httpx.Response) -> str:
    try:
        return str(r.json().get("detail", r.text))
    except ValueError:
        return r.text


def _request(http: httpx.Client, method: str, url: str, retry_s: float, **kw: Any) -> httpx.Response:
    deadline, delay = time.monotonic() + retry_s, 0.2
    while True:
        try:
            r = http.request(method, url, **kw)
        except (httpx.TransportError, httpx.TimeoutException):
            if time.monotonic() > deadline:
                raise
        else:
            if r.status_code < 500:
                if r.status_code == 403 and "/api/trainer/runs/" in url:
                    # the run's token no longer holds it (the server answers a superseded, foreign or wrong token
                    # alike, so as not to tell which runs exist)
                    raise RunLost(r.status_code, _detail(r))
                if r.status_code == 409 and "token no longer writes" in r.text:
                    raise RunLost(r.status_code, _detail(r))  # the run has ended (finished, cancelled)
                if r.status_code >= 400:
                    raise ApiError(r.status_code, _detail(r))
                return r
            if time.monotonic() > deadline:
                raise ApiError(r.status_code, r.text)
        time.sleep(delay)
        delay = min(delay * 2, 2.0)


class TrainerClient:
    """Worker-level calls (authenticated by the worker token)."""

    def __init__(self, server: str, worker_token: str, retry_s: float = 120.0, timeout_s: float = 60.0) -> None:
        self.server, self.retry_s = server.rstrip("/"), retry_s
        self.http = httpx.Client(base_url=self.server, timeout=timeout_s)
        self._auth = {"Authorization": f"Bearer {worker_token}"}

    def claim(self, worker_id: str) -> dict[str, Any] | None:
        r = _request(
            self.http, "POST", "/api/trainer/claim", self.retry_s, json={"worker_id": worker_id}, headers=self._auth
        )
        return None if r.status_code == 204 else r.json()

    def run(self, run_id: int, token: str) -> RunClient:
        return RunClient(self, run_id, token)

    def close(self) -> None:
        self.http.close()


class RunClient:
    """Calls for one claimed run (authenticated by the run's token)."""

    def __init__(self, parent: TrainerClient, run_id: int, token: str) -> None:
        self.p, self.run_id = parent, run_id
        self._auth = {"Authorization": f"Bearer {token}"}
        self._base = f"/api/trainer/runs/{run_id}"
        self._warned_no_segments = False
        self._no_batches = False

    def _call(self, method: str, path: str, headers: dict[str, str] | None = None, **kw: Any) -> httpx.Response:
        h = {**self._auth, **(headers or {})}
        return _request(self.p.http, method, self._base + path, self.p.retry_s, headers=h, **kw)

    def heartbeat(self, progress: dict[str, Any]) -> dict[str, Any]:
        return self._call("POST", "/heartbeat", json=progress).json()

    def put_clip(self, path: Path, sha256: str) -> None:
        self._call("PUT", f"/clips/{sha256}", content=Path(path).read_bytes(), headers={"content-type": "video/mp4"})

    def create_session(
        self, index: int, step: int, size: int, render: dict[str, Any] | None = None, margin: float | None = None
    ) -> dict[str, Any]:
        body: dict[str, Any] = {"index": index, "step": step, "size": size}
        if render is not None:
            body["render"] = render  # the render settings of the session's clips
        if margin is not None:
            body["margin"] = margin  # the trainer's feedback margin (a fitted teacher's skip/equal scale)
        return self._call("POST", "/sessions", json=body).json()

    def add_pair(self, index: int, pair: dict[str, Any]) -> None:
        self._call("POST", f"/sessions/{index}/pairs", json=pair)

    def add_pairs(self, index: int, pairs: list[tuple[dict[str, Any], bytes | None]]) -> None:
        """Upload pairs, each with its segment arrays (an ``np.savez_compressed`` archive, or None), in as few requests
        as the batch limits allow (:data:`BATCH_PAIRS`, :data:`BATCH_BYTES`): one token check and one write
        transaction on the server per request instead of two requests per pair. Each request is all or nothing and
        idempotent, so a retry after a lost answer stores nothing twice. A server from before the batch upload (a
        plain 404 "Not Found", or its 413 for a body over 1 MB on a path it does not know) gets the pairs one by one
        (:meth:`put_segments` then :meth:`add_pair`)."""
        batch: list[dict[str, Any]] = []
        size = len(b'{"pairs": []}')
        for pair, body in pairs:
            item = {**pair, "segments": None if body is None else base64.b64encode(body).decode("ascii")}
            n = len(json.dumps(item).encode()) + 2  # and the ", " before it
            if batch and (len(batch) >= BATCH_PAIRS or size + n > BATCH_BYTES):
                self._send_pairs(index, batch)
                batch, size = [], len(b'{"pairs": []}')
            batch.append(item)
            size += n
        if batch:
            self._send_pairs(index, batch)

    def _send_pairs(self, index: int, batch: list[dict[str, Any]]) -> None:
        if not self._no_batches:
            try:
                body = json.dumps({"pairs": batch}).encode()  # the size add_pairs counted
                self._call(
                    "POST", f"/sessions/{index}/pairs/batch", content=body, headers={"content-type": "application/json"}
                )
                return
            except ApiError as e:
                older = (e.status, e.detail) in (
                    (404, "Not Found"),
                    (405, "Method Not Allowed"),
                    (413, OLDER_SERVER_413),
                )
                if not older:
                    raise
                self._no_batches = True
                log.warning("the server takes no batches of pairs (an older server): pairs go up one by one")
        for item in batch:
            pair = {k: v for k, v in item.items() if k != "segments"}
            if item["segments"] is not None:
                segments = base64.b64decode(item["segments"])
                self.put_segments(index, pair["position"], pair["segment0"], pair["segment1"], segments)
            self.add_pair(index, pair)

    def put_segments(self, index: int, position: int, segment0: str, segment1: str, body: bytes) -> bool:
        """Upload the arrays of a pair's two segments (an ``np.savez_compressed`` archive) before the pair itself;
        idempotent. A server from before the segment upload has no such route (a plain 404 "Not Found"): the
        worker goes on without it, with a warning once (a release of that study has no arrays); False then."""
        try:
            self._call(
                "PUT",
                f"/sessions/{index}/pairs/{position}/segments",
                params={"segment0": segment0, "segment1": segment1},
                content=body,
                headers={"content-type": "application/octet-stream"},
            )
        except ApiError as e:
            if e.status != 404 or e.detail != "Not Found":
                raise
            if not self._warned_no_segments:
                self._warned_no_segments = True
                log.warning("the server takes no segment uploads (an older server): pairs go up without their arrays")
            return False
        return True

    def add_behaviour(self, index: int, clips: list[str], success: list[float]) -> None:
        self._call("POST", f"/sessions/{index}/behaviour", json={"clips": clips, "success": success})

    def session_labels(self, index: int, wait_s: float) -> dict[str, Any]:
        return self._call("GET", f"/sessions/{index}/labels", params={"wait": wait_s}).json()

    def session_trained(self, index: int, *, loop: str, asked_step: int, answered_step: int, trained_step: int) -> None:
        """Record that the session's labels have been learned from, and at which env steps it was asked, answered
        and trained on."""
        body = {"loop": loop, "asked_step": asked_step, "answered_step": answered_step, "trained_step": trained_step}
        self._call("POST", f"/sessions/{index}/trained", json=body)

    def post_metric(self, step: int, feedback_used: int, success_rate: float, values: dict[str, Any]) -> None:
        self._call(
            "POST",
            "/metrics",
            json={"step": step, "feedback_used": feedback_used, "success_rate": success_rate, "values": values},
        )

    def finish(
        self, reason: str, failed: bool = False, step: int | None = None, feedback_used: int | None = None
    ) -> None:
        self._call(
            "POST", "/finish", json={"reason": reason, "failed": failed, "step": step, "feedback_used": feedback_used}
        )
