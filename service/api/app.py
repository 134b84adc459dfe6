"""The FastAPI application: lifespan, middleware (the error path, limits, security, audit).

:func:`create_app` builds the app for one configuration.  The command cycle is not here: it runs
in the controller process (:mod:`service.control.server`), and this process talks to it through
a :class:`~service.control.client.ControllerClient` on its Unix socket.  The lifespan owns this
process's resources: it opens the database, attaches to the controller (and re-attaches by
itself if the connection drops), installs the stored active model in the controller when it
does not have it, resumes interrupted calibration runs, and on the way out closes them all.
Stopping the controller (which stops a moving mount) is the job of whoever started it.

The request path, outermost first (every route, also the ones added later, gets all of it):
:class:`~service.api.guard.ErrorBoundary` (any exception becomes a JSON error, logged once, the
connection stays usable), :class:`~service.api.guard.RequestLimits` (body size, strict UTF-8,
JSON depth), :class:`~service.api.gate.SecurityAndAudit` (bearer token, refused-call rate limit,
audit before the command runs), then the routes; errors the routes raise map to status codes in
:func:`~service.api.guard.status_for`, here and only here.  Every error body is
``{"error": TYPE, "message": TEXT}``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
from typing import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.api.gate import API_PREFIX, SecurityAndAudit
from service.api.analysis_workers import AnalysisWorkers
from service.api.guard import (AnalysisSlots, ErrorBoundary, RequestLimits, document_errors, error_body,
                               error_kind, error_response, log_failure, status_for)
from service.config import ServiceConfig
from service.control.scheduling import analysis_cpus
from service.errors import InputError, XymountError

log = logging.getLogger(__name__)

__all__ = ["create_app", "status_for", "error_body", "describe_request_errors"]


# --- errors (the mapping itself is service.api.guard.status_for) ------------------------------
def describe_request_errors(errors) -> str:
    parts = []
    for err in errors:
        loc = [str(p)[:60] for p in err.get("loc", ()) if p not in ("body",)]
        where = ".".join(loc)
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden":
            msg = "unknown field"
        elif err.get("type") == "missing":
            msg = "required"
        elif err.get("type") == "json_invalid":
            msg = "the body is not valid JSON"
        parts.append(f"{where}: {msg}" if where else msg)
    text = "; ".join(parts[:20]) + (f"; and {len(parts) - 20} more" if len(parts) > 20 else "")
    return text[:2000] or "the request is not valid"


def install_error_handlers(app: FastAPI) -> None:
    # No handler for Exception here: Starlette would answer and then re-raise it (a second
    # traceback, and uvicorn closes the connection).  ErrorBoundary catches the rest.
    @app.exception_handler(XymountError)
    async def _xymount(request: Request, exc: XymountError):
        log_failure(request.method, request.url.path, exc, status_for(exc))
        return error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        return JSONResponse(error_body("validation_error", describe_request_errors(exc.errors())), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        message = exc.detail if isinstance(exc.detail, str) else "request refused"
        if exc.status_code == 404 and message == "Not Found":
            message = f"there is no {request.method} {request.url.path[:200]} (see /docs)"
        elif exc.status_code == 405:
            allowed = allowed_methods(request.app, request.url.path)
            message = f"{request.method} is not allowed on {request.url.path[:200]} (see /docs)"
            return JSONResponse(error_body("http_error", message), status_code=405,
                                headers={"Allow": ", ".join(allowed)} if allowed else None)
        elif exc.status_code == 400 and message == "There was an error parsing the body":
            return JSONResponse(error_body("input_error", "the body could not be read as JSON"), status_code=422)
        return JSONResponse(error_body("http_error", message), status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))


_kind = error_kind


def allowed_methods(app, path: str) -> list[str]:
    """Every method of every route at ``path`` (Starlette's 405 names only the first route's)."""
    from service.api.gate import path_pattern

    out = set()
    for template, operations in app.openapi().get("paths", {}).items():
        if path_pattern(template).match(path):
            out |= {m.upper() for m in operations if m.lower() in ("get", "post", "put", "patch", "delete")}
    return sorted(out)


# --- the observatory protocols ----------------------------------------------------------------
def protocol_clock(controller) -> Callable[[], float]:
    """UTC (Unix seconds) on the controller's time scale, for the protocol servers."""
    utc_now = getattr(controller, "utc_now", None)
    if utc_now is not None:
        return utc_now
    if hasattr(controller, "time_source"):
        return lambda: controller.time_source.utc_unix_s(getattr(controller, "encoder", None))
    import time

    return time.time


async def start_protocol_servers(app: FastAPI, config: ServiceConfig, protocols) -> list:
    """The telescope that Alpaca and INDI share, and their servers (in the order to close them last-first)."""
    from service.telescope.mount import ProtocolTelescope

    telescope = ProtocolTelescope(config, controller=lambda: app.state.controller, store=lambda: app.state.store,
                                  clock=protocol_clock(app.state.controller),
                                  audit_recorder=lambda: getattr(app.state, "audit", None))
    await telescope.start()
    app.state.telescope = telescope
    started: list = [telescope]
    try:
        if protocols.alpaca_http is not None:
            from service.alpaca.server import AlpacaServer

            alpaca = AlpacaServer(telescope, config, protocols.alpaca_http, protocols.alpaca_discovery)
            await alpaca.start()
            started.append(alpaca)
        if protocols.indi is not None:
            from service.indi.driver import IndiServer

            indi = IndiServer(telescope, config, protocols.indi)
            await indi.start()
            started.append(indi)
    except BaseException:
        for server in reversed(started):
            await server.close()
        raise
    return started


# --- the application --------------------------------------------------------------------------
async def _after_attach(store, controller) -> None:
    """After attaching: a controller that has just started learns what the store remembers (the
    active model, and that the mount was parked); one that kept running keeps its own state."""
    await _install_active_model(store, controller)
    from service.control.states import State

    park = await asyncio.to_thread(store.get_meta, "park_position")
    if park is not None:  # a park position set at run time (POST /park/position, Alpaca SetPark)
        try:
            l_deg, b_deg = (float(v) for v in json.loads(park))
            await controller.set_park_position(l_deg, b_deg)
        except (ValueError, TypeError, XymountError) as exc:
            log.error("the stored park position %s cannot be used (%s); using the configured one", park, exc)
    if controller.sm.state is State.IDLE and controller.target is None \
            and await asyncio.to_thread(store.get_meta, "parked") is not None:
        await controller.set_parked("parked before the service restarted; POST /unpark to move")


async def _install_active_model(store, controller) -> None:
    """Make the controller run the stored active model (a new controller has none)."""
    active = await asyncio.to_thread(store.active_model)
    if active is None:
        if controller.active.id is not None:
            await controller.set_model(None, None, None)
        return
    if controller.active.id == active["id"]:
        return
    from service.pointing.model import PointingModel

    try:
        model = PointingModel.from_json(active["model_json"], f"model {active['id']}")
        await controller.set_model(model, active["id"], active["name"])
        log.info("active pointing model: %s (id %s)", active["name"], active["id"])
    except XymountError as exc:
        log.error("the active model %s cannot be used (%s); running with no model", active["id"], exc)


def describe_startup_error(exc: BaseException) -> str:
    """One line naming why the service could not start (no traceback: a person reads it)."""
    if isinstance(exc, XymountError):
        return str(exc)
    if isinstance(exc, OSError):
        where = f" ({exc.filename})" if exc.filename else ""
        return f"{exc.strerror or exc}{where}"
    return f"{type(exc).__name__}: {exc}"


def create_app(config: ServiceConfig, *, token: str, controller_socket: str | os.PathLike | None = None,
               attach_timeout_s: float = 10.0, protocols=None, on_ready: Callable[[], None] | None = None) -> FastAPI:
    """The service for one configuration, talking to the controller process on ``controller_socket``
    (default ``<data_dir>/run/controller.sock``), which must be started separately (``serve`` does).

    ``protocols`` (a :class:`~service.telescope.sockets.ProtocolSockets`) are the bound sockets of
    the ASCOM Alpaca and INDI servers, which the lifespan starts after attaching to the controller.

    ``on_ready`` is called once everything has started, just before the first request is served
    (``xymount serve`` announces the URL there, never before).  When start-up fails,
    ``app.state.startup_error`` is one line naming the cause.
    """
    if not token or len(token) < 16:
        raise InputError("the API token must have at least 16 characters")
    from service.control.process import default_socket_path

    socket_path = controller_socket or default_socket_path(config.data_dir)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        from service.api.metrics import ServiceMetrics
        from service.control.client import ControllerClient
        from service.store import Store

        from service.audit import AuditRecorder

        store = await asyncio.to_thread(Store, config.data_dir)
        app.state.analysis.start()
        controller = calibration = recorder = None
        protocol_servers: list = []
        try:
            recorder = AuditRecorder(store, max_rows=config.audit.max_rows, max_age_days=config.audit.max_age_days,
                                     secrets=(token,))
            await recorder.start()
            app.state.audit = recorder
            metrics = ServiceMetrics()
            controller = ControllerClient(socket_path, config)
            controller.on_snapshot = metrics.observe_snapshot
            controller.on_attach = lambda client: _after_attach(store, client)
            app.state.metrics = metrics
            if not await controller.start(attach_timeout_s):
                log.error("the API starts without the controller; it reports FAULT until the controller answers")
            app.state.store = store
            app.state.controller = controller
            from service.calibration.runs import CalibrationManager

            calibration = CalibrationManager(store, controller, config)
            app.state.calibration = calibration
            metrics.calibration = calibration
            await calibration.start()  # carries on the runs a restart interrupted
            if protocols is not None:
                protocol_servers = await start_protocol_servers(app, config, protocols)
            yield
        finally:
            for server in reversed(protocol_servers):
                try:
                    await server.close()
                except Exception:  # noqa: BLE001 - the rest must still be closed
                    log.exception("closing %s failed", type(server).__name__)
            if calibration is not None:
                await calibration.close()
            if controller is not None:
                await controller.close()
            if recorder is not None:
                app.state.audit = None
                await recorder.close()
            await app.state.analysis.close()
            await asyncio.to_thread(store.close)

    @contextlib.asynccontextmanager
    async def guarded_lifespan(app: FastAPI):
        started = False
        try:
            async with lifespan(app):
                started = True
                if on_ready is not None:
                    on_ready()
                yield
        except Exception as exc:
            if not started:
                app.state.startup_error = describe_startup_error(exc)
            raise

    from fastapi import Depends

    from service.api.guard import refuse_unknown_query

    app = FastAPI(
        title="xymount",
        dependencies=[Depends(refuse_unknown_query)],
        version="1",
        summary="Real-time control of an X-Y (level-mounting) mount with a pointing model",
        description=(
            "Control the mount (status, slew, track, offset, stop, reset), manage pointing models "
            "(immutable versions; activation is atomic and takes effect at a cycle boundary), and "
            "fit, suggest and diagnose models on star observations.  Angles are degrees, pointing "
            "errors and model terms arcseconds.  Calls that change anything need "
            "'Authorization: Bearer <token>'."),
        lifespan=guarded_lifespan,
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.config = config
    app.state.token = token
    app.state.startup_error = None
    app.state.audit = None
    app.state.analysis_slots = AnalysisSlots(config.api.max_concurrent_analyses, config.api.analysis_retry_after_s)
    app.state.analysis = AnalysisWorkers(config.api.analysis_workers, config.api.analysis_nice,
                                         config.api.analysis_blas_threads,
                                         analysis_cpus(config.api.analysis_cpus, config.cycle.cpu))
    install_error_handlers(app)
    from service.api.routes import build_router

    from service.api.calibration import build_calibration_router
    from service.api.events import build_events_router
    from service.api.web import build_page_router, build_web_router

    app.include_router(build_router(), prefix=API_PREFIX)
    from service.api.metrics import build_metrics_router

    app.include_router(build_metrics_router())
    app.include_router(build_calibration_router(), prefix=API_PREFIX)
    app.include_router(build_events_router(), prefix=API_PREFIX)
    app.include_router(build_web_router(), prefix=API_PREFIX)
    app.include_router(build_page_router())

    # Added innermost first: ErrorBoundary ends up outermost (inside CORS, below).
    app.add_middleware(SecurityAndAudit, token=token, auth_failures_per_minute=config.api.auth_failures_per_minute)
    app.add_middleware(RequestLimits, max_body_bytes=config.api.max_body_bytes,
                       max_json_depth=config.api.max_json_depth)
    app.add_middleware(ErrorBoundary)

    generate_openapi = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            document_errors(generate_openapi())  # FastAPI keeps the document it made in openapi_schema
        return app.openapi_schema

    app.openapi = openapi
    if config.server.cors_origins:
        # Outermost, so that a refused call (401) or any error still carries the headers the
        # browser needs to show its message.
        from starlette.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(config.server.cors_origins),
                           allow_methods=["GET", "POST", "OPTIONS"], allow_headers=["Authorization", "Content-Type"])
    return app
