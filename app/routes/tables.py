"""The tables served: their list and each one's metadata."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app import schemas
from app.responses import json_response
from app.routes import problems
from app.service import service_of


async def list_tables(request: Request) -> Response:
    return json_response({"tables": list(service_of(request).registry.metadata.values())})


async def table_metadata(name: str, request: Request) -> Response:
    service = service_of(request)
    service.table(name)  # a 404 unless it is served
    return json_response(service.registry.metadata[name])


def add_routes(router: APIRouter) -> None:
    router.add_api_route(
        "/v1/tables",
        list_tables,
        methods=["GET"],
        response_model=schemas.TableList,
        tags=["tables"],
    )
    router.add_api_route(
        "/v1/tables/{name}",
        table_metadata,
        methods=["GET"],
        tags=["tables"],
        responses=problems(404),
    )
