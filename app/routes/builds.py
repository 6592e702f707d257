"""Tables on demand (docs/http-api.md, "Tables on demand"): a table described as JSON is built
by a job (``app.jobs``) and then served; a table withdrawn. Every write needs a token
(``app.auth``), checked before the body is read."""

from __future__ import annotations

import asyncio
import json
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app import schemas
from app.registry import NAME
from app.responses import json_response, problem
from app.routes import problems
from app.service import service_of
from solver.model.errors import ConfigError
from solver.model.parse import parse_description

# The body's schema in the OpenAPI document: the table's config as data (read by hand, after
# the token is checked, rather than by FastAPI before it).
DESCRIPTION = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {
                    "type": "object",
                    "description": "a table's config, as in tables/*.toml (docs/tables.md): "
                    "the TOML file read by tomllib and sent as JSON",
                }
            }
        },
    }
}
WRITE = problems(401, 403)
CANCEL_WAIT_S = 10.0  # how long a cancel waits for a running build to stop


async def put_table(name: str, request: Request) -> Response:
    """Build the table ``name`` from the config in the body: 202 with the job."""
    service = service_of(request)
    service.authorize(request, "building a table")
    if not NAME.fullmatch(name) or len(name) > 64:
        return problem(422, ["path", "name"], "a table's name is 1-64 letters, digits, '_' and '-'")
    try:
        description = json.loads(await request.body())
    except (ValueError, RecursionError):
        return problem(400, ["body"], "the body is not JSON", "http_error")
    if not isinstance(description, dict):
        return problem(422, ["body"], "the body must be a JSON object: a table's config")
    settings = service.settings
    try:
        cfg = parse_description(description, name, settings.max_build_evaluations)
    except ConfigError as exc:
        return problem(422, ["body"], str(exc))
    except RecursionError:
        return problem(422, ["body"], "the body is nested too deeply for a table's config")
    job = await asyncio.to_thread(service.jobs.submit, cfg, cfg.source_toml)
    return json_response(job | {"progress": None}, 202, {"Location": f"/v1/jobs/{job['id']}"})


async def delete_table(name: str, request: Request) -> Response:
    """Withdraw the table ``name``: its file and config leave the tables directory."""
    service = service_of(request)
    service.authorize(request, "withdrawing a table")
    directory = service.settings.tables_dir
    file = directory / f"{name}.h5"
    if not NAME.fullmatch(name) or not file.is_file():
        service.table(name)  # a 404 naming the tables served
        return problem(404, ["path", "name"], f"no file of table {name!r} to withdraw", "not_found")
    building = await asyncio.to_thread(service.jobs.active, name)
    if building is not None:
        return problem(
            409,
            ["path", "name"],
            f"table {name!r} is being built by job {building['id']}: cancel it first",
            "conflict",
        )
    file.unlink(missing_ok=True)
    (directory / f"{name}.toml").unlink(missing_ok=True)
    service.registry.withdraw(name, "withdrawn on request")
    return Response(status_code=204)


async def list_jobs(request: Request) -> Response:
    listed = await asyncio.to_thread(service_of(request).jobs.listed)
    return json_response({"jobs": listed})


async def get_job(job_id: str, request: Request) -> Response:
    return json_response(await asyncio.to_thread(service_of(request).jobs.get, job_id))


async def cancel_job(job_id: str, request: Request) -> Response:
    """Cancel a job: a queued one at once, a running one once its build has stopped (within
    ``CANCEL_WAIT_S``; the answer says ``cancel_requested`` if it has not yet)."""
    service = service_of(request)
    service.authorize(request, "cancelling a build")
    jobs = service.jobs
    job: dict[str, Any] = await asyncio.to_thread(jobs.cancel, job_id)
    deadline = asyncio.get_running_loop().time() + CANCEL_WAIT_S
    while job["state"] == "running" and asyncio.get_running_loop().time() < deadline:
        await asyncio.sleep(0.1)
        job = await asyncio.to_thread(jobs.get, job_id)
    return json_response(job)


def add_routes(router: APIRouter) -> None:
    router.add_api_route(
        "/v1/tables/{name}",
        put_table,
        methods=["PUT"],
        status_code=202,
        response_model=schemas.Job,
        tags=["tables on demand"],
        responses=problems(400, 409, 413, 422, 429, 503) | WRITE,
        openapi_extra=DESCRIPTION,
    )
    router.add_api_route(
        "/v1/tables/{name}",
        delete_table,
        methods=["DELETE"],
        status_code=204,
        response_class=Response,
        tags=["tables on demand"],
        responses=problems(404, 409) | WRITE,
    )
    router.add_api_route(
        "/v1/jobs",
        list_jobs,
        methods=["GET"],
        response_model=schemas.JobList,
        tags=["tables on demand"],
    )
    router.add_api_route(
        "/v1/jobs/{job_id}",
        get_job,
        methods=["GET"],
        response_model=schemas.Job,
        tags=["tables on demand"],
        responses=problems(404),
    )
    router.add_api_route(
        "/v1/jobs/{job_id}",
        cancel_job,
        methods=["DELETE"],
        response_model=schemas.Job,
        tags=["tables on demand"],
        responses=problems(404) | WRITE,
    )
