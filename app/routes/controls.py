"""Controls: one state's (``GET .../control``, the hot route) and a batch's (``POST
.../controls``)."""

from __future__ import annotations

import math
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response
from fastapi.routing import APIRoute

from app import schemas
from app.heavy import INLINE_BATCH
from app.query import PARAMETERS, ControlQuery, QueryError, parse_control_query
from app.responses import json_response, problem
from app.routes import OVERLOADED, problems
from app.service import service_of
from app.settings import Settings
from solver.dp.table import Table
from solver.model.config import STATE_AXES
from solver.model.errors import InputError
from solver.plan.controller import control_toward
from solver.plan.policy import Control
from solver.plan.relative import Goal


class RequestRoute(APIRoute):
    """A route whose endpoint takes the ``Request`` and returns the ``Response`` itself,
    documented in OpenAPI as declared: FastAPI's parameter solving, which parses the query
    string, the headers and the cookies of every request, is skipped. For the hot control
    endpoint, which parses its query by hand (``app.query``)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        if self.dependant.dependencies:  # they would be documented but never run
            raise ValueError(f"{self.path}: a RequestRoute takes no dependencies")
        return self.endpoint


def control_batch(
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


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


async def control(request: Request) -> Response:
    """The optimal control for one state at ``stage`` (0 <= stage <= N-1)."""
    name = request.path_params["name"]
    table = service_of(request).table(name)
    try:
        query = parse_control_query(request.scope["query_string"])
    except QueryError as exc:
        return problem(422, ["query", exc.field], str(exc), exc.kind)
    return await answer_control(request, name, table, query)


async def answer_control(
    request: Request, name: str, table: Table, query: ControlQuery
) -> Response:
    """``control``'s answer to its parsed query."""
    service = service_of(request)
    try:
        c = await service.heavy_work.compute(
            table.cfg.relative or query.method == "refined",
            control_toward,
            table,
            query.state,
            query.stage,
            query.method,
            query.goal,
        )
    except InputError as exc:
        return problem(422, ["query", "goal_x" if exc.field == "goal" else exc.field], str(exc))
    x, y, psi, phi = query.state
    stage, method = query.stage, query.method
    cfg = table.cfg
    return json_response(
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
            "violations": [
                {"field": e.field, "bound": e.bound, "excess": e.excess} for e in c.excursions
            ],
        }
    )


async def controls(name: str, body: schemas.ControlsRequest, request: Request) -> Response:
    service = service_of(request)
    table = service.table(name)
    settings = service.settings
    limit = settings.max_relative_batch if table.cfg.relative else settings.max_batch
    if len(body.states) > limit:
        return problem(
            413,
            ["body", "states"],
            f"{len(body.states)} states exceed the batch limit of {limit}",
            "too_large",
        )
    goal = None if body.goal is None else (body.goal.x, body.goal.y)
    found, failed = await service.heavy_work.compute(
        table.cfg.relative or body.method == "refined" or len(body.states) > INLINE_BATCH,
        control_batch,
        table,
        body.states,
        body.stage,
        body.method,
        goal,
    )
    if failed is not None:
        i, exc = failed
        if exc.field in STATE_AXES:
            loc = ["body", "states", i, STATE_AXES.index(exc.field)]
            return problem(422, loc, f"states[{i}]: {exc}")
        return problem(422, ["body", exc.field], str(exc))
    cfg = table.cfg
    theta_dot = [c.theta_dot for c in found]
    phi_dot = [c.phi_dot for c in found]
    return json_response(
        {
            "table": name,
            "stage": body.stage,
            "method": body.method,
            "theta_dot": theta_dot,
            "phi_dot": phi_dot,
            "omega_shaft": [cfg.gear_shaft * u for u in theta_dot],
            "omega_pendulum": [cfg.gear_pendulum * u for u in phi_dot],
            "cost_to_go": [_finite_or_none(c.cost_to_go) for c in found],
            "feasible": [c.feasible for c in found],
        }
    )


def add_control(router: APIRouter) -> None:
    """The single control, by its own handler (``RequestRoute``)."""
    router.add_api_route(
        "/v1/tables/{name}/control",
        control,
        methods=["GET"],
        route_class_override=RequestRoute,
        response_model=schemas.Control,
        tags=["controls"],
        responses=problems(404, 422) | OVERLOADED,
        openapi_extra={"parameters": PARAMETERS},
    )


def add_batch(router: APIRouter, settings: Settings) -> None:
    """The batch of controls, its description naming these settings' limits."""
    router.add_api_route(
        "/v1/tables/{name}/controls",
        controls,
        methods=["POST"],
        response_model=schemas.Controls,
        tags=["controls"],
        description=f"Controls for a batch of states, columnar; at most {settings.max_batch} "
        f"states (``SPHERE_DP_MAX_BATCH``), {settings.max_relative_batch} on a relative table "
        "(``SPHERE_DP_MAX_RELATIVE_BATCH``), 413 beyond.",
        responses=problems(400, 404, 413, 422) | OVERLOADED,
    )
