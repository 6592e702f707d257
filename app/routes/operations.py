"""Operations: the liveness and readiness probes, Prometheus metrics, the API's docs and the
viewer page."""

from __future__ import annotations

from pathlib import Path

import fastapi_offline
from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.responses import json_response
from app.routes import problems
from app.service import service_of

STATIC_DIR = Path(__file__).parent.parent / "static"
DOCS_ASSETS = Path(fastapi_offline.__file__).parent / "static"  # Swagger UI's own files


async def healthz() -> dict[str, str]:
    return {"status": "ok"}


async def docs() -> Response:
    """Swagger UI on the OpenAPI schema, its files served from here (works offline)."""
    return get_swagger_ui_html(
        openapi_url="/openapi.json",
        title="sphere-dp API",
        swagger_js_url="/docs/assets/swagger-ui-bundle.js",
        swagger_css_url="/docs/assets/swagger-ui.css",
        swagger_favicon_url="/docs/assets/favicon.png",
    )


async def viewer() -> FileResponse:
    """The viewer page (``app/static``): tables, paths and cost-to-go, drawn."""
    return FileResponse(STATIC_DIR / "index.html")


async def readyz(request: Request) -> Response:
    """Ready once at least one table is mapped and validated (503 before, or with none)."""
    registry = service_of(request).registry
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
    return json_response(body, 200 if registry.ready else 503)


async def prometheus(request: Request) -> Response:
    metrics = service_of(request).metrics
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)


def add_liveness(router: APIRouter) -> None:
    router.add_api_route("/healthz", healthz, methods=["GET"], tags=["operations"])


def add_routes(router: APIRouter) -> None:
    """The docs and the viewer page (their files are mounted by ``app.main``), the readiness
    probe and the metrics."""
    router.add_api_route("/docs", docs, methods=["GET"], include_in_schema=False)
    router.add_api_route("/", viewer, methods=["GET"], include_in_schema=False)
    router.add_api_route(
        "/readyz", readyz, methods=["GET"], tags=["operations"], responses=problems(503)
    )
    router.add_api_route(
        "/metrics", prometheus, methods=["GET"], tags=["operations"], response_class=Response
    )
