"""`prefstudy up` leaves no process behind: stopped by SIGTERM, SIGINT or SIGHUP it stops its server and worker and
waits for them; killed by SIGKILL, its children get SIGTERM from the kernel (Linux) and exit too."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.e2e.test_study_e2e import ROOT, free_port

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


def children(pid: int) -> set[int]:
    """Every live descendant of ``pid``."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = {int(k) for k in (task / "children").read_text().split()}
            except OSError:
                continue
            out |= kids
            todo += list(kids)
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")  # a zombie has exited (only its parent has not reaped it yet)


def ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def start_up(tmp_path: Path, sigint_ignored: bool = False) -> tuple[subprocess.Popen, set[int]]:
    """`prefstudy up` with no set-up (no PREFSTUDY_ variables) on a free port, once its server answers and its worker
    has started: (the process, its server and worker and their descendants)."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFSTUDY_")}
    env["PYTHONPATH"] = str(ROOT)
    log = (tmp_path / "up.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "prefstudy", "up", "--port", str(port), "--data-dir", str(tmp_path / "data")],
        env=env,
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        preexec_fn=ignore_sigint if sigint_ignored else None,
    )
    deadline = time.monotonic() + 120
    while True:
        assert proc.poll() is None, (tmp_path / "up.log").read_text()
        assert time.monotonic() < deadline, "prefstudy up did not start:\n" + (tmp_path / "up.log").read_text()
        try:
            healthy = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200
        except httpx.TransportError:
            healthy = False
        if healthy and "prefstudy is up" in (tmp_path / "up.log").read_text() and len(children(proc.pid)) >= 2:
            return proc, children(proc.pid)
        time.sleep(0.3)


def gone(pids: set[int], timeout_s: float) -> set[int]:
    deadline = time.monotonic() + timeout_s
    while (left := {p for p in pids if alive(p)}) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=lambda s: s.name)
def test_up_stops_its_children_on_a_signal(tmp_path, sig):
    proc, kids = start_up(tmp_path)
    try:
        proc.send_signal(sig)
        assert proc.wait(timeout=40) == 0
        assert not gone(kids, timeout_s=5), f"children survived prefstudy up's {sig.name}"
    finally:
        for p in kids:
            if alive(p):
                os.kill(p, signal.SIGKILL)


def test_up_started_as_a_background_job_still_stops_on_sigint(tmp_path):
    """A non-interactive shell starts background jobs with SIGINT ignored, and children inherit that: `up` still
    stops on SIGINT, and its children stop by themselves, well before its SIGKILL fallback (15 s)."""
    proc, kids = start_up(tmp_path, sigint_ignored=True)
    try:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=40) == 0
        assert time.monotonic() - t0 < 12, "a child needed prefstudy up's SIGKILL"
        assert not gone(kids, timeout_s=5)
        assert "leaked semaphore" not in (tmp_path / "up.log").read_text()
    finally:
        for p in kids:
            if alive(p):
                os.kill(p, signal.SIGKILL)


def test_up_killed_by_sigkill_takes_its_children_along(tmp_path):
    proc, kids = start_up(tmp_path)
    try:
        proc.kill()
        proc.wait(timeout=10)
        assert not gone(kids, timeout_s=30), "children survived prefstudy up's SIGKILL"
    finally:
        for p in kids:
            if alive(p):
                os.kill(p, signal.SIGKILL)
