"""One router per resource: priors, vehicles, libraries, descriptors, health."""

from typing import Annotated, Any

from fastapi import Query

from fleet_registry import MAX_OFFSET
from vertiakd.api import ErrorResponse

# The error statuses a /v1 route may answer, each with the ErrorResponse body (for the OpenAPI page).
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        401: "no API key, or a bad or revoked one",
        403: "the key lacks the scope, or names a vehicle not bound to it",
        404: "an id that names nothing, or nothing this key may read",
        409: "conflicts with the registry's state (e.g. no active library)",
        413: "request body over the limit",
        422: "invalid input; `field` names it",
    }.items()
}
# The statuses a route with a request body may answer besides (the request timeout's 408 is the
# middleware's: the body was still arriving when it ran out).
BODY_ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERROR_RESPONSES,
    400: {"model": ErrorResponse, "description": "a JSON or multipart body that cannot be parsed at all"},
    408: {"model": ErrorResponse, "description": "the body was still arriving when the request timed out"},
}

Limit = Annotated[int, Query(ge=1, le=1000, description="at most this many")]
Offset = Annotated[int, Query(ge=0, le=MAX_OFFSET, description="skip this many")]
