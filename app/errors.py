"""The exception handlers: every error is answered as JSON in one shape (``problem``)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Coroutine, Iterable
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.auth import Unauthorized
from app.heavy import Overloaded
from app.jobs import JobError
from app.responses import json_response, problem

log = logging.getLogger("app")

# The most errors a 422 lists (a body can hold thousands of bad fields).
MAX_ERRORS = 20


class TableNotFound(LookupError):
    """No table of this name is served: a 404 that names those that are."""

    def __init__(self, name: str, served: Iterable[str]) -> None:
        super().__init__(name)
        self.name = name
        self.served = sorted(served)


async def table_not_found(request: Request, exc: TableNotFound) -> Response:
    served = ", ".join(exc.served) or "none"
    return problem(
        404, ["path", "name"], f"unknown table {exc.name!r} (served: {served})", "not_found"
    )


async def validation_error(request: Request, exc: RequestValidationError) -> Response:
    errors = exc.errors()
    detail = [
        {
            "loc": list(e.get("loc", ())),
            "msg": e.get("msg", "invalid"),
            "type": e.get("type", "value_error"),
        }
        for e in errors[:MAX_ERRORS]
    ]
    if len(errors) > MAX_ERRORS:
        detail.append(
            {"loc": [], "msg": f"{len(errors) - MAX_ERRORS} more errors", "type": "truncated"}
        )
    return json_response({"detail": detail}, 422)


async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
    loc = ["body"] if exc.status_code == 400 else ["path"]  # 400: a body that is not JSON
    headers = exc.headers
    if exc.status_code == 405:
        headers = {"Allow": ", ".join(_allowed(request))}
    return problem(exc.status_code, loc, str(exc.detail), "http_error", headers)


def _allowed(request: Request) -> list[str]:
    """The methods of every route of the request's path (a resource served by a route per
    method: the router's own 405 names only the first one's)."""
    methods: set[str] = set()
    for route in request.app.router.routes:
        regex, route_methods = getattr(route, "path_regex", None), getattr(route, "methods", None)
        if regex is not None and route_methods and regex.match(request.url.path):
            methods |= route_methods
    return sorted(methods)


async def overloaded(request: Request, exc: Overloaded) -> Response:
    return problem(
        503,
        [],
        f"this worker is at its limit of {exc.limit} heavy requests (relative plans, "
        "batches, polishes) or could not start this one in time; retry in a second",
        "overloaded",
        {"Retry-After": "1"},
    )


async def unauthorized(request: Request, exc: Unauthorized) -> Response:
    client = request.client.host if request.client else "unknown"
    # the path without its query, which may hold a token
    log.warning("refused %s %s from %s: %s", request.method, request.url.path, client, exc.message)
    kind = "forbidden" if exc.status == 403 else "unauthorized"
    return problem(exc.status, ["header", "authorization"], exc.message, kind, exc.headers)


async def job_error(request: Request, exc: JobError) -> Response:
    kinds = {404: "not_found", 409: "conflict", 429: "too_many_builds", 503: "unavailable"}
    return problem(
        exc.status, exc.loc, exc.message, kinds.get(exc.status, "value_error"), exc.headers
    )


async def unexpected(request: Request, exc: Exception) -> Response:  # pragma: no cover
    log.exception("unexpected error on %s", request.url.path)
    return problem(500, [], "internal error", "internal")


# FastAPI(exception_handlers=HANDLERS); those for validation and HTTP errors replace FastAPI's.
HANDLERS: dict[int | type[Exception], Callable[[Request, Any], Coroutine[Any, Any, Response]]] = {
    RequestValidationError: validation_error,
    StarletteHTTPException: http_error,
    Overloaded: overloaded,
    TableNotFound: table_not_found,
    Unauthorized: unauthorized,
    JobError: job_error,
    Exception: unexpected,
}
