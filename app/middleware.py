"""What every request passes through: ``Guard`` (the request body's size and time limits, the
security headers, the request metrics, and a token for the API's reads where the settings ask
for one), the worker's ``Metrics``, and its JSON-lines logging."""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from datetime import UTC, datetime
from typing import Any

from fastapi.responses import Response
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from app.auth import Tokens, Unauthorized
from app.responses import problem

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]


class Metrics:
    """Prometheus counters for this worker (``Guard`` times every request; ``/metrics``)."""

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


# The request methods counted by name in /metrics; any other is "other" (a client choosing
# labels would choose the number of series).
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


class Guard:
    """ASGI middleware: refuses bodies over the size limit (413, with or without a length) or
    too slow to arrive (408), adds the security headers (``_headers``) and records metrics."""

    def __init__(
        self,
        app: Any,
        max_body_bytes: int,
        body_timeout_s: float,
        metrics: Metrics,
        read_tokens: Tokens | None = None,
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s
        self.metrics = metrics
        self.read_tokens = read_tokens  # where reads need a token too (protect_reads)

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

        if self.read_tokens is not None and scope["path"].startswith("/v1/"):
            headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]}
            query = scope.get("query_string", b"").decode("latin-1")
            try:
                self.read_tokens.authorize(headers, query, "reading this service")
            except Unauthorized as exc:
                refused = problem(
                    exc.status, ["header", "authorization"], exc.message, "unauthorized",
                    exc.headers,
                )  # fmt: skip
                await refused(scope, receive, send_recording)
                self._record(scope, exc.status, started)
                return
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
    return problem(413, ["body"], f"request body exceeds the limit of {limit} bytes", "too_large")


def _too_slow(timeout_s: float) -> Response:
    return problem(
        408, ["body"], f"request body not received within {timeout_s:g} s", "timeout",
        {"Connection": "close"},
    )  # fmt: skip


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
