"""The participant pages in a real browser: Debian's Chromium, headless, driven by Playwright, against a real server
(uvicorn in a thread, SQLite). The test plays the trainer over the trainer HTTP API (claim, sessions, real small mp4
clips, pairs, behaviour clips, labels), so no RL training runs. Screenshots of every page go to
tests/e2e/artifacts/; with PREFSTUDY_UPDATE_SCREENSHOTS=1 they are also copied to docs/screenshots/."""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from sqlalchemy import func, select

from server.core.all_models import Label, Participant, QueryPair, Run
from server.core.settings import Settings
from server.main import create_app
from tests.server.conftest import study_body

sync_api = pytest.importorskip("playwright.sync_api")
uvicorn = pytest.importorskip("uvicorn")

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "tests" / "e2e" / "artifacts"
DOCS_SHOTS = ROOT / "docs" / "screenshots"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
ADMIN = {"Authorization": "Bearer test-admin"}
WORKER = {"Authorization": "Bearer test-worker"}
CONSENT = (
    "Please read the following information about our study before proceeding:\n\n"
    "- **IRB Approval:** This study has been approved by the Institutional Review Board.\n"
    "- **Contact Information:** questions go to the research team.\n"
    "- **Remuneration Details:** a gift card upon completion.\n"
    "- **Brief Description of Task:** given two videos, choose the one you prefer.\n\n"
    "Markup is shown as text: <script>window.injected = 1</script>"
)
TASK = (
    "Quadruped has raised right-front leg\n\n"
    "The robot should lift its **right-front leg** into the air and hold it there."
)

pytestmark = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # the db_url fixture, SQLite only


# ------------------------------------------------------------------ fixtures: clips, server, browser


def make_clip(colour: tuple[int, int, int], seed: int, size: int = 96, frames: int = 16) -> bytes:
    """A real H.264 mp4: a white square moving across a solid background."""
    import imageio_ffmpeg

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "clip.mp4"
        w = imageio_ffmpeg.write_frames(
            str(path),
            (size, size),
            fps=16,
            codec="libx264",
            macro_block_size=16,
            output_params=["-movflags", "+faststart"],
            ffmpeg_log_level="error",
        )
        w.send(None)
        for t in range(frames):
            img = np.empty((size, size, 3), np.uint8)
            img[:] = colour
            x = (seed * 7 + t * 4) % (size - 24)
            img[36:60, x : x + 24] = 255
            w.send(img)
        w.close()
        return path.read_bytes()


@pytest.fixture(scope="module")
def clips() -> list[bytes]:
    colours = [
        (200, 60, 60),
        (60, 140, 220),
        (70, 170, 90),
        (220, 170, 40),
        (150, 80, 200),
        (40, 170, 170),
        (120, 120, 120),
        (230, 110, 160),
    ]
    return [make_clip(c, i) for i, c in enumerate(colours)]


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing: .ci/run installs Debian's chromium")
        pytest.skip(f"{CHROMIUM} is missing (apt-get install chromium)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Live:
    def __init__(self, app, base: str):
        self.app, self.base = app, base
        self.http = httpx.Client(base_url=base, timeout=15)

    def count(self, model, *where) -> int:
        with self.app.state.sessionmaker() as s:
            return s.scalar(select(func.count()).select_from(model).where(*where)) or 0

    def labels(self) -> list[tuple[int, int, str, int, str | None]]:
        """(query id, position, choice, response_ms, goal_answer) of every stored label, in query order."""
        with self.app.state.sessionmaker() as s:
            rows = s.execute(
                select(Label, QueryPair).join(QueryPair, QueryPair.id == Label.query_id).order_by(QueryPair.id)
            ).all()
            return [(lab.query_id, qp.position, lab.choice, lab.response_ms, lab.goal_answer) for lab, qp in rows]


@contextlib.contextmanager
def live_server(db_url: str, tmp_path, **study) -> Iterator[Live]:
    """A real server (uvicorn in a thread, 127.0.0.1, a free port) on ``db_url`` with one study made of
    ``study_body(**study)`` (the study's completion URL may use ``{base}``, the server's address)."""
    settings = Settings(
        database_url=db_url,
        data_dir=tmp_path / "data",
        admin_token="test-admin",
        worker_token="test-worker",
        secret_key="test-secret",
        long_poll_seconds=2.0,
    )
    app = create_app(settings)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the server did not start"
        time.sleep(0.05)
    lv = Live(app, f"http://127.0.0.1:{port}")
    try:
        if "completion_url" in study:
            study["completion_url"] = study["completion_url"].format(base=lv.base)
        r = lv.http.post("/api/admin/studies", headers=ADMIN, json=study_body(**study))
        assert r.status_code == 201, r.text
        yield lv
    finally:
        lv.http.close()
        server.should_exit = True
        thread.join(10)
        sock.close()


@pytest.fixture
def live(db_url, tmp_path) -> Iterator[Live]:
    with live_server(
        db_url,
        tmp_path,
        title="Quadruped study",
        queries_per_session=3,
        feedback_budget=60,
        consent_text=CONSENT,
        task_text=TASK,
        allowed_answers=["left", "right", "equal", "cant_tell"],
        completion_url="{base}/healthz?cc=C0MPLETE",
    ) as lv:
        yield lv


class Trainer:
    """The trainer's part, over the trainer HTTP API."""

    def __init__(self, live: Live, clips: list[bytes]):
        self.http, self.clips = live.http, clips
        r = self.http.post("/api/trainer/claim", json={"worker_id": "browser-test"}, headers=WORKER)
        assert r.status_code == 200, r.text
        self.run_id, self.h = r.json()["run_id"], {"Authorization": f"Bearer {r.json()['token']}"}
        self.url = f"/api/trainer/runs/{self.run_id}"

    def progress(self, **p) -> None:
        assert self.http.post(f"{self.url}/heartbeat", json=p, headers=self.h).status_code == 200

    def clip(self, k: int) -> str:
        body = self.clips[k % len(self.clips)]
        sha = hashlib.sha256(body).hexdigest()
        r = self.http.put(f"{self.url}/clips/{sha}", content=body, headers=self.h)
        assert r.status_code == 204, r.text
        return sha

    def session(self, index: int, size: int) -> None:
        r = self.http.post(
            f"{self.url}/sessions", json={"index": index, "step": 1000 * (index + 1), "size": size}, headers=self.h
        )
        assert r.status_code in (200, 201), r.text
        for pos in range(size):
            a, b = self.clip(2 * pos + index), self.clip(2 * pos + index + 1)
            r = self.http.post(
                f"{self.url}/sessions/{index}/pairs",
                headers=self.h,
                json={
                    "position": pos,
                    "segment0": f"s{index}a{pos}",
                    "segment1": f"s{index}b{pos}",
                    "clip0": a,
                    "clip1": b,
                    "true_return0": 1.0,
                    "true_return1": 2.0,
                },
            )
            assert r.status_code == 204, r.text
        shas = [self.clip(6 + index), self.clip(7 + index)]
        assert (
            self.http.post(f"{self.url}/sessions/{index}/behaviour", json={"clips": shas}, headers=self.h).status_code
            == 204
        )

    def session_labels(self, index: int) -> dict:
        r = self.http.get(f"{self.url}/sessions/{index}/labels", params={"wait": 2}, headers=self.h)
        assert r.status_code == 200, r.text
        return r.json()


# ------------------------------------------------------------------ helpers


def shot(page, name: str) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(path))
    if os.environ.get("PREFSTUDY_UPDATE_SCREENSHOTS"):
        DOCS_SHOTS.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, DOCS_SHOTS / f"{name}.png")


def tab_to(page, element_id: str, limit: int = 15) -> None:
    """Move the focus with the Tab key alone, and check that the focus is visible."""
    for _ in range(limit):
        if page.evaluate("document.activeElement && document.activeElement.id") == element_id:
            assert page.evaluate("getComputedStyle(document.activeElement).outlineStyle") == "solid"
            return
        page.keyboard.press("Tab")
    raise AssertionError(f"Tab never reached #{element_id}")


def ready_pair(page, not_query: int | None = None) -> int:
    """Wait until a pair is shown with both clips ready; returns its query id."""
    cond = "document.body.dataset.screen === 'label' && document.body.dataset.ready === 'true'"
    if not_query is not None:
        cond += f" && document.body.dataset.queryId !== '{not_query}'"
    page.wait_for_function(cond, timeout=15000)
    page.wait_for_function("[...document.querySelectorAll('#pair video')].every(v => v.readyState >= 2)")
    return int(page.evaluate("document.body.dataset.queryId"))


def fits(page) -> None:
    """Nothing to scroll to at this window size."""
    assert page.evaluate("document.documentElement.scrollHeight <= window.innerHeight + 1"), "the page scrolls"


def pause_like_a_person(page) -> None:
    page.wait_for_timeout(250)  # so a response time is clearly > 0 and measured from the clips being shown


# ------------------------------------------------------------------ the participant's whole way through


def test_participant_labels_two_sessions_with_the_keyboard(browser, live, clips):
    t_start = time.monotonic()
    ctx = browser.new_context(viewport={"width": 1280, "height": 720})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    clip_requests: list[str] = []
    page.on("request", lambda r: clip_requests.append(r.url) if "/api/clips/" in r.url else None)

    # without an id: a page asking for one
    page.goto(f"{live.base}/study/demo")
    assert page.locator("body").get_attribute("data-page") == "ask-id"
    assert page.get_by_label("Participant ID").is_visible()
    shot(page, "00-ask-id")

    # from Prolific: consent, rendered safely
    page.goto(f"{live.base}/study/demo?PROLIFIC_PID=prolific-1&STUDY_ID=st-1&SESSION_ID=se-1")
    assert page.locator("body").get_attribute("data-page") == "consent"
    text = page.locator("#consent-text")
    assert "<script>window.injected = 1</script>" in text.inner_text()
    assert text.locator("strong").first.inner_text() == "IRB Approval:"
    assert page.evaluate("window.injected") is None
    shot(page, "01-consent")
    assert live.count(Run) == 0
    tab_to(page, "agree")
    page.keyboard.press("Enter")

    # the task and how-to; one run now
    page.wait_for_selector("body[data-page=task]")
    assert "Quadruped has raised right-front leg" in page.locator("#task-text").inner_text()
    assert live.count(Run) == 1
    shot(page, "02-task")
    page.wait_for_function("document.activeElement && document.activeElement.id === 'start'")  # autofocus
    page.keyboard.press("Enter")

    # waiting for the trainer: the progress it reports
    page.wait_for_selector("body[data-screen=wait]")
    trainer = Trainer(live, clips)
    trainer.progress(phase="pretraining", step=1200, total_steps=3000, feedback_used=0, next_session_in_s=25)
    page.wait_for_function("document.getElementById('meter-text').textContent.includes('40%')", timeout=5000)
    assert "30 seconds" in page.locator("#wait-eta").inner_text()
    page.wait_for_timeout(700)  # the bar's animation
    shot(page, "03-waiting")

    # session 0 is uploaded: the page moves on by itself
    trainer.session(0, 3)
    q0 = ready_pair(page)
    assert page.locator("#pair-pos").inner_text() == "Pair 1 of 3 in this session"
    fits(page)
    shot(page, "04-labelling")
    page.set_viewport_size({"width": 1024, "height": 600})  # a small laptop screen
    fits(page)
    shot(page, "04-labelling-1024x600")
    page.set_viewport_size({"width": 1280, "height": 720})

    # a held Left key: one label, also once the next pair is on screen (pressed once the next pair is prefetched;
    # pairs arrive one by one, so the page looks ahead until the next one is there)
    page.wait_for_function(f"document.body.dataset.prefetched && document.body.dataset.prefetched !== '{q0}'")
    pause_like_a_person(page)
    page.keyboard.down("ArrowLeft")
    q1 = ready_pair(page, not_query=q0)
    page.keyboard.down("ArrowLeft")  # auto-repeat (event.repeat) while the next pair is shown
    page.keyboard.down("ArrowLeft")
    page.wait_for_timeout(300)
    page.keyboard.up("ArrowLeft")
    assert int(page.evaluate("document.body.dataset.queryId")) == q1
    assert [(q, c) for q, _, c, _, _ in live.labels()] == [(q0, "left")]
    swap = page.evaluate("window.prefstudy.timings[0]")
    assert swap["query_id"] == q1 and swap["prefetched"], swap
    assert swap["ack_to_shown_ms"] < 100, swap  # the next pair was prefetched: shown at once

    # a reload in the middle of the session: the same pair again, the count kept
    page.reload()
    assert ready_pair(page) == q1
    assert page.locator("#pair-pos").inner_text() == "Pair 2 of 3 in this session"
    assert page.locator("#labels-given").inner_text() == "1 answer given so far"
    assert len(live.labels()) == 1

    # pressed twice before the first answer is acknowledged: one label
    pause_like_a_person(page)
    page.evaluate("""() => {
        for (const type of ['keydown', 'keyup', 'keydown', 'keyup'])
            document.dispatchEvent(new KeyboardEvent(type, {key: 'ArrowRight', code: 'ArrowRight', bubbles: true}));
    }""")
    q2 = ready_pair(page, not_query=q1)
    page.wait_for_timeout(200)
    assert [(q, c) for q, _, c, _, _ in live.labels()] == [(q0, "left"), (q1, "right")]

    # the same participant in another browser (any tab), with the ids of the first entry: the same pair, no second
    # run; the Prolific id alone (someone who knows it) gets a page in words and changes nothing
    other = browser.new_context(viewport={"width": 1280, "height": 720})
    op = other.new_page()
    r = op.goto(f"{live.base}/study/demo?PROLIFIC_PID=prolific-1")
    assert r.status == 403 and "already entered this study" in op.locator("main").inner_text()
    op.goto(f"{live.base}/study/demo?PROLIFIC_PID=prolific-1&STUDY_ID=st-1&SESSION_ID=se-1")
    assert ready_pair(op) == q2
    other.close()
    assert live.count(Run) == 1 and live.count(Participant) == 1

    # the last pair of the session asks the goal question
    pause_like_a_person(page)
    page.keyboard.press("ArrowRight")
    page.wait_for_selector("#goal:not([hidden])")
    assert page.locator("#goal-side").inner_text() == "right"
    fits(page)
    shot(page, "05-goal-question")
    assert len(live.labels()) == 2  # nothing is sent before the goal answer
    page.keyboard.press("1")

    # end of the session: the agent's recent behaviour, then continue
    page.wait_for_selector("body[data-screen=end]")
    page.wait_for_function(
        "[...document.querySelectorAll('#behaviour video')].length === 2 && "
        "[...document.querySelectorAll('#behaviour video')].every(v => v.readyState >= 2)"
    )
    fits(page)
    shot(page, "06-session-end")
    done = trainer.session_labels(0)
    assert done["complete"] and [lab["choice"] for lab in done["labels"]] == ["left", "right", "right"]
    page.wait_for_timeout(450)
    assert page.evaluate("document.activeElement.id") == "btn-continue"
    page.keyboard.press("c")
    page.wait_for_selector("body[data-screen=wait]")
    trainer.progress(phase="training", step=2400, total_steps=3000, feedback_used=3, next_session_in_s=150)
    page.wait_for_function("document.getElementById('meter-text').textContent.includes('80%')", timeout=5000)
    assert "3 minutes" in page.locator("#wait-eta").inner_text()
    page.wait_for_timeout(700)
    shot(page, "07-waiting-between-sessions")

    # session 1: equally good, an API error shown in words and retried, can't tell, then the goal question
    trainer.session(1, 3)
    q3 = ready_pair(page, not_query=q2)
    assert page.locator("#pair-pos").inner_text() == "Pair 1 of 3 in this session"
    assert page.locator("#labels-given").inner_text() == "3 answers given so far"
    pause_like_a_person(page)
    page.keyboard.press("ArrowDown")
    q4 = ready_pair(page, not_query=q3)

    failed = []

    def fail_once(route):
        if not failed:
            failed.append(1)
            route.fulfill(status=503, content_type="application/json", body='{"detail": "the database is busy"}')
        else:
            route.continue_()

    page.route("**/api/me/labels", fail_once)
    pause_like_a_person(page)
    page.keyboard.press("ArrowUp")
    page.wait_for_selector("#notice:not([hidden])")
    assert "Your answer was not saved: the database is busy." in page.locator("#notice-text").inner_text()
    assert int(page.evaluate("document.body.dataset.queryId")) == q4 and len(live.labels()) == 4
    shot(page, "08-api-error")
    page.locator("#notice-retry").focus()
    page.keyboard.press("Enter")
    q5 = ready_pair(page, not_query=q4)
    page.unroute("**/api/me/labels")
    assert page.locator("#notice").is_hidden()

    pause_like_a_person(page)
    page.keyboard.press("ArrowLeft")
    page.wait_for_selector("#goal:not([hidden])")
    page.keyboard.press("Escape")  # take it back
    page.wait_for_selector("#goal", state="hidden")
    page.keyboard.press("ArrowRight")
    page.wait_for_selector("#goal:not([hidden])")
    page.keyboard.press("2")

    # training is complete: the completion page, then the completion URL
    page.wait_for_selector("body[data-screen=end]")
    page.wait_for_timeout(450)
    page.keyboard.press("t")
    page.wait_for_selector("body[data-page=completion]")
    assert page.locator("#labels-total").inner_text() == "6"
    assert page.locator("#completion-link").get_attribute("href") == f"{live.base}/healthz?cc=C0MPLETE"
    shot(page, "09-completion")
    page.wait_for_url(f"{live.base}/healthz?cc=C0MPLETE", timeout=10000)

    # exactly those labels, with their response times and goal answers
    got = live.labels()
    assert [(q, pos, c, g) for q, pos, c, _, g in got] == [
        (q0, 0, "left", None),
        (q1, 1, "right", None),
        (q2, 2, "right", "close"),
        (q3, 0, "equal", None),
        (q4, 1, "cant_tell", None),
        (q5, 2, "right", "far"),
    ]
    assert all(200 <= rt < 30000 for *_, rt, _ in got), got
    with live.app.state.sessionmaker() as s:
        p = s.scalar(select(Participant))
        assert p.external_id == "prolific-1" and p.prolific_study_id == "st-1" and p.prolific_session_id == "se-1"
        assert p.finish_reason == "complete"
        assert s.scalar(select(Run)).status == "finished"
    assert trainer.session_labels(1)["participant_finished"]
    assert not errors, errors
    # the page fetched every clip (pairs and behaviour) by the signed URL its view gave (no cookie check, no
    # database lookup on the server)
    assert clip_requests and all("&s=" in u for u in clip_requests), clip_requests
    ctx.close()
    print(f"browser scenario took {time.monotonic() - t_start:.1f} s; swap to a prefetched pair: {swap}")


def test_declined_consent_creates_no_run(browser, live):
    ctx = browser.new_context(viewport={"width": 1280, "height": 720})
    page = ctx.new_page()
    page.goto(f"{live.base}/study/demo?PROLIFIC_PID=no-thanks")
    tab_to(page, "decline")
    page.keyboard.press("Enter")
    page.wait_for_selector("body[data-page=declined]")
    assert "no study data will be collected" in page.locator("main").inner_text()
    shot(page, "10-declined")
    page.reload()
    assert page.locator("body").get_attribute("data-page") == "declined"
    page.goto(f"{live.base}/study/demo/task")
    assert page.locator("body").get_attribute("data-page") == "declined"
    with live.app.state.sessionmaker() as s:
        p = s.scalar(select(Participant).where(Participant.external_id == "no-thanks"))
        assert p.declined_at is not None and p.consent_at is None
    assert live.count(Run) == 0
    ctx.close()


def test_pages_explain_problems_in_words(browser, live):
    ctx = browser.new_context(viewport={"width": 1280, "height": 720})
    page = ctx.new_page()
    r = page.goto(f"{live.base}/study/no-such-study?PROLIFIC_PID=x")
    assert r.status == 404 and "No study 'no-such-study'." in page.locator("main").inner_text()
    r = page.goto(f"{live.base}/study/demo?pid={'x' * 200}")
    assert r.status == 422 and "too long" in page.locator("main").inner_text()
    # typing a pid into the form enters the study
    page.goto(f"{live.base}/study/demo")
    page.wait_for_function("document.activeElement && document.activeElement.id === 'pid'")  # autofocus
    page.keyboard.type("typed-pid")
    page.keyboard.press("Enter")
    page.wait_for_selector("body[data-page=consent]")
    assert page.locator(".who code").inner_text() == "typed-pid"
    # a link for another id asks first: staying keeps this browser's participant, switching is a button press
    page.goto(f"{live.base}/study/demo?pid=someone-else")
    assert page.locator("body").get_attribute("data-page") == "switch"
    shot(page, "11-switch")
    page.locator("#stay").click()
    page.wait_for_selector("body[data-page=consent]")
    assert page.locator(".who code").inner_text() == "typed-pid"
    page.goto(f"{live.base}/study/demo?pid=someone-else")
    page.locator("#switch").click()
    page.wait_for_selector("body[data-page=consent]")
    assert page.locator(".who code").inner_text() == "someone-else"
    # the consent form of a participant whose cookie is gone
    ctx.clear_cookies()
    page.locator("#agree").click()
    assert page.locator("body").get_attribute("data-page") == "ask-id"
    assert "session was not found" in page.locator("main").inner_text()
    assert live.count(Run) == 0
    ctx.close()


def test_waiting_page_shows_the_place_in_line_when_no_worker_is_free(browser, live):
    """More participants than free workers: each one's waiting page says where they stand in line."""
    contexts, pages = [], []
    for i in range(2):
        ctx = browser.new_context(viewport={"width": 1280, "height": 720})
        page = ctx.new_page()
        page.goto(f"{live.base}/study/demo?PROLIFIC_PID=queued-{i}&STUDY_ID=st&SESSION_ID=se-{i}")
        tab_to(page, "agree")
        page.keyboard.press("Enter")
        page.wait_for_selector("body[data-page=task]")
        page.wait_for_function("document.activeElement && document.activeElement.id === 'start'")
        page.keyboard.press("Enter")
        page.wait_for_selector("body[data-screen=wait]")
        contexts.append(ctx)
        pages.append(page)
    pages[0].wait_for_function("document.getElementById('wait-phase').textContent.includes('next in line')")
    pages[1].wait_for_function("document.getElementById('wait-phase').textContent.includes('number 2 in line')")
    shot(pages[1], "12-queued")
    for ctx in contexts:
        ctx.close()
