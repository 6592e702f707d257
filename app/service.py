"""What the routes share: one ``Service`` per app (``app.state.service``), and its lifespan,
which maps the tables at start and watches their directory."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass

from fastapi import FastAPI, Request

from app.auth import Tokens
from app.errors import TableNotFound
from app.heavy import HeavyWork
from app.jobs import Jobs, Runner
from app.middleware import Metrics
from app.registry import Registry
from app.settings import Settings
from solver.dp.table import Table

log = logging.getLogger("app")


@dataclass
class Service:
    """The state the handlers share (one per app, in ``app.state.service``)."""

    settings: Settings
    registry: Registry  # replaced by the one the lifespan loads (empty until then)
    heavy_work: HeavyWork
    metrics: Metrics
    tokens: Tokens
    jobs: Jobs

    def authorize(self, request: Request, what: str) -> None:
        """Nothing if ``request`` carries a configured token (``app.auth``); else
        ``Unauthorized`` (a 401, or a 403 where writes are off) naming ``what`` it asked."""
        self.tokens.authorize(request.headers, request.url.query, what)

    def table(self, name: str) -> Table:
        """The table ``name``, or ``TableNotFound`` (a 404). Called by the handlers, not a
        FastAPI dependency: those are solved before the body is validated, and a bad body to
        an unknown table is answered with the body's errors (422)."""
        table = self.registry.tables.get(name)
        if table is None:
            raise TableNotFound(name, self.registry.tables)
        return table


def service_of(request: Request) -> Service:
    """The app's ``Service`` (read from its state rather than solved as a FastAPI dependency:
    that costs a route ~25 µs a request)."""
    return request.app.state.service


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    service: Service = app.state.service
    settings = service.settings
    registry = Registry.load(settings.tables_dir, settings.snapshot_dir)
    service.registry = registry
    service.metrics.tables.set(len(registry.tables))
    watcher = asyncio.create_task(watch(service))
    runner = Runner(service.jobs)  # builds on request, run by one worker of the service
    runner.start()
    yield
    watcher.cancel()
    runner.stop()  # on the loop: shutting down, it has nothing else to do
    registry.close()


async def watch(service: Service) -> None:
    """Check the checksums of the tables loaded at start, then hot reload: rescan the
    tables directory every ``reload_interval_s`` (a missing directory included: it is
    served once it appears). A failed scan is logged and retried at the next interval; it
    never stops the service."""
    registry, metrics = service.registry, service.metrics
    interval = service.settings.reload_interval_s
    while True:
        try:
            if await asyncio.to_thread(registry.verify_pending):
                metrics.tables.set(len(registry.tables))
            if interval <= 0:
                return
            await asyncio.sleep(interval)
            if await asyncio.to_thread(registry.refresh):
                metrics.tables.set(len(registry.tables))
        except asyncio.CancelledError:
            raise
        except RuntimeError:  # the event loop's executor is shutting down: so are we
            return
        except Exception:  # pragma: no cover - logged, then retried after the interval
            log.exception("rescanning %s failed", registry.directory)
            await asyncio.sleep(max(interval, 1.0))
