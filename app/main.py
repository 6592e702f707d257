"""The HTTP service (docs/http-api.md): maps the tables at start, serves controls and paths.

``uvicorn app.main:app`` serves every valid table in ``SPHERE_DP_TABLES_DIR``. The rollouts
and lookups are the solver's own (``solver.plan.policy``, ``solver.plan.rollout``); nothing here
builds tables. Errors are JSON: 404 for an unknown table, 413 for a batch or body over its limit,
422 naming the field and the bound for any bad input. A state inside the admissible region
that cannot reach the goal in time is a 200 with ``feasible: false``.
"""

from __future__ import annotations

from importlib import metadata

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from app.auth import Tokens
from app.errors import HANDLERS
from app.heavy import HeavyWork
from app.jobs import Jobs
from app.middleware import Guard, Metrics, configure_logging
from app.registry import Registry
from app.routes import builds, controls, operations, paths, tables
from app.service import Service, lifespan
from app.settings import Settings

VERSION = metadata.version("sphere-dp")  # pyproject.toml's, as installed


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    configure_logging(settings.log_level)
    app = FastAPI(
        title="sphere-dp",
        version=VERSION,
        description=__doc__,
        lifespan=lifespan,
        exception_handlers=HANDLERS,
        debug=False,
        redirect_slashes=False,  # a redirect's Location would come from the client's Host
        docs_url=None,  # /docs in app.routes.operations, without a CDN
        redoc_url=None,
    )
    metrics = Metrics()
    tokens = Tokens.from_settings(settings)
    app.state.service = Service(
        settings=settings,
        registry=Registry(settings.tables_dir),
        heavy_work=HeavyWork(settings.max_heavy, settings.heavy_threads, settings.heavy_wait_s),
        metrics=metrics,
        tokens=tokens,
        jobs=Jobs(settings.tables_dir, settings),
    )
    app.add_middleware(
        Guard,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_s=settings.body_timeout_s,
        metrics=metrics,
        read_tokens=tokens if settings.protect_reads else None,
    )
    # Routes match in this order: the hot ones first. They are added to the app's own router,
    # not included from routers of their own: FastAPI (0.168) keeps an included router nested,
    # and matching a request through it cost ~35 µs (a quarter of a control's time in-process).
    router = app.router
    operations.add_liveness(router)
    controls.add_control(router)
    app.mount("/static", StaticFiles(directory=operations.STATIC_DIR), name="static")
    app.mount("/docs/assets", StaticFiles(directory=operations.DOCS_ASSETS), name="docs-assets")
    operations.add_routes(router)
    tables.add_routes(router)
    controls.add_batch(router, settings)
    paths.add_routes(router)
    builds.add_routes(router)
    return app


app = create_app()
