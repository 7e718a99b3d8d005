"""Bounds on the numbers requests carry: every id and count fits an Integer column on both databases (4 bytes on
PostgreSQL, 8 on SQLite), so that a larger one is refused with a 422 before it reaches the database driver, which
would fail on it (an overflow, a 500)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Path

INT_MAX = 2**31 - 1
"""The largest value of an Integer column on PostgreSQL."""

PathId = Annotated[int, Path(ge=0, le=INT_MAX)]
"""An id or index in a URL path."""
