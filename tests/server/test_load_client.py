"""The load bench's participant client (bench/server_load.py: LightClient), against a real `prefstudy serve` on
loopback: it gets the answers httpx gets (status, JSON, the Server-Timing header), refusals included, and opens its
connection again when it was closed under it."""

from __future__ import annotations

import asyncio
import sys

import httpx

from tests.server.conftest import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import server_load


def test_the_light_client_gets_what_httpx_gets(tmp_path):
    async def run(base: str) -> None:
        claims = await server_load.setup(base, 2, 3, size=3)
        cookies = claims[0]["cookies"]
        light = server_load.LightClient(base, cookies)
        async with httpx.AsyncClient(base_url=base, cookies=cookies) as hx:

            async def both(method: str, path: str, body: object = None) -> tuple[int, object]:
                a = await light.request(method, path, body)
                b = await hx.request(method, path, json=body)
                assert (a.status_code, a.json()) == (b.status_code, b.json()), (method, path, body)
                assert ("server-timing" in a.headers) == ("server-timing" in b.headers)
                assert a.headers["content-type"] == b.headers["content-type"]
                return a.status_code, a.json()

            code, view = await both("GET", "/api/me/next")
            assert code == 200 and view["state"] == "query"
            q = view["query"]["query_id"]
            first = await light.post("/api/me/labels", json={"query_id": q, "choice": "left", "response_ms": 9})
            assert first.status_code == 201 and first.json()["query_id"] == q
            code, ack = await both("POST", "/api/me/labels", {"query_id": q, "choice": "left", "response_ms": 9})
            assert code == 200 and ack["duplicate"] is True
            assert (await both("POST", "/api/me/labels", {"query_id": q}))[0] == 422
            assert (await both("POST", "/api/me/labels", {"query_id": q, "choice": "right", "response_ms": 9}))[
                0] == 409  # fmt: skip
            assert (await both("GET", "/api/me/next"))[1]["labels_given"] == 1
            assert light.writer is not None
            light.writer.transport.abort()  # the connection closed under it: opened again for the next request
            again = await light.get("/api/me/next")
            assert again.status_code == 200 and again.json()["labels_given"] == 1
        await light.aclose()
        anonymous = server_load.LightClient(base, {})
        assert (await anonymous.get("/api/me/next")).status_code == 401
        await anonymous.aclose()

    with server_load.serve(f"sqlite:///{tmp_path / 'load.db'}") as (base, _server):
        asyncio.run(run(base))
