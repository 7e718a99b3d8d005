"""The app's own exception handlers: answers in JSON, with a status below 500, for what FastAPI or the database
would otherwise turn into a server error."""

from __future__ import annotations

import logging
import math
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError

log = logging.getLogger(__name__)


def finite(value: Any) -> Any:
    """``value`` with NaN and infinities (which Python's JSON parser accepts, and JSON cannot hold) as None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


async def invalid_request(request: Request, exc: Exception) -> JSONResponse:
    """FastAPI's own 422, except that it echoes a NaN or Infinity the client sent as null: as it was, the answer
    could not be written as JSON and became a 500."""
    assert isinstance(exc, RequestValidationError)
    return JSONResponse(
        {"detail": finite(jsonable_encoder(exc.errors()))}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT
    )


async def unstorable_value(request: Request, exc: Exception) -> JSONResponse:
    """A value the database refuses (PostgreSQL: a NUL character in a text, a number out of range, a text
    longer than its column): the transaction was rolled back, so the request changed nothing."""
    assert isinstance(exc, DataError)
    log.warning("%s %s: value refused by the database: %s", request.method, request.url.path, exc.orig)
    return JSONResponse(
        {"detail": "a value in the request cannot be stored (a NUL character, or a number or text too large)"},
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
    )


def add_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, invalid_request)
    app.add_exception_handler(DataError, unstorable_value)
