"""docker-compose.yml against the CLI and the settings (no Docker engine runs here: the file is checked, not run)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import yaml

from server.core.settings import Settings
from trainer.study.worker import WorkerConfig

ROOT = Path(__file__).resolve().parents[2]
SECRET = re.compile(r"^\$\{[A-Z_]+:\?[^}]+\}$")


def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_services_commands_and_health():
    services = compose()["services"]
    assert set(services) == {"db", "server", "worker"}
    assert "pg_isready" in " ".join(services["db"]["healthcheck"]["test"])
    server, worker = services["server"], services["worker"]
    assert server["command"][:2] == ["prefstudy", "serve"]
    assert server["depends_on"]["db"]["condition"] == "service_healthy"
    assert worker["depends_on"]["server"]["condition"] == "service_healthy"
    # a worker service that can be scaled: no fixed name, no host port
    assert "container_name" not in worker and "ports" not in worker
    # every worker flag is an option of `prefstudy worker`
    fields = {f.name for f in dataclasses.fields(WorkerConfig)}
    flags = [a[2:].replace("-", "_") for a in worker["command"] if a.startswith("--")]
    assert flags and set(flags) <= fields
    assert worker["command"][worker["command"].index("--server") + 1] == "http://server:8000"


def test_serve_flags_exist():
    # argparse exits 0 on --help for a known command; unknown flags would exit 2
    import contextlib
    import io

    from server.cli import main

    server_cmd = compose()["services"]["server"]["command"]
    with contextlib.redirect_stdout(io.StringIO()) as out:
        try:
            main([*server_cmd[1:], "--help"])
        except SystemExit as e:
            assert e.code == 0
    for flag in (a for a in server_cmd if a.startswith("--")):
        assert flag in out.getvalue()


def test_environment_names_settings_and_secrets_have_no_defaults():
    services = compose()["services"]
    known = {f"PREFSTUDY_{name.upper()}" for name in Settings.model_fields}
    for name in ("server", "worker"):
        for key in services[name]["environment"]:
            if key.startswith("PREFSTUDY_"):
                assert key in known, f"{name}: {key} is not a setting"
    env = services["server"]["environment"]
    assert env["PREFSTUDY_ENVIRONMENT"] == "production"  # the default secrets are refused there
    for key in ("PREFSTUDY_SECRET_KEY", "PREFSTUDY_ADMIN_TOKEN", "PREFSTUDY_WORKER_TOKEN"):
        assert SECRET.match(env[key]), f"{key} must come from the environment with no default"
    assert SECRET.match(services["worker"]["environment"]["PREFSTUDY_WORKER_TOKEN"])
    assert SECRET.match(services["db"]["environment"]["POSTGRES_PASSWORD"])
    assert env["PREFSTUDY_DATABASE_URL"].startswith("postgresql+psycopg://")


def test_volume_mount_points_exist_in_the_image_owned_by_its_user():
    """A named volume starts as a copy of the image's directory (owner included); a mount point missing from the
    image becomes a root-owned directory the unprivileged server and workers cannot write."""
    dockerfile = (ROOT / "Dockerfile").read_text()
    user = re.search(r"^USER (\S+)", dockerfile, re.M)
    assert user is not None
    mounts = {
        v.split(":", 1)[1]
        for s in compose()["services"].values()
        if s.get("image") is None or "postgres" not in s.get("image", "")
        for v in s.get("volumes", [])
        if v.split(":", 1)[1].startswith("/data")
    }
    assert mounts == {"/data/server", "/data/worker"}
    made = re.search(r"mkdir -p ([^&\n]+)", dockerfile)
    assert made is not None and mounts <= set(made.group(1).split())
    assert re.search(rf"chown -R {user.group(1)} /data\b", dockerfile)
