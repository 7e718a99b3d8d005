"""The GIL switch interval (PREFSTUDY_GIL_SWITCH_INTERVAL_MS): every server process runs with it once started,
`prefstudy serve --workers N` included; a bad value is refused by name."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from server.cli import wait_healthy
from server.core.settings import Settings
from server.main import create_app
from tests.server.test_hot_path import free_port

# imported by every Python process started with this directory on PYTHONPATH (uvicorn's worker processes too):
# each sys.setswitchinterval call is written down with the process's pid
REPORTER = """
import os, sys

_set = sys.setswitchinterval

def _recorded(interval):
    with open(os.environ["X_SWITCH_REPORT"], "a") as f:
        f.write(f"{os.getpid()} {interval!r}\\n")
    _set(interval)

sys.setswitchinterval = _recorded
"""


def test_the_app_sets_the_interval_while_it_runs_and_gives_the_old_one_back(settings):
    before = sys.getswitchinterval()
    wanted = 0.25 if before != 0.00025 else 0.75
    with TestClient(create_app(settings.model_copy(update={"gil_switch_interval_ms": wanted}))) as c:
        assert c.get("/healthz").status_code == 200
        assert sys.getswitchinterval() == pytest.approx(wanted / 1000)
    assert sys.getswitchinterval() == before


@pytest.mark.parametrize("bad", ["0", "-1", "101", "fast"])
def test_a_bad_interval_is_refused_by_name(monkeypatch, bad):
    monkeypatch.setenv("PREFSTUDY_GIL_SWITCH_INTERVAL_MS", bad)
    with pytest.raises(ValidationError, match="gil_switch_interval_ms"):
        Settings()


@pytest.mark.parametrize("workers", [1, 2])
def test_every_started_server_process_runs_with_the_setting(tmp_path: Path, workers: int):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(REPORTER)
    report = tmp_path / "report.txt"
    port = free_port()
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(site), *filter(None, [os.environ.get("PYTHONPATH")])]),
        "X_SWITCH_REPORT": str(report),
        "PREFSTUDY_GIL_SWITCH_INTERVAL_MS": "0.75",
        "PREFSTUDY_DATA_DIR": str(tmp_path / "data"),
    }
    env.pop("PREFSTUDY_DATABASE_URL", None)
    server = subprocess.Popen(
        [sys.executable, "-m", "prefstudy", "serve", "--port", str(port), "--workers", str(workers)],
        env=env,
        start_new_session=True,
    )
    try:
        base = f"http://127.0.0.1:{port}"
        wait_healthy(base, server, 60)
    finally:
        server.send_signal(signal.SIGINT)  # a graceful stop: each process runs its exit handlers
        server.wait(timeout=30)
    calls: dict[int, list[float]] = {}
    for line in report.read_text().splitlines():
        pid, value = line.split()
        calls.setdefault(int(pid), []).append(float(value))
    # each serving process sets it once as it starts (and gives Python's default back as it stops); with workers, the
    # supervisor process serves nothing and leaves it alone
    serving = [pid for pid, values in calls.items() if values[0] == pytest.approx(0.00075)]
    assert len(serving) == workers == len(calls), calls
    assert all(values[1:] == [0.005] for values in calls.values()), calls
    if workers > 1:
        assert server.pid not in calls
