"""A real uvicorn process on a free loopback port, serving a freshly built table."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.builder import REST_NICENESS
from solver.dp.build import build_table
from solver.dp.table import open_table
from solver.plan.relative import plan
from solver.plan.rollout import rollout
from tests.conftest import config_text, room_text, small_config, uvicorn_serving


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


def test_cp_and_truncate_over_a_served_table_lose_no_request(tmp_path: Path) -> None:
    """Under load, ``cp`` of a sound build over the served file (the same inode rewritten in
    place) and then ``truncate`` of it: the process lives on and answers every request (its
    tables are private copies), the cut-short file is refused by name (no path in the answer)
    and the last sound build stays served."""
    source = build_table(small_config("live", horizon_s=8.0), tmp_path / "build.h5").path
    served = tmp_path / "tables" / "live.h5"
    served.parent.mkdir()
    shutil.copyfile(source, served)
    outcomes: list[str] = []
    stop = threading.Event()

    def load(url: str) -> None:
        with httpx.Client(base_url=url, timeout=10) as client:
            while not stop.is_set():
                for method in ("nearest", "interpolated", "reoptimised"):
                    try:
                        got = client.get(
                            "/v1/tables/live/control",
                            params={"x": 0.4, "y": 0.3, "psi": 0.2, "phi": 0.0, "method": method},
                        )
                        outcomes.append(str(got.status_code))
                    except httpx.TransportError as exc:
                        outcomes.append(type(exc).__name__)

    log: list[str] = []
    with uvicorn_serving(served.parent, log, reload_interval_s="0.2") as url:
        worker = threading.Thread(target=load, args=(url,))
        worker.start()
        try:
            time.sleep(0.5)
            shutil.copyfile(source, served)  # cp: truncates and rewrites the served inode
            time.sleep(1.0)
            os.truncate(served, 4096)
            time.sleep(1.0)
        finally:
            stop.set()
            worker.join()
        ready = httpx.get(f"{url}/readyz").json()
    assert len(outcomes) > 100
    assert set(outcomes) == {"200"}, {o: outcomes.count(o) for o in set(outcomes)}
    assert "live" in ready["tables"] and ready["tables"]["live"]["file"] == "live.h5"
    assert "live.h5" in ready["skipped"] and str(tmp_path) not in str(ready)
    lines = [json.loads(line) for line in log if line.startswith("{")]
    assert all(set(line) >= {"time", "level", "logger", "message"} for line in lines)
    said = [(line["level"], line["message"]) for line in lines]
    assert any(level == "INFO" and "serving table 'live'" in m for level, m in said)
    assert any(level == "INFO" and "reloaded table 'live'" in m for level, m in said)
    refused = "refusing the replacement of table 'live'"
    assert any(level == "ERROR" and refused in m for level, m in said)


def test_slow_clients_are_cut_off_and_the_worker_answers_meanwhile(tmp_path: Path) -> None:
    """A client that sends part of a request's head, then nothing, is disconnected after
    ``head_timeout_s``; one that sends its headers and part of its body gets a 408 naming the
    timeout after ``body_timeout_s``, and the connection is closed; the service answers other
    clients meanwhile."""
    import socket

    build_table(small_config("live", horizon_s=8.0), tmp_path / "live.h5")
    with uvicorn_serving(tmp_path, body_timeout_s="0.5", head_timeout_s="0.5") as url:
        port = int(url.rsplit(":", 1)[1])
        with socket.create_connection(("127.0.0.1", port), timeout=10) as slow:
            slow.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
            started = time.monotonic()
            assert httpx.get(f"{url}/healthz").status_code == 200
            assert slow.recv(65536) == b""  # closed, without an answer
            assert 0.4 < time.monotonic() - started < 5
        with socket.create_connection(("127.0.0.1", port), timeout=10) as slow:
            slow.sendall(
                b"POST /v1/tables/live/path HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                b"Content-Type: application/json\r\nContent-Length: 100\r\n\r\n" + b'{"start": '
            )
            started = time.monotonic()
            assert httpx.get(f"{url}/healthz").status_code == 200
            answer = b""
            while chunk := slow.recv(65536):
                answer += chunk
            waited = time.monotonic() - started
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 408") and b"not received within 0.5 s" in body
    assert 0.4 < waited < 5


def _processes_with(*words: str) -> list[list[str]]:
    """The running processes whose command lines hold ``words`` in order: [pid, *arguments]."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            arguments = (entry / "cmdline").read_bytes().decode().split("\0")[:-1]
        except OSError:  # ended meanwhile
            continue
        if " ".join(words) in " ".join(arguments):
            found.append([entry.name, *arguments])
    return found


def _niceness(pid: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, pid) - os.getpriority(os.PRIO_PROCESS, 0)


def test_the_main_command_serves_each_table_as_its_build_ends(tmp_path: Path) -> None:
    """``python -m app --build-missing``: the service starts once its compiled code is ready,
    serves the smaller table while the larger one still builds (after it, in a process of its
    own at ``REST_NICENESS``), and, stopped then, stops that build and leaves no temporary file
    behind."""
    large = {"nx": 21, "ny": 13, "npsi": 18, "nphi": 11, "ntd": 25, "npd": 21}  # ~35 s to build
    (tmp_path / "large.toml").write_text(
        room_text(dynamics="zoh", stages=40, horizon_s=60.0, **large)
    )
    (tmp_path / "small.toml").write_text(config_text(horizon_s=8.0))
    output: list[str] = []
    with uvicorn_serving(tmp_path, output, ["--build-missing"], reload_interval_s="0.2") as url:
        served = httpx.get(f"{url}/readyz", timeout=10).json()["tables"]
        assert list(served) == ["small"]  # the smaller build first; the larger still running
        builds = [b for b in _processes_with("solver", "build") if str(tmp_path) in " ".join(b)]
        assert len(builds) == 1 and builds[0][-1] == str(tmp_path / "large.toml"), builds
        assert _niceness(int(builds[0][0])) == REST_NICENESS
        start = {"x": 0.2, "y": 0.3, "psi": -0.2, "phi": 0.1}
        answer = httpx.post(f"{url}/v1/tables/small/path", json={"start": start}, timeout=30)
        assert answer.status_code == 200
        assert answer.json()["reached"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["large.toml", "small.h5", "small.toml"]
    assert any("building small, large beside the service" in line for line in output)
