"""The service's routes, a module per resource; each ``add_*`` adds its routes to the
app's router (``app.main`` calls them in matching order)."""

from __future__ import annotations

from typing import Any

from app import schemas

Responses = dict[int | str, dict[str, Any]]

# The 503 of a request that runs heavy work (``app.heavy``).
OVERLOADED: Responses = {
    503: {"model": schemas.Problem, "description": "overloaded: retry after Retry-After"}
}


def problems(*codes: int) -> Responses:
    """OpenAPI's ``responses`` for these error codes: each with a ``schemas.Problem`` body."""
    return {code: {"model": schemas.Problem} for code in codes}
