"""Server commands: ``prefstudy serve``, ``up``, ``study create``, ``export``, ``release``."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def migrate(url: str) -> None:
    """``alembic upgrade head`` on ``url``: the only way the schema is made or changed."""
    from alembic import command
    from alembic.config import Config

    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("sqlalchemy.url", url)
    command.upgrade(cfg, "head")


def load_study_file(path: Path) -> dict:
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text)
    else:
        data = tomllib.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a study definition is a table of settings")
    return data


@contextlib.contextmanager
def _study_file_session(path: Path) -> Iterator[tuple[Any, Any]]:
    """The validated definition in ``path`` and a session on the migrated database of the server's settings (an
    invalid file is a ValueError that names what was wrong)."""
    from pydantic import ValidationError
    from sqlalchemy.orm import sessionmaker

    from server.core.db import make_engine
    from server.core.settings import get_settings
    from server.studies.schemas import StudyCreate

    settings = get_settings()
    try:
        data = StudyCreate(**load_study_file(path))
    except ValidationError as e:
        raise ValueError(f"{path}: {e}") from None
    migrate(settings.resolved_database_url)
    engine = make_engine(settings.resolved_database_url)
    try:
        with sessionmaker(engine)() as s:
            yield data, s
    finally:
        engine.dispose()


def create_study_from_file(path: Path, exist_ok: bool = False) -> str:
    from fastapi import HTTPException

    from server.studies.service import create_study

    with _study_file_session(path) as (data, s):
        try:
            create_study(session=s, data=data)
        except HTTPException as e:
            if not (exist_ok and e.status_code == 409):
                raise ValueError(str(e.detail)) from None
        return str(data.slug)


def update_study_from_file(path: Path) -> tuple[str, int, bool]:
    """Apply a changed study file to its study (same slug): a wording change of a study with participants makes a
    new version; a design change of one is refused (server/studies/wording.py). (slug, version, new version?)"""
    from fastapi import HTTPException

    from server.studies import wording
    from server.studies.service import get_study, study_values

    with _study_file_session(path) as (data, s):
        try:
            study = get_study(session=s, slug=data.slug)
            study, new = wording.update_study(session=s, study=study, data=data, new=study_values(data))
        except HTTPException as e:
            raise ValueError(str(e.detail)) from None
        return study.slug, study.definition_version, new


def study_link(slug: str, pid: str, base: str) -> str:
    """A participant's signed study link: ``pid`` and the HMAC of the study and the id under the server's secret key
    (PREFSTUDY_SECRET_KEY, so run it with the server's settings). Needs no database."""
    from urllib.parse import urlencode

    from server.core.security import link_signature
    from server.core.settings import get_settings
    from server.studies.schemas import SLUG_RE

    pid = pid.strip()
    if not SLUG_RE.match(slug):
        raise ValueError(f"{slug!r} is not a study slug")
    if not pid or len(pid) > 128 or "\x00" in pid:
        raise ValueError("a participant id is 1 to 128 characters, with no NUL character")
    query = urlencode({"pid": pid, "sig": link_signature(get_settings(), slug, pid)})
    return f"{base.rstrip('/')}/study/{slug}?{query}"


KEEP_ALIVE_S = 20
"""How long the server keeps an idle HTTP connection open."""


def serve(host: str, port: int, workers: int = 1) -> int:
    """The study server under uvicorn (uvloop and httptools when installed: ``uvicorn[standard]``).

    ``workers`` > 1 starts that many server processes on one socket (for PostgreSQL: SQLite has one writer, and
    its processes would queue on SQLite's file lock instead of one in-process lock). Per process: the label and
    entry rate-limit buckets (a participant may post up to ``workers`` times the rate), the study cache, and the
    long-polls' wake-ups (a label taken by another process is seen within the long-poll's recheck interval)."""
    import uvicorn

    from server.core.settings import get_settings
    from server.main import create_app

    settings = get_settings().for_listening(host)  # refuses the default secrets on a reachable address
    migrate(settings.resolved_database_url)
    # keep-alive: idle connections are kept 20 s, longer than clients keep theirs (httpx, the workers' client: 5 s;
    # uvicorn's own default is also 5 s, so a client reusing a connection just as the server closed it got a
    # ReadError: one upload in about 20 bench runs)
    opts = {"host": host, "port": port, "log_level": "warning", "timeout_graceful_shutdown": 5}
    opts["timeout_keep_alive"] = KEEP_ALIVE_S
    if workers > 1:
        if settings.cookie_secure:  # the worker processes read their settings from the environment
            os.environ["PREFSTUDY_COOKIE_SECURE"] = "true"
        uvicorn.run("server.main:create_app", factory=True, workers=workers, **opts)  # type: ignore[arg-type]
    else:
        uvicorn.run(create_app(settings), **opts)  # type: ignore[arg-type]
    return 0


def wait_healthy(base: str, server: subprocess.Popen, timeout_s: float) -> None:
    """Until ``base``/healthz answers 200; RuntimeError if the server process exits or ``timeout_s`` passes first."""
    import httpx

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if httpx.get(f"{base}/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if server.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"prefstudy serve did not start on {base}")
        time.sleep(0.2)  # also after a non-200 answer, which returns at once


class Stop(Exception):
    """SIGTERM or SIGHUP reached ``prefstudy up``: stop like Ctrl-C."""


def _raise_stop(signum: int, _frame: object) -> None:
    raise Stop(signal.Signals(signum).name)


def die_with_parent() -> Callable[[], None]:
    """A ``preexec_fn`` that makes the child get SIGTERM when this process dies, even by SIGKILL (Linux:
    ``prctl(PR_SET_PDEATHSIG)``; elsewhere it does nothing)."""
    parent = os.getpid()

    def preexec() -> None:
        if not sys.platform.startswith("linux"):
            return
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before prctl took effect
            os.kill(os.getpid(), signal.SIGTERM)

    return preexec


PR_SET_PDEATHSIG = 1


def up(port: int, data_dir: Path, study_file: Path) -> int:
    """Server + one worker + the demo study on SQLite, as separate processes. Ctrl-C (SIGINT), SIGTERM and SIGHUP stop
    both (SIGTERM to each, then a wait); if ``up`` itself is killed, they get SIGTERM from the kernel."""
    data_dir = data_dir.resolve()
    env = {**os.environ, "PREFSTUDY_DATA_DIR": str(data_dir / "server")}
    os.environ.update(env)
    # SIGINT too: a process started in the background by a non-interactive shell inherits SIGINT ignored
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _raise_stop)
    procs: list[subprocess.Popen] = []
    try:
        slug = create_study_from_file(study_file, exist_ok=True)
        base = f"http://127.0.0.1:{port}"
        server = subprocess.Popen(
            [sys.executable, "-m", "prefstudy", "serve", "--port", str(port)], env=env, preexec_fn=die_with_parent()
        )
        procs.append(server)
        try:
            wait_healthy(base, server, timeout_s=60)
        except RuntimeError:
            print("prefstudy up: the server did not start", file=sys.stderr)
            return 1
        worker = subprocess.Popen(
            [sys.executable, "-m", "prefstudy", "worker", "--server", base, "--data-dir", str(data_dir / "worker")],
            env=env,
            preexec_fn=die_with_parent(),
        )
        procs.insert(0, worker)
        print(
            f"\nprefstudy is up: server {base} (SQLite in {data_dir / 'server'}), one worker.\n"
            f"A participant opens:  {base}/study/{slug}?pid=YOUR-NAME\n"
            f"The first pair appears within about a minute of consenting (the agent explores first).\n"
            f"Press Ctrl-C to stop both.\n",
            flush=True,
        )
        while server.poll() is None and worker.poll() is None:
            time.sleep(0.5)
        return 1
    except (KeyboardInterrupt, Stop):
        return 0
    finally:
        # a second signal while stopping must not cut the wait short and leave children behind
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, signal.SIG_IGN)
        for proc in procs:
            if proc.poll() is None:
                proc.terminate()  # SIGTERM: the children may have inherited SIGINT ignored; both stop cleanly on it
        for proc in procs:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@contextlib.contextmanager
def _existing_database() -> Iterator[Any]:
    """A session on the database of the settings (PREFSTUDY_DATABASE_URL or PREFSTUDY_DATA_DIR), which must exist
    with prefstudy's tables: it is never migrated or created here. Database errors become ValueErrors."""
    from sqlalchemy import inspect
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import SQLAlchemyError
    from sqlalchemy.orm import sessionmaker

    from server.core.db import make_engine
    from server.core.settings import get_settings

    url = get_settings().resolved_database_url
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite" and parsed.database and not Path(parsed.database).exists():
        raise ValueError(
            f"no database at {parsed.database}: set PREFSTUDY_DATA_DIR (`prefstudy up --data-dir D` keeps the "
            "server's in D/server) or PREFSTUDY_DATABASE_URL"
        )
    engine = make_engine(url)
    try:
        if not inspect(engine).has_table("studies"):
            raise ValueError(f"{parsed.render_as_string(hide_password=True)} has no prefstudy tables")
        with sessionmaker(engine)() as s:
            yield s
    except SQLAlchemyError as e:
        raise ValueError(f"reading the database failed: {e}") from None
    finally:
        engine.dispose()


def _study(s: Any, slug: str) -> Any:
    from sqlalchemy import select

    from server.studies.models import Study

    study = s.scalar(select(Study).where(Study.slug == slug))
    if study is None:
        raise ValueError(f"no study {slug!r}")
    return study


def export(kind: str, study_slug: str | None, fmt: str, out: Path | None) -> int:
    """Write an export (counts, labels, consent) of one study, or of all studies, read from the database of the
    settings (PREFSTUDY_DATABASE_URL or PREFSTUDY_DATA_DIR), to stdout or ``out``. The database is read, never
    migrated or created."""
    from server.admin.exports import export as export_text

    with _existing_database() as s:
        study = _study(s, study_slug) if study_slug is not None else None
        text = export_text(session=s, kind=kind, fmt=fmt, study=study)
    if out is None:
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        out.write_text(text, encoding="utf-8", newline="")
        print(f"wrote {out}", file=sys.stderr)
    return 0


def release(study_slug: str, out: Path, with_clips: bool, force: bool) -> int:
    """``prefstudy release``: the study's dataset (server/releases/service.py) from the database and clip store of
    the settings, as ``export`` reads them (the database is never migrated or created; the one write is the study's
    release salt, made at its first release if the study has none). Progress goes to stderr."""
    from server.core.settings import get_settings
    from server.releases.service import release as make_release

    def progress(msg: str) -> None:
        print(f"prefstudy release: {msg}", file=sys.stderr, flush=True)

    with _existing_database() as s:
        study = _study(s, study_slug)
        got = make_release(
            session=s,
            study=study,
            out=out,
            clip_dir=get_settings().clip_dir,
            with_clips=with_clips,
            force=force,
            protected=(get_settings().data_dir,),
            progress=progress,
        )
    c = got.counts
    print(
        f"released study {study_slug!r} to {got.out}: {c.pairs} labelled pairs ({c.pairs_with_segments} with "
        f"segments), {len(c.per_participant)} participants with labels, {c.controls} control pairs"
        + (f", {c.clips} clips" if with_clips else "")
    )
    return 0


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="prefstudy")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("serve", help="run the study server (migrates the database first)")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--workers", type=int, default=1, help="server processes (PostgreSQL; rate limits are per process)")
    u = sub.add_parser("up", help="server + worker + demo study on SQLite")
    u.add_argument("--port", type=int, default=8000)
    u.add_argument("--data-dir", type=Path, default=Path("prefstudy-data"))
    u.add_argument("--study", type=Path, default=ROOT / "examples" / "demo-study.toml")
    st = sub.add_parser("study", help="manage studies")
    st_sub = st.add_subparsers(dest="study_cmd", required=True)
    c = st_sub.add_parser("create", help="create a study from a TOML or YAML file")
    c.add_argument("file", type=Path)
    up_ = st_sub.add_parser(
        "update",
        help="apply a changed study file: a running study may change only its wording (a new version)",
    )
    up_.add_argument("file", type=Path)
    lk = st_sub.add_parser(
        "link",
        help="print a participant's signed study link (for studies with require_signed_links)",
        description="A pid link signed with the server's secret key (PREFSTUDY_SECRET_KEY): only such a link "
        "enters a study that requires signed links, and it lets its participant come back from another browser.",
    )
    lk.add_argument("--study", required=True, metavar="SLUG")
    lk.add_argument("--pid", required=True, metavar="ID")
    lk.add_argument("--base", default="http://127.0.0.1:8000", help="the server's public URL")
    ex = sub.add_parser(
        "export",
        help="export feedback counts (the paper's Table 6), labels, consent records or sessions as CSV or JSON",
        description="counts: one row per (env, algorithm), a column per participant with the labels they gave, then "
        "mean and the sample standard deviation (ddof=1, as in the paper's Table 6); labels: every label with its "
        "context; consent: one record per participant; sessions: one row per feedback session (labels, behaviour "
        "clips that reached the goal, decision). Timestamps in UTC (ISO 8601). Without --study: all studies "
        "(counts grouped by env and algorithm).",
    )
    ex.add_argument("kind", choices=("counts", "labels", "consent", "sessions", "quality"))  # exports.KINDS
    ex.add_argument("--study", metavar="SLUG", help="one study (default: all studies)")
    ex.add_argument("--format", dest="fmt", choices=("csv", "json"), default="csv")
    ex.add_argument("--out", type=Path, metavar="FILE", help="write here instead of stdout")
    rel = sub.add_parser(
        "release",
        help="a study's data as a dataset: Parquet pairs with both segments, Minari trajectories, a dataset card",
        description="Writes DIR/pairs.parquet (every label on a query pair with both segments' observations and "
        "actions, and their true rewards in privileged_* columns), controls.parquet, participants.parquet, "
        "minari/ (the segments as Minari datasets), README.md (the dataset card) and release.json; with "
        "--with-clips, clips/ by content hash with their render settings. Participant ids become salted hashes "
        "(the salt stays in the study's database). Read from the database of the settings, as export does.",
    )
    rel.add_argument("--study", required=True, metavar="SLUG")
    rel.add_argument("--out", required=True, type=Path, metavar="DIR", help="the release directory (made)")
    rel.add_argument("--with-clips", action="store_true", help="copy the clips shown (content-hashed) too")
    rel.add_argument("--force", action="store_true", help="replace DIR if it exists and is not empty")
    args = p.parse_args(argv)
    try:
        if args.cmd == "release":
            return release(args.study, args.out, args.with_clips, args.force)
        if args.cmd == "export":
            return export(args.kind, args.study, args.fmt, args.out)
        if args.cmd == "serve":
            if args.workers < 1:
                raise ValueError("--workers must be at least 1")
            return serve(args.host, args.port, args.workers)
        if args.cmd == "up":
            return up(args.port, args.data_dir, args.study)
        if args.study_cmd == "link":
            print(study_link(args.study, args.pid, args.base))
            return 0
        if args.study_cmd == "update":
            slug, version, new = update_study_from_file(args.file)
            print(f"study {slug!r}: " + (f"new version {version}" if new else f"unchanged (version {version})"))
            return 0
        slug = create_study_from_file(args.file)
        print(f"created study {slug!r}")
        return 0
    except (ValueError, OSError, tomllib.TOMLDecodeError) as e:
        print(f"prefstudy {args.cmd}: error: {e}", file=sys.stderr)
        return 2
