"""The HTTP server: uvicorn with the service's limits (``python -m app``, the Docker image).

uvicorn times out only idle keep-alive connections; a client that sends a request's head a
byte at a time holds its socket (and a file descriptor) for as long as it likes.
``HeadTimeout`` is uvicorn's h11 protocol with a deadline on every request's head (request
line and headers): ``head_timeout_s`` from the connection or from the previous response. A
request body's pace is the app's (``app.middleware.Guard``: a 408); the number of connections and
requests at once is uvicorn's ``limit_concurrency`` (a 503 past it).
"""

from __future__ import annotations

import asyncio
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from app.settings import Settings


class HeadTimeout(H11Protocol):
    """uvicorn's h11 protocol; a connection whose next request's head is not all in within
    ``head_timeout_s`` is closed."""

    head_timeout_s = Settings().head_timeout_s  # read in every worker, from its environment

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._head_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._expect_head()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head()
        super().connection_lost(exc)

    def handle_events(self) -> None:
        super().handle_events()
        if self.cycle is not self._waiting_after:  # a request's head is in: it is served
            self._cancel_head()

    def on_response_complete(self) -> None:
        self._expect_head()  # first: a pipelined request handled within cancels it
        super().on_response_complete()

    def _expect_head(self) -> None:
        self._cancel_head()
        self._waiting_after = self.cycle  # the request served last (None on a new connection)
        self._head_timer = self.loop.call_later(self.head_timeout_s, self._head_too_slow)

    def _cancel_head(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_too_slow(self) -> None:
        self._head_timer = None
        if self.cycle is self._waiting_after and not self.transport.is_closing():
            self.transport.close()


def run(settings: Settings) -> None:
    """Serve ``app.main:app`` with ``settings``' address, workers and limits."""
    options: dict[str, Any] = {
        "host": settings.host,
        "port": settings.port,
        "workers": settings.workers,
        "log_level": settings.log_level,
        "access_log": False,
        "proxy_headers": False,
        "http": HeadTimeout,
        "limit_concurrency": settings.max_connections,
        "timeout_keep_alive": settings.keep_alive_s,
    }
    uvicorn.run("app.main:app", **options)
