"""A real uvicorn process on a free loopback port, serving a freshly built table."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from solver.build import build_table
from solver.relative import plan
from solver.rollout import rollout
from solver.table import open_table
from tests.conftest import small_config, uvicorn_serving


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    directory = tmp_path_factory.mktemp("uvicorn")
    build_table(small_config("live", horizon_s=8.0), directory / "live.h5")
    with uvicorn_serving(directory) as url:
        yield url, directory / "live.h5"


def test_path_over_http_equals_the_solvers_plan(server: tuple[str, Path]) -> None:
    url, file = server
    start = {"x": 0.2, "y": 0.3, "psi": -0.2, "phi": 0.1}
    table = open_table(file)
    with httpx.Client(base_url=url, timeout=10) as client:
        response = client.post("/v1/tables/live/path", json={"start": start})
        assert response.status_code == 200
        body = response.json()
        expected = plan(table, (0.2, 0.3, -0.2, 0.1))
        assert expected.refined and body["refined"]
        assert body["x"] == expected.x and body["y"] == expected.y
        assert body["theta_dot"] == expected.theta_dot and body["cost"] == expected.cost
        assert body["reached"] == expected.reached
        unpolished = client.post("/v1/tables/live/path", json={"start": start, "refine": False})
        assert unpolished.json()["theta_dot"] == rollout(table, (0.2, 0.3, -0.2, 0.1)).theta_dot
        control = client.get("/v1/tables/live/control", params={**start, "stage": 0})
        assert control.status_code == 200
        assert control.json()["theta_dot"] == rollout(table, (0.2, 0.3, -0.2, 0.1)).theta_dot[0]
        assert client.get("/v1/tables/live/control", params={**start, "x": 9}).status_code == 422
