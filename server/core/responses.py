"""Error responses documented in the OpenAPI schema."""

from typing import Any

Responses = dict[int | str, dict[str, Any]]
EADMIN: Responses = {401: {"description": "no admin token"}, 403: {"description": "wrong admin token"}}
EPARTICIPANT: Responses = {401: {"description": "no or invalid participant session"}}
ERUN: Responses = {
    401: {"description": "no run token"},
    404: {"description": "no such run"},
    409: {"description": "the run was claimed by another worker"},
}
E404_STUDY: Responses = {404: {"description": "no such study"}}
