"""A real uvicorn process on a free loopback port, serving a freshly built table."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from solver.rollout import rollout
from solver.table import build_table, open_table
from tests.conftest import ROOT, small_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    directory = tmp_path_factory.mktemp("uvicorn")
    build_table(small_config("live", horizon_s=8.0), directory / "live.h5")
    port = _free_port()
    env = {**os.environ, "SPHERE_DP_TABLES_DIR": str(directory), "PYTHONPATH": str(ROOT)}
    process = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1",
         "--port", str(port), "--log-level", "warning"],
        env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if process.poll() is not None:
                raise RuntimeError(process.stdout.read().decode() if process.stdout else "exited")
            time.sleep(0.2)
        else:
            raise RuntimeError("uvicorn did not become ready in 60 s")
        yield url, directory / "live.h5"
    finally:
        process.terminate()
        process.wait(timeout=10)


def test_path_over_http_equals_the_solvers_rollout(server: tuple[str, Path]) -> None:
    url, file = server
    start = {"x": 0.2, "y": 0.3, "psi": -0.2, "phi": 0.1}
    with httpx.Client(base_url=url, timeout=10) as client:
        response = client.post("/v1/tables/live/path", json={"start": start})
        assert response.status_code == 200
        body = response.json()
        expected = rollout(open_table(file), (0.2, 0.3, -0.2, 0.1))
        assert body["x"] == expected.x and body["y"] == expected.y
        assert body["theta_dot"] == expected.theta_dot and body["cost"] == expected.cost
        assert body["reached"] == expected.reached
        control = client.get("/v1/tables/live/control", params={**start, "stage": 0})
        assert control.status_code == 200
        assert control.json()["theta_dot"] == expected.theta_dot[0]
        assert client.get("/v1/tables/live/control", params={**start, "x": 9}).status_code == 422
