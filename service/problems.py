"""RFC 9457 problem details: one exception type, one problem per failure, handlers for FastAPI's own errors."""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from service.store.db import database_unreachable

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:registrar:problem:"
log = logging.getLogger("registrar.problems")


def problem_type(code: str) -> str:
    return f"{TYPE_PREFIX}{code}"


def problem(
    status: int, code: str, detail: str, *, title: str | None = None, errors: list[dict[str, Any]] | None = None
) -> dict[str, Any]:
    """A problem object: ``{type, title, status, detail, errors?}``."""
    body: dict[str, Any] = {
        "type": problem_type(code),
        "title": title or HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
    }
    if errors:
        body["errors"] = errors
    return body


class ProblemError(Exception):
    """Raised by routes and deps; rendered as ``application/problem+json`` with ``status``."""

    def __init__(
        self,
        status: int,
        code: str,
        detail: str,
        *,
        title: str | None = None,
        errors: list[dict[str, Any]] | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.body = problem(status, code, detail, title=title, errors=errors)
        self.headers = headers


def time_limit_problem(limit_s: float) -> dict[str, Any]:
    """The error of a job stopped by its time limit (``REGISTRAR_JOB_TIME_LIMIT_S``, in seconds)."""
    return problem(504, "time-limit", f"the job ran longer than its time limit of {limit_s:g} s and was stopped")


def problem_response(status: int, body: dict[str, Any], request: Request | None = None, headers=None) -> JSONResponse:
    if request is not None:
        body = {**body, "instance": request.url.path}
    return JSONResponse(body, status_code=status, media_type=PROBLEM_MEDIA_TYPE, headers=headers)


# HTTP status of each ImageValidationError code (worker.imaging.errors names codes, never statuses):
# 400 malformed or unreadable files, 413 over a limit, 415 a part that is not DICOM, 422 readable files that cannot
# be used.
IMAGE_PROBLEM_STATUS = {
    **dict.fromkeys(
        ("not-dicom", "truncated-dicom", "not-an-image", "corrupt-zip", "zip-slip", "bad-member-name"), 400
    ),
    **dict.fromkeys(("zip-bomb", "decompression-bomb", "too-many-files", "too-large"), 413),
    "unsupported-media-type": 415,
    "storage-full": 507,
    "server-busy": 503,
}


def image_problem_status(code: str) -> int:
    """The HTTP status for an image validation ``code``: 400, 413, else 422."""
    return IMAGE_PROBLEM_STATUS.get(code, 422)


#: Seconds a client is told to wait (``Retry-After``) when the database cannot be reached.
DATABASE_RETRY_AFTER_S = 5

_PIPELINE_TAGS = frozenset({"pet-ct", "dsa-mra"})
INPUT_UNION_TAGS = frozenset({"image-id", "pacs-series", "by-role", "by-study"})  # service.schemas' input unions

_HTTP_CODES = {
    404: "not-found",
    405: "method-not-allowed",
    401: "unauthorized",
    413: "too-large",
    415: "unsupported-media-type",
}


def _field(error: dict[str, Any]) -> str:
    """The field a validation error names, as clients wrote it: ``params.method``, ``inputs.dsa[0]``, ``query.limit``.

    The JSON body's ``body`` prefix and the discriminated union's tag (the ``pipeline`` value) are
    dropped, and so are the tags of the input unions (image id or PACS series, roles or a study); a
    missing or unknown pipeline names ``pipeline`` itself.
    """
    if error.get("type") in ("union_tag_invalid", "union_tag_not_found"):
        return "pipeline"
    loc = [str(p) if not isinstance(p, int) else f"[{p}]" for p in error.get("loc", ()) if p not in INPUT_UNION_TAGS]
    if loc and loc[0] == "body":
        loc = loc[2:] if len(loc) > 1 and loc[1] in _PIPELINE_TAGS else loc[1:]
    return ".".join(loc).replace(".[", "[") or "body"


#: Why FastAPI could not decode a JSON body, by the exception it caught (its answer is a bare 400).
_UNPARSABLE_BODY = {
    UnicodeDecodeError: "the body is not UTF-8 encoded JSON",
    RecursionError: "the JSON is nested too deeply",
}


def allowed_methods(request: Request) -> str:
    """The ``Allow`` value for the request's path: the methods of every route on it.

    Starlette answers a 405 with the methods of the first route that matched the path only, so a path
    served by two routes (``GET`` and ``DELETE /v1/images/{id}``) named one of them.
    """
    methods: set[str] = set()
    pending = list(request.app.router.routes)
    while pending:
        route = pending.pop()
        included = getattr(route, "original_router", None)  # FastAPI keeps an included router as one route
        if included is not None:
            pending.extend(included.routes)
            continue
        match, _ = route.matches(request.scope)
        if match is not Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return ", ".join(sorted(methods))


def install_handlers(app: FastAPI) -> None:
    """Make every error a problem: ours, FastAPI's validation 422, Starlette's 404/405, and unexpected 500s."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(exc.status, exc.body, request, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"field": _field(err), "reason": err.get("msg", "")} for err in exc.errors()]
        detail = "; ".join(f"{e['field']}: {e['reason']}" for e in errors) or "invalid request"
        code = (
            "invalid-params" if errors and all(e["field"].startswith("params") for e in errors) else "invalid-request"
        )
        return problem_response(422, problem(422, code, detail, errors=errors), request)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        reason = _UNPARSABLE_BODY.get(type(exc.__cause__)) if exc.status_code == 400 else None
        if reason is not None:
            # FastAPI answers a JSON body it fails to decode other than by a JSON syntax error with an
            # undocumented 400; it is a bad body like any other JSON that does not parse (422)
            errors = [{"field": "body", "reason": reason}]
            return problem_response(422, problem(422, "invalid-request", f"body: {reason}", errors=errors), request)
        code = _HTTP_CODES.get(exc.status_code, f"http-{exc.status_code}")
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        headers = getattr(exc, "headers", None)
        if exc.status_code == 405:
            headers = {**(headers or {}), "Allow": allowed_methods(request)}
        return problem_response(exc.status_code, problem(exc.status_code, code, detail), request, headers)

    @app.exception_handler(DBAPIError)
    async def _database(request: Request, exc: DBAPIError) -> JSONResponse:
        if not database_unreachable(exc):
            return await _unexpected(request, exc)
        log.warning("database unavailable on %s %s: %s", request.method, request.url.path, type(exc.orig).__name__)
        body = problem(503, "database-unavailable", "the database is unavailable; try again shortly")
        return problem_response(503, body, request, {"Retry-After": str(DATABASE_RETRY_AFTER_S)})

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(500, problem(500, "internal-error", "internal error; see the service log"), request)
