"""The release directory: where a release may be written (the ``--force`` guard), what a killed release left
beside it, the files' hashes and their durability before the rename that makes them the release."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path


class ReleaseError(ValueError):
    """The release cannot be made as asked (the message says why); nothing was written."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def files(root: Path) -> Iterator[Path]:
    for p in sorted(root.rglob("*")):
        if p.is_file():
            yield p


def is_release(path: Path) -> bool:
    """Whether ``path`` holds a release (its ``release.json`` says ``"format": "prefstudy-release"``)."""
    try:
        meta = json.loads((path / "release.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == "prefstudy-release"


def check_out(out: Path, force: bool, protected: list[Path]) -> None:
    """Refuse an ``out`` that is a file, that equals or contains any of ``protected`` (the server's data
    directory, clip store, SQLite file), or a non-empty directory unless ``force`` and it is a release."""
    for p in protected:
        p = p.resolve()
        if p == out or out in p.parents:
            raise ReleaseError(f"{out} holds the server's data ({p}): a release is never written there")
    if out.exists() and not out.is_dir():
        raise ReleaseError(f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise ReleaseError(f"{out} exists and is not empty (use --force to replace it)")
        if not is_release(out):
            raise ReleaseError(
                f"{out} is not a prefstudy release (no release.json of format prefstudy-release): --force replaces "
                "only a release or an empty directory"
            )


def remove_stale_partials(out: Path) -> None:
    """Remove what a release into ``out`` killed midway left beside it (``.<name>.partial-<pid>-*`` of a process
    that no longer runs); another release's that is still being written stays."""
    for p in out.parent.glob(f".{out.name}.partial-*"):
        pid = p.name.removeprefix(f".{out.name}.partial-").split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def fsync_tree(root: Path) -> None:
    """fsync every file and directory under ``root`` (and ``root``)."""
    for p in [*root.rglob("*"), root]:
        fd = os.open(p, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if p.is_dir() else 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
