"""Every endpoint and error path of the service, through FastAPI's TestClient."""

from __future__ import annotations

import json
import math
import threading
import time
import typing
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from fastapi import Depends, FastAPI
from fastapi.testclient import TestClient

from app import schemas
from app.main import create_app
from app.routes.controls import RequestRoute
from app.settings import Settings
from solver.dp.build import build_table
from solver.dp.table import Table, open_table
from solver.plan.policy import METHODS, control_at
from solver.plan.relative import plan
from solver.plan.rollout import MODES, rollout
from tests.conftest import (
    DETOUR_START,
    RESCUED_START,
    assert_answers_while_held,
    small_config,
)

MAX_BATCH = 8


@pytest.fixture(scope="module")
def tables_dir(tmp_path_factory: pytest.TempPathFactory, small_exact_table: Table) -> Path:
    directory = tmp_path_factory.mktemp("served")
    assert small_exact_table.path is not None
    (directory / "small_exact.h5").write_bytes(small_exact_table.path.read_bytes())
    paper = small_config("coarse_paper", mode="paper", solver='lookup = "nearest"')
    build_table(paper, directory / "coarse_paper.h5")
    (directory / "broken.h5").write_bytes(b"this is not HDF5")
    return directory


@pytest.fixture(scope="module")
def client(tables_dir: Path) -> Iterator[TestClient]:
    settings = Settings(tables_dir=tables_dir, max_batch=MAX_BATCH, max_body_bytes=4096)
    with TestClient(create_app(settings)) as client:
        yield client


@pytest.fixture(scope="module")
def table(tables_dir: Path) -> Table:
    return open_table(tables_dir / "small_exact.h5")


def _detail(response) -> dict:  # type: ignore[no-untyped-def]
    body = response.json()
    assert isinstance(body["detail"], list) and body["detail"]
    return body["detail"][0]


def test_the_schemas_methods_and_modes_are_the_solvers() -> None:
    assert typing.get_args(schemas.Method) == METHODS
    assert typing.get_args(schemas.PathMode) == MODES


def test_operations(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["ready"] is True
    assert set(ready.json()["tables"]) == {"small_exact", "coarse_paper"}
    assert "not a readable HDF5 file" in ready.json()["skipped"]["broken.h5"]
    client.get("/v1/tables")
    metrics = client.get("/metrics")
    assert metrics.status_code == 200
    assert 'sphere_dp_requests_total{method="GET",route="/v1/tables",status="200"}' in metrics.text
    assert "sphere_dp_tables_served 2.0" in metrics.text
    assert client.get("/docs").status_code == 200
    schema = client.get("/openapi.json").json()
    assert "/v1/tables/{name}/path" in schema["paths"]


def test_list_and_metadata(client: TestClient) -> None:
    listed = client.get("/v1/tables").json()["tables"]
    assert sorted(t["name"] for t in listed) == ["coarse_paper", "small_exact"]
    meta = client.get("/v1/tables/small_exact").json()
    assert meta["kind"] == "workspace" and meta["mode"] == "exact" and meta["N"] == 10
    assert meta["T"] == 10.0 and meta["goal"] == {"x": 1.0, "y": 1.0}
    assert meta["state_shape"] == [21, 21, 15, 9] and meta["control_shape"] == [12, 11]
    assert meta["build_seconds"] > 0 and meta["size_bytes"] > 0 and meta["model"]["radius_m"] == 0.2


@pytest.mark.parametrize(
    ("method", "url"),
    [
        ("GET", "/v1/tables/nope"),
        ("GET", "/v1/tables/nope/control?x=0&y=0&psi=0&phi=0"),
        ("POST", "/v1/tables/nope/controls"),
        ("POST", "/v1/tables/nope/path"),
    ],
)
def test_unknown_table_is_404(client: TestClient, method: str, url: str) -> None:
    body = (
        {"states": [[0, 0, 0, 0]]}
        if url.endswith("controls")
        else {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}}
    )
    response = client.request(method, url, json=body if method == "POST" else None)
    assert response.status_code == 404
    assert "unknown table 'nope'" in _detail(response)["msg"]
    assert "small_exact" in _detail(response)["msg"]


@pytest.mark.parametrize("method", ["nearest", "interpolated", "reoptimised"])
def test_control_is_the_solvers(client: TestClient, table: Table, method: str) -> None:
    state = (0.2, 0.1, 0.3, 0.05)
    response = client.get(
        "/v1/tables/small_exact/control",
        params={"x": 0.2, "y": 0.1, "psi": 0.3, "phi": 0.05, "stage": 2, "method": method},
    )
    assert response.status_code == 200
    body = response.json()
    expected = control_at(table, state, 2, method)
    assert body["theta_dot"] == pytest.approx(expected.theta_dot)
    assert body["phi_dot"] == pytest.approx(expected.phi_dot)
    assert body["omega_shaft"] == pytest.approx(8 * expected.theta_dot)
    assert body["omega_pendulum"] == pytest.approx(16 * expected.phi_dot)
    assert body["cost_to_go"] == pytest.approx(expected.cost_to_go)
    assert body["feasible"] is True and body["method"] == method and body["stage"] == 2
    assert body["state"] == {"x": 0.2, "y": 0.1, "psi": 0.3, "phi": 0.05}
    assert body["table"] == "small_exact"


def test_default_method_is_reoptimised(client: TestClient) -> None:
    body = client.get("/v1/tables/small_exact/control?x=0&y=0&psi=0&phi=0").json()
    assert body["method"] == "reoptimised" and body["stage"] == 0 and body["state"]["phi"] == 0.0


def test_control_query_is_read_as_starlette_reads_it(client: TestClient) -> None:
    """Escapes are decoded, a repeated name keeps its last value, an empty one is an error."""
    plain = client.get(
        "/v1/tables/small_exact/control?x=0.2&y=0.1&psi=0&phi=0&method=nearest"
    ).json()
    escaped = "x=%30.2&y=0.1&psi=%2B0&ph%69=0&method=near%65st&x=0.2"
    assert client.get(f"/v1/tables/small_exact/control?{escaped}").json() == plain
    repeated = client.get(
        "/v1/tables/small_exact/control?x=0.9&y=0.1&psi=0&phi=0&method=nearest&x=0.2"
    )
    assert repeated.json() == plain
    empty = client.get("/v1/tables/small_exact/control?x=&y=0.1&psi=0&phi=0")
    assert empty.status_code == 422 and _detail(empty)["loc"] == ["query", "x"]


def test_unreachable_state_is_200_infeasible(client: TestClient) -> None:
    response = client.get("/v1/tables/small_exact/control?x=0&y=0&psi=1.5&phi=0.5")
    assert response.status_code == 200
    body = response.json()
    assert body["feasible"] is False and body["cost_to_go"] is None
    assert 0 <= body["theta_dot"] <= math.pi / 2 and abs(body["phi_dot"]) <= math.pi / 4


@pytest.mark.parametrize(
    ("query", "field", "message"),
    [
        ("x=1.5&y=0&psi=0&phi=0", "x", "x=1.5 is outside the admissible range [0, 1]"),
        ("x=0&y=-0.1&psi=0&phi=0", "y", "y=-0.1 is outside the admissible range [0, 1]"),
        ("x=0&y=0&psi=0&phi=0.6", "phi", "phi=0.6 is outside the admissible range [-0.523599"),
        ("x=0&y=0&psi=0&phi=0&stage=10", "stage", "stage=10 is out of range [0, 9]"),
        ("x=0&y=0&psi=0&phi=0&stage=-1", "stage", "stage=-1 is out of range [0, 9]"),
        ("x=nan&y=0&psi=0&phi=0", "x", "finite"),
        ("x=0&y=inf&psi=0&phi=0", "y", "finite"),
        ("x=0&y=0&psi=-Infinity&phi=0", "psi", "finite"),
        ("x=abc&y=0&psi=0&phi=0", "x", "valid number"),
        ("y=0&psi=0&phi=0", "x", "Field required"),
        ("x=0&y=0&psi=0", "phi", "Field required"),  # the pendulum's angle is part of the state
        ("x=0&y=0&psi=0&phi=0&stage=1.5", "stage", "valid integer"),
        ("x=0&y=0&psi=0&phi=0&method=best", "method", "'interpolated', 'reoptimised' or 'refined'"),
    ],
)
def test_control_bad_input_is_422(client: TestClient, query: str, field: str, message: str) -> None:
    response = client.get(f"/v1/tables/small_exact/control?{query}")
    assert response.status_code == 422
    detail = _detail(response)
    assert detail["loc"] == ["query", field] and message in detail["msg"]


def test_batch_controls_are_columnar(client: TestClient, table: Table) -> None:
    states = [[0.0, 0.0, 0.0, 0.0], [0.5, 0.2, -0.3, 0.1], [0.0, 0.0, 1.5, 0.5]]
    response = client.post("/v1/tables/small_exact/controls", json={"states": states, "stage": 1})
    assert response.status_code == 200
    body = response.json()
    for key in ("theta_dot", "phi_dot", "omega_shaft", "omega_pendulum", "cost_to_go", "feasible"):
        assert len(body[key]) == 3
    for i, state in enumerate(states):
        single = control_at(table, tuple(state), 1, "reoptimised")  # type: ignore[arg-type]
        assert body["theta_dot"][i] == pytest.approx(single.theta_dot)
        assert body["feasible"][i] == single.feasible
    assert body["feasible"][2] is False and body["cost_to_go"][2] is None
    assert body["method"] == "reoptimised"


def test_batch_limits_and_errors(client: TestClient) -> None:
    url = "/v1/tables/small_exact/controls"
    too_many = client.post(url, json={"states": [[0, 0, 0, 0]] * (MAX_BATCH + 1)})
    assert too_many.status_code == 413 and f"batch limit of {MAX_BATCH}" in _detail(too_many)["msg"]
    outside = client.post(url, json={"states": [[0, 0, 0, 0], [0, 2, 0, 0]]})
    assert outside.status_code == 422
    assert _detail(outside)["loc"] == ["body", "states", 1, 1]
    assert "states[1]: y=2 is outside" in _detail(outside)["msg"]
    short = client.post(url, json={"states": [[0, 0, 0]]})
    assert short.status_code == 422 and _detail(short)["loc"][:3] == ["body", "states", 0]
    nan = client.post(
        url, content=b'{"states": [[NaN, 0, 0, 0]]}', headers={"content-type": "application/json"}
    )
    assert nan.status_code == 422 and _detail(nan)["loc"] == ["body", "states", 0, 0]
    stage = client.post(url, json={"states": [[0, 0, 0, 0]], "stage": 99})
    assert stage.status_code == 422 and _detail(stage)["loc"] == ["body", "stage"]
    empty = client.post(url, json={"states": []})
    assert empty.status_code == 422
    big = client.post(
        url,
        content=b'{"states": [' + b"[0, 0, 0, 0]," * 500 + b"[0,0,0,0]]}",
        headers={"content-type": "application/json"},
    )
    assert big.status_code == 413 and "4096 bytes" in _detail(big)["msg"]
    chunks = (b'{"states": [' + b"[0, 0, 0, 0]," * 50 for _ in range(10))  # no length: chunked
    for target in (url, "/v1/tables/nonesuch/controls"):
        chunked = client.post(target, content=chunks, headers={"content-type": "application/json"})
        assert chunked.status_code == 413 and "4096 bytes" in _detail(chunked)["msg"]
        chunks = (b"[0, 0, 0, 0]," * 50 for _ in range(10))


def test_security_headers_and_no_redirects(client: TestClient) -> None:
    """Every answer forbids content sniffing; the viewer's page and files also carry a policy
    of its own scripts only and are never framed; a trailing slash is a 404, not a redirect
    whose Location would come from the client's Host header."""
    for url in ("/", "/static/viewer.js"):
        page = client.get(url)
        assert page.status_code == 200 and page.headers["x-content-type-options"] == "nosniff"
        assert "default-src 'self'" in page.headers["content-security-policy"]
        assert "frame-ancestors 'none'" in page.headers["content-security-policy"]
        assert page.headers["x-frame-options"] == "DENY"
    api = client.get("/v1/tables")
    assert api.headers["x-content-type-options"] == "nosniff"
    assert "content-security-policy" not in api.headers
    slash = client.get("/v1/tables/", headers={"host": "evil.example"}, follow_redirects=False)
    assert slash.status_code == 404 and "location" not in slash.headers


@pytest.mark.parametrize("mode", ["closed_loop", "open_loop", "grid"])
def test_path_is_the_solvers_rollout(client: TestClient, table: Table, mode: str) -> None:
    start = {"x": 0.1, "y": 0.05, "psi": 0.2, "phi": 0.0}
    response = client.post("/v1/tables/small_exact/path", json={"start": start, "mode": mode})
    assert response.status_code == 200
    body = response.json()
    expected = plan(table, (0.1, 0.05, 0.2, 0.0), mode=mode).to_dict("small_exact")
    assert body == json.loads(json.dumps(expected))  # floats survive JSON exactly
    assert len(body["t"]) == 11 and len(body["theta_dot"]) == 10
    assert body["refined"] is (mode == "closed_loop")


def test_a_polished_path_says_what_it_was(client: TestClient, table: Table) -> None:
    """By default a closed loop is the table's path polished: ``refined``, the table path's
    cost, the polish's convergence; ``refine: false`` gives the table's path itself."""
    start = dict(zip(["x", "y", "psi", "phi"], DETOUR_START, strict=True))
    url = "/v1/tables/small_exact/path"
    served = client.post(url, json={"start": start}).json()
    table_path = client.post(url, json={"start": start, "refine": False}).json()
    assert served["refined"] is True and served["reached"] and served["admissible"]
    assert served["table_cost"] == pytest.approx(table_path["cost"])
    assert served["cost"] < 0.5 * table_path["cost"]  # the detour is gone
    assert served["optimality"]["converged"] is True
    assert served["optimality"]["kkt_residual"] < 1e-6
    assert served["optimality"]["max_violation"] < 1e-8
    assert table_path["refined"] is False and table_path["optimality"] is None
    assert table_path == json.loads(json.dumps(rollout(table, DETOUR_START).to_dict("small_exact")))
    refined = client.get(
        "/v1/tables/small_exact/control", params={**start, "method": "refined"}
    ).json()
    assert (refined["theta_dot"], refined["phi_dot"]) == (
        served["theta_dot"][0],
        served["phi_dot"][0],
    )
    assert refined["cost_to_go"] == pytest.approx(served["cost"])


def test_a_rescued_path_is_the_solvers(client: TestClient, table: Table) -> None:
    """The feedback rule alone does not reach from here: the service's table path is the
    rescued rollout (computed off the event loop), not the rule's path."""
    start = dict(zip(["x", "y", "psi", "phi"], RESCUED_START, strict=True))
    body = client.post("/v1/tables/small_exact/path", json={"start": start, "refine": False}).json()
    expected = rollout(table, RESCUED_START)
    assert expected.deviates_at is not None and expected.reached and expected.admissible
    assert body == json.loads(json.dumps(expected.to_dict("small_exact")))


def test_default_path_is_closed_loop_and_reaches(client: TestClient) -> None:
    body = client.post(
        "/v1/tables/small_exact/path", json={"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}}
    ).json()
    assert (
        body["mode"] == "closed_loop" and body["reached"] is True and body["terminal_error"] < 1e-9
    )
    assert body["energy"] == pytest.approx(64 * body["cost"])


@pytest.mark.parametrize(
    ("body", "loc", "message"),
    [
        ({"start": {"x": 3, "y": 0, "psi": 0, "phi": 0}}, ["body", "start", "x"], "x=3 is outside"),
        ({"start": {"x": 0, "y": 0, "psi": 0}}, ["body", "start", "phi"], "Field required"),
        ({"start": {"x": 0, "y": 0}}, ["body", "start", "psi"], "Field required"),
        (
            {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}, "mode": "fast"},
            ["body", "mode"],
            "closed_loop",
        ),
        (
            {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}, "goal": {"x": 0.5, "y": 0.5}},
            ["body", "goal"],
            "goal is fixed at (1, 1)",
        ),
        (
            {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0, "theta": 1}},
            ["body", "start", "theta"],
            "Extra",
        ),
        (
            {"start": {"x": "zero", "y": 0, "psi": 0, "phi": 0}},
            ["body", "start", "x"],
            "valid number",
        ),
    ],
)
def test_path_bad_input_is_422(client: TestClient, body: dict, loc: list, message: str) -> None:  # type: ignore[type-arg]
    response = client.post("/v1/tables/small_exact/path", json=body)
    assert response.status_code == 422
    assert _detail(response)["loc"] == loc and message in _detail(response)["msg"]


def test_path_non_finite_literals_are_422(client: TestClient) -> None:
    for literal in (b"NaN", b"Infinity", b"-Infinity"):
        response = client.post(
            "/v1/tables/small_exact/path",
            content=b'{"start": {"x": ' + literal + b', "y": 0, "psi": 0, "phi": 0}}',
            headers={"content-type": "application/json"},
        )
        assert response.status_code == 422 and _detail(response)["loc"] == ["body", "start", "x"]


def test_malformed_json_is_422(client: TestClient) -> None:
    response = client.post(
        "/v1/tables/small_exact/path",
        content=b"{not json",
        headers={"content-type": "application/json"},
    )
    assert response.status_code == 422 and response.json()["detail"]


def test_matching_goal_is_accepted(client: TestClient) -> None:
    body = {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}, "goal": {"x": 1.0, "y": 1.0}}
    assert client.post("/v1/tables/small_exact/path", json=body).status_code == 200


def test_unknown_route_and_method_are_json(client: TestClient) -> None:
    missing = client.get("/v2/nothing")
    assert missing.status_code == 404 and missing.json()["detail"]
    wrong = client.delete("/v1/tables")
    assert wrong.status_code == 405 and wrong.json()["detail"]
    assert wrong.headers["allow"] == "GET"  # RFC 9110: a 405 lists the methods the route has
    post_only = client.get("/v1/tables/small_exact/path")
    assert post_only.status_code == 405 and post_only.headers["allow"] == "POST"


def test_empty_directory_is_not_ready(tmp_path: Path) -> None:
    with TestClient(create_app(Settings(tables_dir=tmp_path))) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 503 and ready.json()["ready"] is False
        assert client.get("/v1/tables").json() == {"tables": []}
        assert client.get("/healthz").status_code == 200


def test_random_admissible_requests_never_fail(client: TestClient, table: Table) -> None:
    """Seeded random states, stages and methods inside the region: always a 200 with finite
    numbers (JSON's encoder refuses NaN and Infinity, so a non-finite value would be a 500)."""
    rng = np.random.default_rng(11)
    cfg = table.cfg
    for _ in range(60):
        state = [float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds]
        stage = int(rng.integers(cfg.stages))
        method = str(rng.choice(["nearest", "interpolated", "reoptimised"]))
        params = dict(zip(("x", "y", "psi", "phi"), state, strict=True))
        control = client.get(
            "/v1/tables/small_exact/control", params={**params, "stage": stage, "method": method}
        )
        assert control.status_code == 200, control.text
        body = control.json()
        assert math.isfinite(body["theta_dot"]) and math.isfinite(body["phi_dot"])
        assert body["feasible"] == (body["cost_to_go"] is not None)
        mode = str(rng.choice(["closed_loop", "open_loop", "grid"]))
        path = client.post("/v1/tables/small_exact/path", json={"start": params, "mode": mode})
        assert path.status_code == 200, path.text
        assert all(math.isfinite(v) for v in path.json()["x"] + path.json()["theta_dot"])


def test_an_unexpected_failure_is_a_json_500_without_a_trace(
    tables_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The control route answers through its own handler (``RequestRoute``); a failure inside
    it still reaches the app's last-resort handler."""

    def broken(*args: object) -> None:
        raise RuntimeError("secret internals")

    monkeypatch.setattr("app.routes.controls.control_toward", broken)
    settings = Settings(tables_dir=tables_dir)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        response = client.get("/v1/tables/small_exact/control?x=0.1&y=0.1&psi=0&phi=0")
    assert response.status_code == 500
    assert response.json() == {"detail": [{"loc": [], "msg": "internal error", "type": "internal"}]}
    assert "secret" not in response.text and "Traceback" not in response.text


def test_a_request_route_refuses_dependencies() -> None:
    async def endpoint(request: object) -> None:
        pass

    app = FastAPI(dependencies=[Depends(lambda: None)])
    with pytest.raises(ValueError, match="a RequestRoute takes no dependencies"):
        app.router.add_api_route("/x", endpoint, route_class_override=RequestRoute)


@pytest.mark.parametrize(
    ("target", "method", "url", "body"),
    [
        ("app.routes.controls.control_toward", "GET",
         "/v1/tables/small_exact/control?x=0&y=0&psi=0&phi=0&method=refined", None),
        ("app.routes.paths.plan", "POST", "/v1/tables/small_exact/path",
         {"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}}),
        ("app.routes.controls.control_batch", "POST", "/v1/tables/small_exact/controls",
         {"states": [[0, 0, 0, 0]], "method": "refined"}),
    ],
)  # fmt: skip
def test_a_polish_runs_off_the_event_loop(
    client: TestClient,
    monkeypatch: pytest.MonkeyPatch,
    target: str,
    method: str,
    url: str,
    body: dict | None,  # type: ignore[type-arg]
) -> None:
    """A workspace request that polishes (held here until released) leaves the service free to
    answer others: polished paths and refined controls run in the thread pool."""
    assert_answers_while_held(client, monkeypatch, target, method, url, body)


def test_an_unexpected_error_is_a_counted_500_without_a_trace(
    tables_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bug in a handler answers 500 with no stack trace in the body, and /metrics counts it
    although the exception passes through the middleware; request methods outside the fixed
    set share one label."""

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("a bug")

    monkeypatch.setattr("app.routes.paths.plan", broken)
    with TestClient(
        create_app(Settings(tables_dir=tables_dir)), raise_server_exceptions=False
    ) as c:
        answer = c.post(
            "/v1/tables/small_exact/path", json={"start": {"x": 0, "y": 0, "psi": 0, "phi": 0}}
        )
        assert answer.status_code == 500 and "a bug" not in answer.text
        assert "Traceback" not in answer.text
        for method in ("BREW", "WHEN"):
            c.request(method, "/healthz")
        metrics = c.get("/metrics").text
    assert 'route="/v1/tables/{name}/path",status="500"' in metrics
    assert 'method="other"' in metrics and "BREW" not in metrics


@dataclass
class HeldPlans:
    """``plan``, as the path route calls it, held mid-way: each call releases ``started``
    once, then waits for ``release``."""

    started: threading.Semaphore
    release: threading.Event


@pytest.fixture
def held_plans(monkeypatch: pytest.MonkeyPatch) -> HeldPlans:
    import app.routes.paths

    held = HeldPlans(threading.Semaphore(0), threading.Event())
    real = app.routes.paths.plan

    def plan_held(*args: object) -> object:
        held.started.release()
        held.release.wait(timeout=10)
        return real(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(app.routes.paths, "plan", plan_held)
    return held


HEAVY_URL = "/v1/tables/small_exact/path"
HEAVY_BODY = {"start": {"x": 0.2, "y": 0.3, "psi": 0.1, "phi": 0.0}}  # polished: heavy


def test_heavy_requests_past_the_limit_are_shed_at_once(
    tables_dir: Path, held_plans: HeldPlans
) -> None:
    """With ``max_heavy`` heavy requests running (held here), the next heavy one is a 503 with
    Retry-After at once, counted in /metrics; light requests and /healthz are answered; once
    the held ones finish, heavy requests are served again."""
    started, release = held_plans.started, held_plans.release
    url, body = HEAVY_URL, HEAVY_BODY
    with (
        TestClient(create_app(Settings(tables_dir=tables_dir, max_heavy=2, heavy_threads=2))) as c,
        ThreadPoolExecutor(2) as pool,
    ):
        running = [pool.submit(c.post, url, json=body) for _ in range(2)]
        assert started.acquire(timeout=10) and started.acquire(timeout=10)
        t0 = time.perf_counter()
        shed = c.post(url, json=body)
        assert time.perf_counter() - t0 < 1.0
        assert shed.status_code == 503 and shed.headers["retry-after"] == "1"
        assert "limit of 2 heavy requests" in shed.json()["detail"][0]["msg"]
        assert c.get("/healthz").status_code == 200
        light = c.get(
            "/v1/tables/small_exact/control", params={"x": 0.2, "y": 0.3, "psi": 0.1, "phi": 0}
        )
        assert light.status_code == 200
        release.set()
        assert [f.result(timeout=10).status_code for f in running] == [200, 200]
        assert c.post(url, json=body).status_code == 200
        assert 'route="/v1/tables/{name}/path",status="503"' in c.get("/metrics").text


@pytest.mark.parametrize(
    ("query", "field", "kind"),
    [
        (
            "x=0.2&y=0.1&psi=0&phi=0&Phi=0.4",
            "Phi",
            "extra_forbidden",
        ),  # not phi: refused, not ignored
        ("x=0.2&y=0.1&psi=0&phi=0&stage=0_1", "stage", "int_parsing"),
        ("x=1_0&y=0.1&psi=0&phi=0", "x", "float_parsing"),
        ("x=%D9%A0.2&y=0.1&psi=0&phi=0", "x", "float_parsing"),  # an Arabic-Indic digit
        ("x=%200.2&y=0.1&psi=0&phi=0", "x", "float_parsing"),  # a space
        ("x=0.2&y=0.1&psi=infinity", "psi", "finite_number"),
        ("x=0.2&y=0.1&psi=1e999&phi=0", "psi", "finite_number"),
    ],
)
def test_control_query_is_parsed_strictly(
    client: TestClient, query: str, field: str, kind: str
) -> None:
    """Numbers are plain ASCII decimals, stages plain integers, and an unknown parameter is
    a 422 naming it."""
    response = client.get(f"/v1/tables/small_exact/control?{query}")
    assert response.status_code == 422
    assert _detail(response)["loc"] == ["query", field] and _detail(response)["type"] == kind


def test_bodies_are_parsed_strictly_and_their_errors_bounded(
    client: TestClient, tables_dir: Path
) -> None:
    """JSON numbers must be numbers and booleans booleans (no "0.5", no true for 1); a batch
    longer than the schema's bound is refused by its length alone, and a body full of errors
    gets at most ``MAX_ERRORS`` of them listed and a count of the rest."""
    from app.errors import MAX_ERRORS
    from app.schemas import MAX_STATES

    url = "/v1/tables/small_exact/path"
    for start in (
        {"x": "0.5", "y": 0, "psi": 0, "phi": 0},
        {"x": True, "y": 0, "psi": 0, "phi": 0},
    ):
        coerced = client.post(url, json={"start": start})
        assert coerced.status_code == 422 and _detail(coerced)["loc"] == ["body", "start", "x"]
    flag = client.post(url, json={"start": {"x": 0.2, "y": 0.1, "psi": 0, "phi": 0}, "refine": 1})
    assert flag.status_code == 422 and _detail(flag)["loc"] == ["body", "refine"]
    batch = "/v1/tables/small_exact/controls"
    with TestClient(create_app(Settings(tables_dir=tables_dir))) as roomy:  # a 1 MB body limit
        longest = roomy.post(batch, json={"states": [0] * (MAX_STATES + 1)})
    assert longest.status_code == 422 and len(longest.json()["detail"]) == 1
    assert f"at most {MAX_STATES} items" in _detail(longest)["msg"]
    junk = {"start": {"x": 0.2, "y": 0.1, "psi": 0, "phi": 0}, **{f"k{i}": 0 for i in range(300)}}
    many = client.post(url, json=junk)
    assert many.status_code == 422
    detail = many.json()["detail"]
    assert len(detail) == MAX_ERRORS + 1 and detail[-1]["msg"] == f"{300 - MAX_ERRORS} more errors"


def test_admitted_heavy_requests_beyond_the_threads_wait_their_turn(
    tables_dir: Path, held_plans: HeldPlans
) -> None:
    """With one heavy thread, a second admitted heavy request does not start while the first
    runs (it waits on the event loop, holding no thread); both are answered once it ends."""
    started, release = held_plans.started, held_plans.release
    url, body = HEAVY_URL, HEAVY_BODY
    settings = Settings(tables_dir=tables_dir, max_heavy=3, heavy_threads=1)
    with TestClient(create_app(settings)) as c, ThreadPoolExecutor(2) as pool:
        first = pool.submit(c.post, url, json=body)
        assert started.acquire(timeout=10)
        second = pool.submit(c.post, url, json=body)
        assert not started.acquire(timeout=0.5)  # admitted, not running
        assert c.get("/healthz").status_code == 200
        release.set()
        assert first.result(timeout=10).status_code == 200
        assert second.result(timeout=10).status_code == 200
        assert started.acquire(timeout=1)  # it ran once the first was done


def test_a_heavy_request_that_waits_too_long_for_its_turn_is_shed(
    tables_dir: Path, held_plans: HeldPlans
) -> None:
    """With one heavy thread held, a second heavy request is a 503 with Retry-After once it
    has waited ``heavy_wait_s``, not an answer that arrives whenever."""
    started, release = held_plans.started, held_plans.release
    url, body = HEAVY_URL, HEAVY_BODY
    settings = Settings(tables_dir=tables_dir, heavy_threads=1, heavy_wait_s=0.3)
    with TestClient(create_app(settings)) as c, ThreadPoolExecutor(1) as pool:
        first = pool.submit(c.post, url, json=body)
        assert started.acquire(timeout=10)
        t0 = time.perf_counter()
        late = c.post(url, json=body)
        assert 0.25 < time.perf_counter() - t0 < 5
        assert late.status_code == 503 and late.headers["retry-after"] == "1"
        release.set()
        assert first.result(timeout=10).status_code == 200
