"""``app/query.py`` and its ``RequestRoute`` against FastAPI's own query model (docs/benchmarks.md,
"Service"): the control request's parsing, in process.

    python benchmarks/query.py [--tables tables] [--repeats 5000] [--rounds 5]

Drives the app's ASGI callable directly (no server, no network), ``GET .../control`` on the
``default`` table with the ``nearest`` method (a table read: what is left is the request's own
cost) and with the default ``reoptimised``, through the product's route (its query parsed by
hand, FastAPI's parameter solving skipped) and through a route added beside it that declares
the same parameters as a Pydantic query model (``Annotated[Model, Query()]``, extra parameters
forbidden) and answers by the same ``app.routes.controls.answer_control``. Alternates the two,
``--rounds`` times; prints the median microseconds per request of each and their ratio.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time
from pathlib import Path
from typing import Annotated, Literal

from asgi import asgi_get  # type: ignore[import-not-found]
from fastapi import FastAPI, Query, Request
from fastapi.responses import Response
from fastapi.routing import APIRoute
from pydantic import BaseModel, ConfigDict, FiniteFloat

from app.main import create_app
from app.query import ControlQuery
from app.routes.controls import answer_control
from app.service import service_of
from app.settings import Settings
from solver.plan.policy import METHODS

STATE = "x=0.31&y=0.22&psi=0.1&phi=0.05"


class ControlParameters(BaseModel):
    """The control request's parameters as FastAPI's query model."""

    model_config = ConfigDict(extra="forbid")
    x: FiniteFloat
    y: FiniteFloat
    psi: FiniteFloat
    phi: FiniteFloat
    stage: int = 0
    method: Literal[METHODS] = "reoptimised"  # type: ignore[valid-type]
    goal_x: FiniteFloat | None = None
    goal_y: FiniteFloat | None = None


async def modelled_control(
    name: str, request: Request, q: Annotated[ControlParameters, Query()]
) -> Response:
    """The control endpoint with its query parsed by FastAPI."""
    table = service_of(request).table(name)
    goal = None if q.goal_x is None or q.goal_y is None else (q.goal_x, q.goal_y)
    query = ControlQuery((q.x, q.y, q.psi, q.phi), q.stage, q.method, goal)
    return await answer_control(request, name, table, query)


def _with_modelled_route(app: FastAPI) -> None:
    """The modelled route, matched right after the product's control route."""
    route = APIRoute("/ab/tables/{name}/control", modelled_control, methods=["GET"])
    routes = app.router.routes
    product = next(i for i, r in enumerate(routes) if getattr(r, "path", "").endswith("/control"))
    routes.insert(product + 1, route)


async def _medians(tables: Path, repeats: int, rounds: int) -> dict[str, list[float]]:
    app = create_app(Settings(tables_dir=tables))
    _with_modelled_route(app)

    async def get(path: str, query: str) -> int:
        return await asgi_get(app, path, query)

    cases = {
        f"{route} {method}": (f"/{prefix}/tables/default/control", f"{STATE}&method={method}")
        for method in ("nearest", "reoptimised")
        for route, prefix in (("app/query.py", "v1"), ("query model", "ab"))
    }
    found: dict[str, list[float]] = {name: [] for name in cases}
    async with app.router.lifespan_context(app):
        for path, query in cases.values():
            if await get(path, query) != 200:
                raise RuntimeError(f"{path}?{query} did not answer 200")
        for _ in range(rounds):
            for name, (path, query) in cases.items():
                times = []
                for _ in range(repeats):
                    started = time.perf_counter()
                    await get(path, query)
                    times.append(time.perf_counter() - started)
                found[name].append(statistics.median(times) * 1e6)
    return found


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tables", type=Path, default=Path("tables"))
    parser.add_argument("--repeats", type=int, default=5000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    found = asyncio.run(_medians(args.tables, args.repeats, args.rounds))
    for method in ("nearest", "reoptimised"):
        ours = statistics.median(found[f"app/query.py {method}"])
        theirs = statistics.median(found[f"query model {method}"])
        print(
            f"GET .../control?method={method}, in process, median of {args.rounds} rounds of "
            f"{args.repeats}: app/query.py {ours:.0f} us, FastAPI's query model {theirs:.0f} us: "
            f"ratio {theirs / ours:.2f}"
        )


if __name__ == "__main__":
    main()
