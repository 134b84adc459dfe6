"""The API's one error path and its limits: reusable pieces every route gets.

* :func:`status_for` and :func:`error_response`: every exception that reaches HTTP becomes the
  documented body ``{"error": TYPE, "message": TEXT}`` with the right status (input 422, unknown
  id 404, state 409, too large 413, too many 429 with ``Retry-After``, the link 503, a failing
  database 503, a full disk 507; 500 only for a genuine bug, logged once, never with details).
* :class:`ErrorBoundary`: the outermost middleware.  Starlette's own last-resort handler answers
  500 and then re-raises, which makes uvicorn log a second traceback and close the keep-alive
  connection (the next request on it, maybe a stop, is lost).  This one answers, logs once, and
  does not re-raise, so the connection stays usable after any answer.
* :class:`RequestLimits`: the body is read (at most ``max_body_bytes``, else 413) before anything
  parses it; a JSON body (``application/json``, ``*+json`` or no content type) must be strict
  UTF-8 and nested at most ``max_json_depth`` deep.  The checked body is replayed to the app and
  kept in the scope for the audit.
* :func:`heavy_analysis`: a dependency that lets at most ``max_concurrent_analyses`` fits,
  suggestions and diagnoses run at once; beyond, 429 with ``Retry-After``.
* :func:`document_errors`: the OpenAPI document lists every error answer of every operation with
  the error schema.
"""

from __future__ import annotations

import errno
import logging
import re
import sqlite3

import numpy as np
from fastapi import Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from service.errors import (AnalysisWorkerError, AuditError, BusyError, ControlError, FitError, InputError, LimitError, LinkError,
                            NotFoundError, RateLimitError, RequestTooLargeError, StateError, StoreError,
                            StoreFullError, UnauthorizedError, XymountError)

log = logging.getLogger("service.api")

SCOPE_BODY = "xymount.body"
SCOPE_AUTHORISED = "xymount.authorised"


class ErrorBody(BaseModel):
    """Every error answer of the API."""

    error: str
    message: str


# --- mapping ----------------------------------------------------------------------------------
def status_for(exc: BaseException) -> int:
    if isinstance(exc, UnauthorizedError):
        return 401
    if isinstance(exc, NotFoundError):
        return 404
    if isinstance(exc, RequestTooLargeError):
        return 413
    if isinstance(exc, RateLimitError):
        return 429
    if isinstance(exc, StateError):
        return 409
    if isinstance(exc, (LimitError, InputError, FitError)):
        return 422
    if isinstance(exc, (LinkError, AnalysisWorkerError)):
        return 503
    if isinstance(exc, ControlError):
        return 409
    if isinstance(exc, StoreFullError) or (isinstance(exc, AuditError) and exc.full):
        return 507
    if isinstance(exc, StoreError):
        return 503
    if isinstance(exc, (RecursionError, UnicodeDecodeError, OverflowError)):
        return 422
    if isinstance(exc, sqlite3.Error):
        return 507 if getattr(exc, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL else 503
    if isinstance(exc, OSError):
        return 507 if exc.errno in (errno.ENOSPC, errno.EDQUOT) else 503
    if isinstance(exc, MemoryError):
        return 503
    return 500


def error_kind(exc: BaseException) -> str:
    if isinstance(exc, UnauthorizedError):
        return "unauthorized"
    if isinstance(exc, BusyError):
        return "busy"
    if isinstance(exc, RateLimitError):
        return "too_many_requests"
    if not isinstance(exc, XymountError):
        return {422: "input_error", 503: "unavailable", 507: "disk_full"}.get(status_for(exc), "internal_error")
    name = type(exc).__name__
    out = []
    for i, ch in enumerate(name.removesuffix("Error")):
        if ch.isupper() and i:
            out.append("_")
        out.append(ch.lower())
    return "".join(out) + "_error"


def _message(exc: BaseException, status: int) -> str:
    if isinstance(exc, XymountError):
        return str(exc)[:2000]
    if isinstance(exc, RecursionError):
        return "the request is nested too deeply"
    if isinstance(exc, UnicodeDecodeError):
        return "the request is not valid UTF-8 text"
    if isinstance(exc, OverflowError):
        return "a number in the request is too large"
    if status == 507:
        return "the disk is full: the service cannot write; free space in its data directory"
    if status == 503:
        return "the service cannot do that now (a resource is failing; the details are in the server log)"
    return "internal error in the service; the details are in the server log"


def error_body(kind: str, message: str) -> dict:
    return {"error": kind, "message": message}


def error_response(exc: BaseException) -> JSONResponse:
    status = status_for(exc)
    headers = {}
    if isinstance(exc, RateLimitError):
        headers["Retry-After"] = str(max(1, int(-(-exc.retry_after_s // 1))))
    if isinstance(exc, UnauthorizedError):
        headers["WWW-Authenticate"] = "Bearer"
    return JSONResponse(error_body(error_kind(exc), _message(exc, status)), status_code=status, headers=headers)


def log_failure(method: str, path: str, exc: BaseException, status: int) -> None:
    """Once per failed request: a traceback for a bug, one line for a failing resource."""
    if status == 500:
        log.error("unexpected error in %s %s", method, path, exc_info=exc)
    elif status >= 500:
        log.error("%s %s failed (%d): %s", method, path, status, exc)


# --- the boundary -----------------------------------------------------------------------------
class ErrorBoundary:
    """Outermost middleware: any exception becomes an answer; the connection stays open."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "lifespan":
            await self.app(scope, receive, self._one_line_lifespan_failure(scope, send))
            return
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        state = {"started": False, "done": False}

        async def send_noting(message):
            if message["type"] == "http.response.start":
                state["started"] = True
            elif message["type"] == "http.response.body" and not message.get("more_body", False):
                state["done"] = True
            await send(message)

        try:
            await self.app(scope, receive, send_noting)
        except Exception as exc:  # the one place where everything is caught
            status = status_for(exc)
            if state["done"]:
                log_failure(scope["method"], scope["path"], exc, 500)
                return
            if state["started"]:
                # Half an answer is on the wire: it cannot be repaired, and only closing the
                # connection tells the client so.
                log_failure(scope["method"], scope["path"], exc, 500)
                raise
            log_failure(scope["method"], scope["path"], exc, status)
            await error_response(exc)(scope, receive, send_noting)


    @staticmethod
    def _one_line_lifespan_failure(scope, send):
        """Starlette reports a failed start with the whole traceback; the server logs one line instead."""
        async def send_one_line(message):
            if message["type"] == "lifespan.startup.failed":
                app = scope.get("app")
                cause = getattr(getattr(app, "state", None), "startup_error", None)
                message = dict(message, message=f"cannot start: {cause}" if cause else "cannot start")
            await send(message)
        return send_one_line


# --- body limits ------------------------------------------------------------------------------
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_OPEN = np.zeros(256, dtype=np.int8)
_OPEN[[ord("["), ord("{")]] = 1
_OPEN[[ord("]"), ord("}")]] = -1


def json_depth(body: bytes) -> int:
    """How deeply ``body`` (JSON text) nests arrays and objects, without parsing it."""
    stripped = _JSON_STRING.sub(b'""', body)
    if not stripped:
        return 0
    delta = _OPEN[np.frombuffer(stripped, dtype=np.uint8)]
    return int(np.cumsum(delta, dtype=np.int64).max(initial=0))


def is_json(content_type: str) -> bool:
    media = content_type.split(";")[0].strip().lower()
    return media in ("", "application/json") or media.endswith("+json")


class RequestLimits:
    """413 beyond ``max_body_bytes``; a JSON body must be strict UTF-8, at most ``max_json_depth`` deep."""

    def __init__(self, app, *, max_body_bytes: int, max_json_depth: int) -> None:
        self.app = app
        self.max_body_bytes = int(max_body_bytes)
        self.max_json_depth = int(max_json_depth)

    def _too_large(self) -> RequestTooLargeError:
        return RequestTooLargeError(f"the request body is larger than {self.max_body_bytes} bytes, the limit "
                                    "(api.max_body_bytes in the configuration)", self.max_body_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                declared_n = int(declared)
            except ValueError:
                declared_n = -1
            if declared_n < 0:
                await error_response(InputError("the Content-Length header is not a whole number"))(scope, receive, send)
                return
            if declared_n > self.max_body_bytes:
                await self._drain(receive)
                await error_response(self._too_large())(scope, receive, send)
                return
        body = bytearray()
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body.extend(message.get("body", b""))
            more = message.get("more_body", False)
            if len(body) > self.max_body_bytes:
                if more:
                    await self._drain(receive)
                await error_response(self._too_large())(scope, receive, send)
                return
        body = bytes(body)
        content_type = headers.get(b"content-type", b"").decode("latin-1")
        if body and is_json(content_type):
            problem = self._check_json(body)
            if problem is not None:
                await error_response(InputError(problem))(scope, receive, send)
                return
        scope[SCOPE_BODY] = body
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    def _check_json(self, body: bytes) -> str | None:
        try:
            body.decode("utf-8", "strict")
        except UnicodeDecodeError as exc:
            return (f"the JSON body is not valid UTF-8 (byte 0x{body[exc.start]:02x} at offset {exc.start}); "
                    "send UTF-8 text")
        depth = json_depth(body)
        if depth > self.max_json_depth:
            return (f"the JSON body nests {depth} levels deep; at most {self.max_json_depth} are accepted "
                    "(api.max_json_depth)")
        return None

    async def _drain(self, receive, limit: int = 64 * 1024 * 1024) -> None:
        """Read and drop what the client still sends (bounded), so the connection can be reused."""
        seen = 0
        while seen <= limit:
            message = await receive()
            if message["type"] != "http.request":
                return
            seen += len(message.get("body", b""))
            if not message.get("more_body", False):
                return


# --- query parameters -------------------------------------------------------------------------
def declared_query_names(app, path: str, method: str) -> frozenset[str] | None:
    """The query parameters the OpenAPI document declares for the operation at ``path`` (None: none found)."""
    from service.api.gate import path_pattern

    table = app.state.__dict__.get("_query_table")
    if table is None:
        table = []
        for template, operations in app.openapi().get("paths", {}).items():
            for m, op in operations.items():
                if isinstance(op, dict):
                    names = frozenset(p["name"] for p in op.get("parameters", []) if p.get("in") == "query")
                    table.append((template.count("{"), path_pattern(template), m.upper(), names))
        table.sort(key=lambda row: row[0])  # /models/active before /models/{model_id}
        app.state.__dict__["_query_table"] = table
    for _, pattern, m, names in table:
        if m == method and pattern.match(path):
            return names
    return None


async def refuse_unknown_query(request: Request) -> None:
    """App-wide dependency: a query parameter the operation does not declare is a 422, not ignored
    (a misspelt option must not silently give a different answer).  A stop is never refused."""
    from service.api.gate import ALWAYS_RUN

    if not request.query_params or (request.method, request.url.path) in ALWAYS_RUN:
        return
    names = declared_query_names(request.app, request.url.path, request.method)
    if names is None:
        return
    unknown = sorted(set(request.query_params) - names)
    if unknown:
        shown = ", ".join(repr(u[:40]) for u in unknown[:5])
        raise InputError(f"unknown query parameter(s) {shown}; this call takes "
                         + (", ".join(sorted(names)) if names else "none"))


# --- heavy work -------------------------------------------------------------------------------
class AnalysisSlots:
    """At most ``limit`` heavy analyses accepted at once (they run in the analysis workers)."""

    def __init__(self, limit: int, retry_after_s: float = 5.0) -> None:
        self.limit = int(limit)
        self.retry_after_s = float(retry_after_s)
        self.in_use = 0

    def acquire(self) -> None:
        if self.in_use >= self.limit:
            raise BusyError(f"{self.in_use} analyses are running, the most at once (api.max_concurrent_analyses); "
                            f"try again in {self.retry_after_s:g} s", self.retry_after_s)
        self.in_use += 1

    def release(self) -> None:
        self.in_use -= 1


async def heavy_analysis(request: Request):
    """Dependency: a slot for a fit, suggestion or diagnosis for the request's lifetime (else 429)."""
    slots: AnalysisSlots = request.app.state.analysis_slots
    slots.acquire()
    try:
        yield
    finally:
        slots.release()


# --- OpenAPI ----------------------------------------------------------------------------------
_DESCRIPTIONS = {
    "401": "missing or wrong bearer token (nothing was done)",
    "404": "no such id, resource or route",
    "409": "not allowed in the current state",
    "413": "request body larger than the configured limit",
    "422": "invalid input: the message says which field and why",
    "429": "too many requests (analyses running, or refused authentication): see Retry-After",
    "503": "the link to the mount or the database is failing, the service is starting, or an analysis "
           "worker stopped (send it again)",
    "507": "the disk is full: nothing could be written (and the command was not run)",
}


def document_errors(openapi: dict) -> dict:
    """Add the error answers to every operation of an OpenAPI document (in place; returned)."""
    openapi.setdefault("components", {}).setdefault("schemas", {})["ErrorBody"] = ErrorBody.model_json_schema()
    for schemas in ("HTTPValidationError", "ValidationError"):
        openapi["components"]["schemas"].pop(schemas, None)
    ref = {"$ref": "#/components/schemas/ErrorBody"}
    for path, operations in openapi.get("paths", {}).items():
        for method, op in operations.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            codes = ["404", "413", "422", "503"]
            if op.get("security"):
                codes += ["401", "429"]
            if method.lower() not in ("get", "head", "options"):
                codes += ["409", "507"]
            if op.get("x-heavy"):
                codes.append("429")
            for code in sorted(set(codes)):
                response = {"description": _DESCRIPTIONS[code], "content": {"application/json": {"schema": ref}}}
                if code == "429":
                    response["headers"] = {"Retry-After": {"description": "seconds to wait",
                                                           "schema": {"type": "integer"}}}
                op["responses"][code] = response
    return openapi
