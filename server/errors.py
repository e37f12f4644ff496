"""Every error leaves the server as ``vertiakd.api.ErrorResponse`` JSON ``{"error", "field", "detail"}``.

Bad input is always a 4xx naming the field: registry errors (NotFound 404, Conflict 409, InvalidInput
422), malformed logs (422, ``log`` or ``log.<array>``), prior inputs the engine refuses (422), request
validation (422). Only the server's own faults are 5xx: a corrupted artifact, a bug.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Mapping
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException
from starlette.routing import BaseRoute, get_route_path

from fleet_registry import Conflict, CorruptArtifactError, InvalidInput, NotFound
from vertiakd.api import ErrorResponse
from vertiakd.logs import LogFormatError
from vertiakd.prior import PriorInputError

log = logging.getLogger("server")

# The request field that names each kind of registry record.
_NOT_FOUND_FIELD = {
    "vehicle": "vehicle_id",
    "library": "version",
    "prior request": "request_id",
    "api key": "key_id",
}
# Where a validation error sits ("body", "query", ...) is not part of the field's name.
_LOCATIONS = {"body", "query", "path", "header", "cookie", "form"}


class ApiProblem(HTTPException):
    """An HTTP error with the code and field of :class:`ErrorResponse`; raise it from routes."""

    def __init__(
        self,
        status: int,
        error: str,
        detail: str,
        *,
        field: str | None = None,
        headers: dict[str, str] | None = None,
    ):
        super().__init__(status_code=status, detail=detail, headers=headers)
        self.error = error
        self.field = field


def problem_response(
    status: int, error: str, detail: str, field: str | None = None, headers: Mapping[str, str] | None = None
) -> JSONResponse:
    body = ErrorResponse(error=error, field=field, detail=detail)
    return JSONResponse(body.model_dump(), status_code=status, headers=headers)


def _code(status: int) -> str:
    return HTTPStatus(status).phrase.lower().replace(" ", "_").replace("-", "_")


def _leaf_routes(routes: Iterable[BaseRoute]) -> Iterator[BaseRoute]:
    for route in routes:
        # FastAPI wraps each included router; its routes carry their full paths (the prefix is the
        # router's own, server.routes).
        included = getattr(route, "original_router", None)
        yield from _leaf_routes(included.routes) if included is not None else (route,)


def allowed_methods(request: Request) -> list[str]:
    """Every method the routes of the request's path answer. Starlette's 405 names those of the route
    that matched the path first only (``Allow: POST`` on ``/v1/priors``, which answers GET too)."""
    path = get_route_path(request.scope)
    methods: set[str] = set()
    for route in _leaf_routes(request.app.router.routes):
        regex, route_methods = getattr(route, "path_regex", None), getattr(route, "methods", None)
        if regex is not None and route_methods and regex.match(path):
            methods.update(route_methods)
    return sorted(methods)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, HTTPException)
    if isinstance(exc, ApiProblem):
        return problem_response(exc.status_code, exc.error, str(exc.detail), exc.field, exc.headers)
    headers = dict(exc.headers or {})
    if exc.status_code == 405 and (methods := allowed_methods(request)):
        headers["Allow"] = ", ".join(methods)
    # FastAPI's and Starlette's own 400s: a JSON or multipart body that cannot be parsed at all.
    field = "body" if exc.status_code == 400 else None
    return problem_response(exc.status_code, _code(exc.status_code), str(exc.detail), field, headers)


async def _validation_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    first = exc.errors()[0]
    loc = [str(part) for part in first.get("loc", ())]
    if loc and loc[0] in _LOCATIONS:
        loc = loc[1:]
    # Malformed JSON is located by character offset, which names no field: the body is at fault.
    field = "body" if first.get("type") == "json_invalid" else ".".join(loc) or "body"
    return problem_response(422, "invalid_request", f"{field}: {first.get('msg', 'invalid')}", field)


async def _not_found(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, NotFound)
    return problem_response(404, "not_found", str(exc), _NOT_FOUND_FIELD.get(exc.kind, exc.kind))


async def _conflict(_request: Request, exc: Exception) -> JSONResponse:
    return problem_response(409, "conflict", str(exc))


async def _invalid_input(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, InvalidInput)
    return problem_response(422, "invalid_input", str(exc), exc.field)


async def _invalid_log(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, LogFormatError)
    field = "log" if exc.field == "file" else f"log.{exc.field}"
    return problem_response(422, "invalid_log", exc.problem, field)


async def _prior_input(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, PriorInputError)
    return problem_response(422, "invalid_prior_input", exc.problem, exc.field)


async def _corrupt_artifact(_request: Request, exc: Exception) -> JSONResponse:
    log.error("refusing a corrupted artifact: %s", exc)
    return problem_response(500, "corrupt_artifact", str(exc))


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error in %s %s", request.method, request.url.path, exc_info=exc)
    # Starlette re-raises the error once this response is sent, and uvicorn then drops the connection:
    # the header tells the client not to send its next request on it.
    return problem_response(
        500, "internal_error", "the server failed; its log says why", headers={"Connection": "close"}
    )


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(HTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(NotFound, _not_found)
    app.add_exception_handler(Conflict, _conflict)
    app.add_exception_handler(InvalidInput, _invalid_input)
    app.add_exception_handler(LogFormatError, _invalid_log)
    app.add_exception_handler(PriorInputError, _prior_input)
    app.add_exception_handler(CorruptArtifactError, _corrupt_artifact)
    app.add_exception_handler(Exception, _unexpected)
