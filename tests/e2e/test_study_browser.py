"""The study design in a real browser (Debian's Chromium, headless, Playwright) against a real server: an answer key
before both clips played through once is ignored with a visible hint, and counts after; the comprehension check
after the instructions (passed, and failed: screened out); each Prolific outcome's completion redirect with its own
code (completed, stopped early with labels, screened out by consent or by the check, technical failure).
The trainer is played over the trainer HTTP API with real small mp4 clips (tests/e2e/test_browser.py's fixtures)."""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest

from server.core.all_models import ControlPair, Label, Participant, Run
from tests.e2e.test_browser import ADMIN, WORKER, Live, Trainer, browser, clips, live_server, ready_pair, shot  # noqa: F401
from tests.server.conftest import study_body

uvicorn = pytest.importorskip("uvicorn")
pytestmark = pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)

CODES = {"completed": "CDONE1", "stopped": "CSTOP2", "screened_out": "CSCRN3", "technical": "CTECH4"}
CHECK = {
    "question": "Which key do you press when you prefer the video on the right?",
    "options": ["The left arrow key", "The right arrow key", "The space bar"],
    "answer": "The right arrow key",
}


@pytest.fixture
def live(db_url, tmp_path) -> Iterator[Live]:
    with live_server(
        db_url,
        tmp_path,
        queries_per_session=2,
        feedback_budget=20,
        watch_before_answer=True,
        comprehension=CHECK,
        outcome_codes=CODES,
        completion_url="{base}/healthz",
        wording={"question": "Which robot gets closer to the goal?", "watch_hint": "Watch both videos first."},
    ) as lv:
        yield lv


def arrive(browser, live: Live, pid: str, agree: bool = True, slug: str = "demo"):  # noqa: F811
    ctx = browser.new_context(viewport={"width": 1280, "height": 720})
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{live.base}/study/{slug}?PROLIFIC_PID={pid}&STUDY_ID=st&SESSION_ID=se-{pid}")
    assert page.locator("body").get_attribute("data-page") == "consent"
    page.click("#agree" if agree else "#decline")
    if agree:
        page.wait_for_selector("body[data-page=task]")
        page.click("#start")
    return page, errors


def pass_check(page) -> None:
    page.wait_for_selector("body[data-screen=check]")
    assert page.locator("#check-question").inner_text() == CHECK["question"]
    assert page.locator("#check-options button").all_inner_texts() == CHECK["options"]
    page.get_by_role("button", name="The right arrow key").click()
    # passed: the participant's run exists only now (a worker can claim it once the page has moved on)
    page.wait_for_function("document.body.dataset.screen !== 'check'")


def cc_of(page) -> str:
    href = page.locator("#completion-link").get_attribute("href")
    assert href is not None and href.startswith(f"{page.url.split('/study')[0]}/healthz?cc=")
    return href.rsplit("cc=", 1)[1]


def test_an_early_key_is_ignored_with_a_hint_and_counts_once_both_clips_played(browser, live, clips):  # noqa: F811
    page, errors = arrive(browser, live, "watcher")
    pass_check(page)
    shot(page, "20-comprehension")
    trainer = Trainer(live, clips)
    trainer.session(0, 2)
    q0 = ready_pair(page)
    assert page.locator("#question").inner_text() == "Which robot gets closer to the goal?"
    hint = page.locator("#watch-hint")
    assert hint.is_visible() and hint.inner_text() == "Watch both videos first."
    # at once, before the 1 s clips have played through: the key is ignored, the hint stands out
    page.keyboard.press("ArrowLeft")
    page.wait_for_selector("#watch-hint.nudge")
    assert page.evaluate("document.body.dataset.nudged") == "1" and hint.is_visible()
    shot(page, "21-watch-hint")
    assert live.labels() == []
    # once both clips have ended once (they loop on), the key counts
    page.wait_for_selector("body[data-watched=true]", timeout=10000)
    assert "you can answer now" in hint.inner_text()
    page.keyboard.press("ArrowLeft")
    page.wait_for_function(f"document.body.dataset.queryId !== '{q0}'", timeout=10000)
    (label,) = live.labels()
    assert label[0] == q0 and label[2] == "left" and label[3] >= 900  # the answer came after both clips played
    with live.app.state.sessionmaker() as s:
        (p,) = s.query(Participant).all()
        assert p.comprehension_passed is True
    assert not errors


def test_a_failed_comprehension_check_screens_out_with_its_code(browser, live):  # noqa: F811
    page, errors = arrive(browser, live, "misreader")
    page.wait_for_selector("body[data-screen=check]")
    page.get_by_role("button", name="The space bar").click()
    page.wait_for_selector("body[data-page=completion]")
    assert "not for you this time" in page.locator("#done-title").inner_text()
    assert cc_of(page) == CODES["screened_out"]
    shot(page, "22-screened-out")
    page.wait_for_url(f"{live.base}/healthz?cc={CODES['screened_out']}", timeout=10000)
    with live.app.state.sessionmaker() as s:
        (p,) = s.query(Participant).all()
        assert (p.comprehension_passed, p.finish_reason) == (False, "failed_check")
        assert s.query(Run).count() == 0 and p.assignment_slot is None  # screened out: no run, no slot
    assert not errors


def test_declining_consent_redirects_with_the_screened_out_code(browser, live):  # noqa: F811
    page, errors = arrive(browser, live, "decliner", agree=False)
    page.wait_for_selector("body[data-page=declined]")
    assert cc_of(page) == CODES["screened_out"]
    page.wait_for_url(f"{live.base}/healthz?cc={CODES['screened_out']}", timeout=10000)
    assert live.count(Run) == 0 and not errors


@pytest.mark.parametrize("ending", ["completed", "stopped", "technical"])
def test_each_ending_redirects_with_its_outcomes_code(browser, live, clips, ending):  # noqa: F811
    page, errors = arrive(browser, live, f"p-{ending}")
    pass_check(page)
    trainer = Trainer(live, clips)
    trainer.session(0, 2)
    for last in (False, True):
        q = ready_pair(page)
        page.wait_for_selector("body[data-watched=true]", timeout=10000)
        page.keyboard.press("ArrowRight")
        if last:  # the session's last pair also asks whether the preferred video is close to the goal
            page.wait_for_selector("#goal:not([hidden])")
            page.keyboard.press("2")
        page.wait_for_function(f"document.body.dataset.queryId !== '{q}' || document.body.dataset.screen !== 'label'")
    page.wait_for_selector("body[data-screen=end]")
    assert live.count(Label) == 2
    if ending == "technical":  # the worker fails the run (not the participant's doing)
        r = trainer.http.post(
            f"{trainer.url}/finish", json={"reason": "worker error", "failed": True}, headers=trainer.h
        )
        assert r.status_code in (200, 204), r.text
        page.reload()
    else:
        page.wait_for_timeout(450)  # the end page's keys count once it has been visible a moment
        page.keyboard.press("t" if ending == "completed" else "s")
    page.wait_for_selector("body[data-page=completion]")
    assert cc_of(page) == CODES[ending]
    shot(page, f"23-outcome-{ending}")
    page.wait_for_url(f"{live.base}/healthz?cc={CODES[ending]}", timeout=10000)
    # the time the session's page was visible reached the sessions export
    r = live.http.get("/api/admin/studies/demo/export/sessions", params={"format": "json"}, headers=ADMIN)
    (row,) = r.json()["rows"]
    assert row["page_ms"] is not None and row["page_ms"] >= 1000  # two pairs, each watched for 1 s at least
    assert not errors


def test_a_control_pair_is_answered_in_the_page_and_is_not_a_label(browser, live, clips):  # noqa: F811
    body = study_body(slug="ctl", queries_per_session=2, controls={"gold_rate": 0.5, "gold_margin": 0.5})
    assert live.http.post("/api/admin/studies", json=body, headers=ADMIN).status_code == 201
    page, errors = arrive(browser, live, "checker", slug="ctl")
    trainer = Trainer(live, clips)
    trainer.session(0, 2)  # segment returns 1 and 2: any segment-0 clip against any segment-1 clip is gold
    q0 = ready_pair(page)
    page.keyboard.press("ArrowLeft")
    q1 = ready_pair(page, not_query=q0)
    page.keyboard.press("ArrowRight")
    page.wait_for_selector("#goal:not([hidden])")
    page.keyboard.press("1")
    # after the second label a gold pair is due: shown before the end of the session, answered like a pair, and
    # nothing the participant's page is given tells it from one
    qc = ready_pair(page, not_query=q1)
    assert qc not in (q0, q1) and page.evaluate("document.body.dataset.control") is None
    assert page.locator("#labels-given").inner_text() == "2 answers given so far"
    seen = page.evaluate("fetch('/api/me/next', {credentials: 'same-origin'}).then((r) => r.text())")
    assert "control" not in seen and "gold" not in seen and "expected" not in seen
    view = json.loads(seen)["query"]
    assert view["query_id"] == qc and view["position"] == 1 and view["session_size"] == 2  # "Pair 2 of 2" again
    config = page.evaluate("document.getElementById('study-config').textContent")
    assert "control" not in config and "gold" not in config
    page.keyboard.press("ArrowRight")
    page.wait_for_selector("body[data-screen=end]")
    assert "2 answers" in page.locator("#end-text").inner_text()  # a control pair is not a label
    assert [lab[0] for lab in live.labels()] == [q0, q1]
    with live.app.state.sessionmaker() as s:
        (ctl,) = s.query(ControlPair).all()
        assert ctl.kind == "gold" and ctl.choice == "right" and ctl.public_id == qc
        # the right answer is the side, as shown, with the higher true return (clip0 is shown on the left)
        assert ctl.true_return0 != ctl.true_return1
        assert ctl.expected == ("left" if ctl.true_return0 > ctl.true_return1 else "right")
        assert ctl.agrees == (ctl.expected == "right")
    assert trainer.session_labels(0)["complete"] and len(trainer.session_labels(0)["labels"]) == 2
    assert not errors
