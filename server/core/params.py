"""Bounds on what requests carry: every id and count fits an Integer column on both databases (4 bytes on
PostgreSQL, 8 on SQLite), so that a larger one is refused with a 422 before it reaches the database driver, which
would fail on it (an overflow, a 500); and no text in a request body holds a NUL character, which PostgreSQL cannot
store and SQLite would (:class:`Input`, the base of every request body), so both databases give the same 422."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Path
from pydantic import BaseModel, ConfigDict, field_validator

INT_MAX = 2**31 - 1
"""The largest value of an Integer column on PostgreSQL."""

PathId = Annotated[int, Path(ge=0, le=INT_MAX)]
"""An id or index in a URL path."""


def reject_nul(value: Any) -> Any:
    """The value unchanged; ValueError if it, or any text inside it (dict keys included), holds a NUL character."""
    if isinstance(value, str):
        if "\x00" in value:
            raise ValueError("must not contain a NUL character")
    elif isinstance(value, dict):
        for k, v in value.items():
            reject_nul(k)
            reject_nul(v)
    elif isinstance(value, (list, tuple)):
        for v in value:
            reject_nul(v)
    return value


class Input(BaseModel):
    """Base of every request body: unknown fields are refused, and no text may hold a NUL character."""

    model_config = ConfigDict(extra="forbid")

    @field_validator("*", mode="after")
    @classmethod
    def _no_nul(cls, value: Any) -> Any:
        return reject_nul(value)
