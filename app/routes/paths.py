"""Paths: the whole path from a start, in the closed loop, open loop or on the grid."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from app import schemas
from app.responses import json_response, problem
from app.routes import OVERLOADED, problems
from app.service import service_of
from solver.model.errors import InputError
from solver.plan.relative import plan
from solver.plan.rollout import improvable, improved


async def path(name: str, body: schemas.PathRequest, request: Request) -> Response:
    """The full path from ``start`` at stage 0 (N controls, N+1 states); for a relative
    table to ``goal``, both in world coordinates (and the path in world coordinates)."""
    service = service_of(request)
    table = service.table(name)
    heavy_work = service.heavy_work
    s, g = body.start, body.goal
    goal = None if g is None else (g.x, g.y)
    start = (s.x, s.y, s.psi, s.phi)
    refine = body.refine and body.mode == "closed_loop"
    try:
        if table.cfg.relative or refine:
            result = await heavy_work.compute(
                True, plan, table, start, goal, body.mode, True, body.refine
            )
        else:  # the feedback rule on the loop (~1 ms); rollouts, where they apply, off it
            result = plan(table, start, goal, body.mode, improve=False, refine=False)
            if improvable(table, result):
                result = await heavy_work.compute(True, improved, table, result)
    except InputError as exc:
        loc = ["body", "goal"] if exc.field == "goal" else ["body", "start", exc.field]
        return problem(422, loc, str(exc))
    return json_response(result.to_dict(name))


def add_routes(router: APIRouter) -> None:
    router.add_api_route(
        "/v1/tables/{name}/path",
        path,
        methods=["POST"],
        response_model=schemas.Path,
        tags=["paths"],
        responses=problems(400, 404, 413, 422) | OVERLOADED,
    )
