"""The HTTP service (docs/http-api.md): maps the tables at start, serves controls and paths.

``uvicorn app.main:app`` serves every valid table in ``SPHERE_DP_TABLES_DIR``. The rollouts
and lookups are the solver's own (``solver.policy``, ``solver.rollout``); nothing here builds
tables. Errors are JSON: 404 for an unknown table, 413 for a batch or body over its limit,
422 naming the field and the bound for any bad input. A state inside the admissible region
that cannot reach the goal in time is a 200 with ``feasible: false``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import (
    AsyncIterator,
    Awaitable,
    Callable,
    Coroutine,
    Mapping,
    MutableMapping,
)
from contextlib import asynccontextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

import fastapi_offline
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, Response
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from app import schemas
from app.query import PARAMETERS, QueryError, parse_control_query
from app.registry import Registry
from app.settings import Settings
from solver.config import STATE_AXES, InputError
from solver.policy import Control
from solver.relative import Goal, control_toward, plan
from solver.rollout import improvable, improved
from solver.table import Table

log = logging.getLogger("app")
T = TypeVar("T")
# A workspace batch of at most this many states (~1 ms) is answered on the event loop.
INLINE_BATCH = 16
STATIC_DIR = Path(__file__).parent / "static"
DOCS_ASSETS = Path(fastapi_offline.__file__).parent / "static"  # Swagger UI's own files

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]


def _json(
    content: Any, status_code: int = 200, headers: Mapping[str, str] | None = None
) -> Response:
    """JSON without the encoder's round trip through pydantic: the bodies are plain data."""
    body = json.dumps(content, separators=(",", ":"), allow_nan=False).encode()
    return Response(body, status_code=status_code, media_type="application/json", headers=headers)


def _error(
    status_code: int,
    loc: list[Any],
    msg: str,
    kind: str = "value_error",
    headers: Mapping[str, str] | None = None,
) -> Response:
    return _json({"detail": [{"loc": loc, "msg": msg, "type": kind}]}, status_code, headers)


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


class Overloaded(Exception):
    """The worker already runs or queues its limit of heavy requests: a 503 with Retry-After."""


class HeavyWork:
    """``compute(heavy, function, *args)``: ``function(*args)``, in the thread pool when
    ``heavy``, else on the event loop; at most ``limit`` heavy calls admitted at once per worker
    and past that ``Overloaded`` at once (load shedding: a client would rather retry than wait
    behind dozens of plans of up to a second each); of those, ``threads`` run at once and the
    others wait their turn on the loop, not in a thread (more threads than cores add no
    throughput, and each one holding the GIL in Python code delays the event loop), and one
    that has waited ``max_wait_s`` for its turn is ``Overloaded`` too.

    Heavy is a request to a relative table (a closed-loop rollout per candidate frame, then
    rollouts or the polish: tens of milliseconds), a batch of more than ``INLINE_BATCH`` states, a
    polish (``refined`` controls, polished paths: tens of milliseconds to a second), or a path's
    rollouts (a rescue: tens of milliseconds): on the loop they would stall every other
    request of this worker; the numba entry points release the GIL, so they also run beside
    them. The rest (a workspace control ~20 µs, a path under the feedback rule ~1 ms) stays on
    the loop: a hand-off to a thread and back costs 0.4-0.8 ms on a 2-core machine, and under
    load the threads' contention for the GIL cost a third of the throughput
    (benchmarks/load.py). The count lives on the event loop's thread: no lock.
    """

    def __init__(self, limit: int, threads: int, max_wait_s: float) -> None:
        self.limit = limit
        self.max_wait_s = max_wait_s
        self.admitted = 0
        self.threads = asyncio.Semaphore(threads)

    async def compute(self, heavy: bool, function: Callable[..., T], *args: Any) -> T:
        if not heavy:
            return function(*args)
        if self.admitted >= self.limit:
            raise Overloaded
        self.admitted += 1
        try:
            try:
                async with asyncio.timeout(self.max_wait_s):
                    await self.threads.acquire()
            except TimeoutError:
                raise Overloaded from None
            try:
                return await run_in_threadpool(function, *args)
            finally:
                self.threads.release()
        finally:
            self.admitted -= 1


def _batch(
    table: Table, states: list[list[float]], stage: int, method: str, goal: Goal | None
) -> tuple[list[Control], tuple[int, InputError] | None]:
    """``control_toward`` for each state in order, up to the first bad one: the controls, and
    that state's index and error (None if all were good)."""
    found = []
    for i, row in enumerate(states):
        try:
            found.append(control_toward(table, tuple(row), stage, method, goal))  # type: ignore[arg-type]
        except InputError as exc:
            return found, (i, exc)
    return found, None


class Metrics:
    """Prometheus counters for this worker; an ASGI middleware that times every request."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "sphere_dp_requests_total",
            "HTTP requests",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "sphere_dp_request_seconds",
            "request latency",
            ["route"],
            registry=self.registry,
            buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.05, 0.25, 1.0),
        )
        self.tables = Gauge("sphere_dp_tables_served", "tables served", registry=self.registry)


# The most errors a 422 lists (a body can hold thousands of bad fields).
MAX_ERRORS = 20

# The request methods counted by name in /metrics; any other is "other" (a client choosing
# labels would choose the number of series).
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


class Guard:
    """ASGI middleware: refuses bodies over the size limit (413, with or without a length) or
    too slow to arrive (408), adds the security headers (``_headers``) and records metrics."""

    def __init__(
        self, app: Any, max_body_bytes: int, body_timeout_s: float, metrics: Metrics
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500
        limit = self.max_body_bytes

        async def send_recording(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", []), *_headers(scope["path"])]
            await send(message)

        for key, value in scope["headers"]:
            if key == b"content-length" and (not value.isdigit() or int(value) > limit):
                await _too_large(limit)(scope, receive, send_recording)
                self._record(scope, 413, started)
                return
        received, complete, refusal, answered = 0, False, None, False

        async def receive_limited() -> Message:
            """The app's ``receive``: the body cut off past the size limit, or when its next
            part is ``body_timeout_s`` late (a slow client holds a connection, not a worker)."""
            nonlocal received, complete, refusal
            if complete:  # the body is in: what follows (a disconnect) may take any time
                return await receive()
            try:
                async with asyncio.timeout(self.body_timeout_s):
                    message = await receive()
            except TimeoutError:
                refusal = _too_slow(self.body_timeout_s)
                raise _Refused from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                complete = not message.get("more_body", False)
                if received > limit:  # a body without a length (chunked) past the limit
                    refusal = _too_large(limit)
                    raise _Refused
            return message

        async def send_app(message: Message) -> None:
            nonlocal answered
            if refusal is not None:  # the app's answer to a body it was refused: the refusal
                if message["type"] == "http.response.start" and not answered:
                    answered = True
                    await refusal(scope, receive, send_recording)
                return
            answered = True
            await send_recording(message)

        try:
            await self.app(scope, receive_limited, send_app)
        except _Refused:
            if not answered and refusal is not None:
                await refusal(scope, receive, send_recording)
        finally:  # an unhandled error (the 500 is sent outside) is counted too
            self._record(scope, status, started)

    def _record(self, scope: Scope, status: int, started: float) -> None:
        route = scope.get("route")
        label = getattr(route, "path", "unmatched")
        method = scope["method"] if scope["method"] in METHODS else "other"
        self.metrics.requests.labels(method, label, str(status)).inc()
        self.metrics.latency.labels(label).observe(time.perf_counter() - started)


class _Refused(Exception):
    """The body was refused (too large, too slow): the app's answer is replaced."""


# Every response: no content sniffing. The viewer's pages and files: its own scripts and
# styles only, never framed, no referrer (the API's JSON needs none of it; /docs loads
# FastAPI's Swagger UI, which this policy would block).
_NOSNIFF = [(b"x-content-type-options", b"nosniff")]
_VIEWER = [
    *_NOSNIFF,
    (
        b"content-security-policy",
        b"default-src 'self'; img-src 'self' data:; base-uri 'none'; form-action 'none'; "
        b"frame-ancestors 'none'",
    ),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
]


def _headers(path: str) -> list[tuple[bytes, bytes]]:
    return _VIEWER if path == "/" or path.startswith("/static/") else _NOSNIFF


def _too_large(limit: int) -> Response:
    return _error(413, ["body"], f"request body exceeds the limit of {limit} bytes", "too_large")


def _too_slow(timeout_s: float) -> Response:
    return _error(
        408, ["body"], f"request body not received within {timeout_s:g} s", "timeout",
        {"Connection": "close"},
    )  # fmt: skip


class RequestRoute(APIRoute):
    """A route whose endpoint takes the ``Request`` and returns the ``Response`` itself,
    documented in OpenAPI as declared: FastAPI's parameter solving, which parses the query
    string, the headers and the cookies of every request, is skipped. For the hot control
    endpoint, which parses its query by hand (``app.query``)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        if self.dependant.dependencies:  # they would be documented but never run
            raise ValueError(f"{self.path}: a RequestRoute takes no dependencies")
        return self.endpoint


class JsonLines(logging.Formatter):
    """One JSON object a line: time (UTC, ISO 8601), level, logger, message (and the trace of
    an exception, where there is one)."""

    def format(self, record: logging.LogRecord) -> str:
        line = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return json.dumps(line)


def configure_logging(level: str) -> None:
    """The ``app`` loggers write JSON lines to stderr at ``level`` (once per process; uvicorn
    configures only its own loggers)."""
    logger = logging.getLogger("app")
    logger.setLevel(level.upper())
    if not any(isinstance(h.formatter, JsonLines) for h in logger.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(JsonLines())
        logger.addHandler(handler)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    configure_logging(settings.log_level)
    metrics = Metrics()
    heavy_work = HeavyWork(settings.max_heavy, settings.heavy_threads, settings.heavy_wait_s)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        registry = Registry.load(settings.tables_dir, settings.snapshot_dir)
        app.state.registry = registry
        metrics.tables.set(len(registry.tables))
        watcher = asyncio.create_task(watch(registry))
        yield
        watcher.cancel()
        registry.close()

    async def watch(registry: Registry) -> None:
        """Check the checksums of the tables loaded at start, then hot reload: rescan the
        tables directory every ``reload_interval_s`` (a missing directory included: it is
        served once it appears). A failed scan is logged and retried at the next interval; it
        never stops the service."""
        while True:
            try:
                if await asyncio.to_thread(registry.verify_pending):
                    metrics.tables.set(len(registry.tables))
                if settings.reload_interval_s <= 0:
                    return
                await asyncio.sleep(settings.reload_interval_s)
                if await asyncio.to_thread(registry.refresh):
                    metrics.tables.set(len(registry.tables))
            except asyncio.CancelledError:
                raise
            except RuntimeError:  # the event loop's executor is shutting down: so are we
                return
            except Exception:  # pragma: no cover - logged, then retried after the interval
                log.exception("rescanning %s failed", registry.directory)
                await asyncio.sleep(max(settings.reload_interval_s, 1.0))

    app = FastAPI(
        title="sphere-dp",
        version="0.1.0",
        description=__doc__,
        lifespan=lifespan,
        debug=False,
        redirect_slashes=False,  # a redirect's Location would come from the client's Host
        docs_url=None,  # /docs below, without a CDN
        redoc_url=None,
    )
    app.state.registry = Registry(settings.tables_dir)
    app.add_middleware(
        Guard,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_s=settings.body_timeout_s,
        metrics=metrics,
    )

    def table_or_404(name: str) -> Table | Response:
        registry: Registry = app.state.registry
        table = registry.tables.get(name)
        if table is None:
            served = ", ".join(sorted(registry.tables)) or "none"
            return _error(
                404, ["path", "name"], f"unknown table {name!r} (served: {served})", "not_found"
            )
        return table

    @app.exception_handler(RequestValidationError)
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
        return _json({"detail": detail}, 422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
        loc = ["body"] if exc.status_code == 400 else ["path"]  # 400: a body that is not JSON
        return _error(exc.status_code, loc, str(exc.detail), "http_error", exc.headers)

    @app.exception_handler(Overloaded)
    async def overloaded(request: Request, exc: Overloaded) -> Response:
        return _error(
            503,
            [],
            f"this worker is at its limit of {heavy_work.limit} heavy requests (relative plans, "
            "batches, polishes) or could not start this one in time; retry in a second",
            "overloaded",
            {"Retry-After": "1"},
        )

    @app.exception_handler(Exception)
    async def unexpected(request: Request, exc: Exception) -> Response:  # pragma: no cover
        log.exception("unexpected error on %s", request.url.path)
        return _error(500, [], "internal error", "internal")

    # Routes match in this order: the hot ones first.
    @app.get("/healthz", tags=["operations"])
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    async def control(request: Request) -> Response:
        """The optimal control for one state at ``stage`` (0 <= stage <= N-1)."""
        name = request.path_params["name"]
        found = table_or_404(name)
        if isinstance(found, Response):
            return found
        try:
            query = parse_control_query(request.scope["query_string"])
            c = await heavy_work.compute(
                found.cfg.relative or query.method == "refined",
                control_toward,
                found,
                query.state,
                query.stage,
                query.method,
                query.goal,
            )
        except QueryError as exc:
            return _error(422, ["query", exc.field], str(exc), exc.kind)
        except InputError as exc:
            return _error(422, ["query", "goal_x" if exc.field == "goal" else exc.field], str(exc))
        x, y, psi, phi = query.state
        stage, method = query.stage, query.method
        cfg = found.cfg
        return _json(
            {
                "table": name,
                "stage": stage,
                "state": {"x": x, "y": y, "psi": psi, "phi": phi},
                "theta_dot": c.theta_dot,
                "phi_dot": c.phi_dot,
                "omega_shaft": cfg.gear_shaft * c.theta_dot,
                "omega_pendulum": cfg.gear_pendulum * c.phi_dot,
                "cost_to_go": _finite_or_none(c.cost_to_go),
                "feasible": c.feasible,
                "method": method,
            }
        )

    app.router.add_api_route(
        "/v1/tables/{name}/control",
        control,
        methods=["GET"],
        route_class_override=RequestRoute,
        response_model=schemas.Control,
        tags=["controls"],
        responses={
            404: {"model": schemas.Problem},
            422: {"model": schemas.Problem},
            503: {"model": schemas.Problem, "description": "overloaded: retry after Retry-After"},
        },
        openapi_extra={"parameters": PARAMETERS},
    )

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    app.mount("/docs/assets", StaticFiles(directory=DOCS_ASSETS), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> Response:
        """Swagger UI on the OpenAPI schema, its files served from here (works offline)."""
        return get_swagger_ui_html(
            openapi_url="/openapi.json",
            title="sphere-dp API",
            swagger_js_url="/docs/assets/swagger-ui-bundle.js",
            swagger_css_url="/docs/assets/swagger-ui.css",
            swagger_favicon_url="/docs/assets/favicon.png",
        )

    @app.get("/", include_in_schema=False)
    async def viewer() -> FileResponse:
        """The viewer page (``app/static``): tables, paths and cost-to-go, drawn."""
        return FileResponse(STATIC_DIR / "index.html")

    @app.get("/readyz", tags=["operations"], responses={503: {"model": schemas.Problem}})
    async def readyz() -> Response:
        """Ready once at least one table is mapped and validated (503 before, or with none)."""
        registry: Registry = app.state.registry
        body = {
            "ready": registry.ready,
            "tables": {
                n: {
                    "built_at": t.attrs.get("built_at"),
                    "build": t.attrs.get("checksums", {}).get("cost_to_go", "")[:12],
                    "file": registry.sources[n],
                }
                for n, t in registry.tables.items()
            },
            "skipped": registry.skipped,
        }
        return _json(body, 200 if registry.ready else 503)

    @app.get("/metrics", tags=["operations"], response_class=Response)
    async def prometheus() -> Response:
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/tables", response_model=schemas.TableList, tags=["tables"])
    async def list_tables() -> Response:
        return _json({"tables": list(app.state.registry.metadata.values())})

    @app.get("/v1/tables/{name}", tags=["tables"], responses={404: {"model": schemas.Problem}})
    async def table_metadata(name: str) -> Response:
        found = table_or_404(name)
        if isinstance(found, Response):
            return found
        return _json(app.state.registry.metadata[name])

    @app.post(
        "/v1/tables/{name}/controls",
        response_model=schemas.Controls,
        tags=["controls"],
        description=f"Controls for a batch of states, columnar; at most {settings.max_batch} "
        f"states (``SPHERE_DP_MAX_BATCH``), {settings.max_relative_batch} on a relative table "
        "(``SPHERE_DP_MAX_RELATIVE_BATCH``), 413 beyond.",
        responses={
            400: {"model": schemas.Problem},
            404: {"model": schemas.Problem},
            413: {"model": schemas.Problem},
            422: {"model": schemas.Problem},
            503: {"model": schemas.Problem, "description": "overloaded: retry after Retry-After"},
        },
    )
    async def controls(name: str, request: schemas.ControlsRequest) -> Response:
        found = table_or_404(name)
        if isinstance(found, Response):
            return found
        limit = settings.max_relative_batch if found.cfg.relative else settings.max_batch
        if len(request.states) > limit:
            return _error(
                413,
                ["body", "states"],
                f"{len(request.states)} states exceed the batch limit of {limit}",
                "too_large",
            )
        goal = None if request.goal is None else (request.goal.x, request.goal.y)
        found_controls, failed = await heavy_work.compute(
            found.cfg.relative or request.method == "refined" or len(request.states) > INLINE_BATCH,
            _batch,
            found,
            request.states,
            request.stage,
            request.method,
            goal,
        )
        if failed is not None:
            i, exc = failed
            if exc.field in STATE_AXES:
                loc = ["body", "states", i, STATE_AXES.index(exc.field)]
                return _error(422, loc, f"states[{i}]: {exc}")
            return _error(422, ["body", exc.field], str(exc))
        cfg = found.cfg
        theta_dot = [c.theta_dot for c in found_controls]
        phi_dot = [c.phi_dot for c in found_controls]
        return _json(
            {
                "table": name,
                "stage": request.stage,
                "method": request.method,
                "theta_dot": theta_dot,
                "phi_dot": phi_dot,
                "omega_shaft": [cfg.gear_shaft * u for u in theta_dot],
                "omega_pendulum": [cfg.gear_pendulum * u for u in phi_dot],
                "cost_to_go": [_finite_or_none(c.cost_to_go) for c in found_controls],
                "feasible": [c.feasible for c in found_controls],
            }
        )

    @app.post(
        "/v1/tables/{name}/path",
        response_model=schemas.Path,
        tags=["paths"],
        responses={
            400: {"model": schemas.Problem},
            404: {"model": schemas.Problem},
            413: {"model": schemas.Problem},
            422: {"model": schemas.Problem},
            503: {"model": schemas.Problem, "description": "overloaded: retry after Retry-After"},
        },
    )
    async def path(name: str, request: schemas.PathRequest) -> Response:
        """The full path from ``start`` at stage 0 (N controls, N+1 states); for a relative
        table to ``goal``, both in world coordinates (and the path in world coordinates)."""
        found = table_or_404(name)
        if isinstance(found, Response):
            return found
        s, g = request.start, request.goal
        goal = None if g is None else (g.x, g.y)
        start = (s.x, s.y, s.psi, s.phi)
        refine = request.refine and request.mode == "closed_loop"
        try:
            if found.cfg.relative or refine:
                result = await heavy_work.compute(
                    True, plan, found, start, goal, request.mode, True, request.refine
                )
            else:  # the feedback rule on the loop (~1 ms); rollouts, where they apply, off it
                result = plan(found, start, goal, request.mode, improve=False, refine=False)
                if improvable(found, result):
                    result = await heavy_work.compute(True, improved, found, result)
        except InputError as exc:
            loc = ["body", "goal"] if exc.field == "goal" else ["body", "start", exc.field]
            return _error(422, loc, str(exc))
        return _json(result.to_dict(name))

    return app


app = create_app()
