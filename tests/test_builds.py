"""Tables on demand (``app.routes.builds``, ``app.jobs``, ``app.auth``): a room described as JSON
built by a real build process and served by a real uvicorn; the tokens, the limits, the
cancels and the restarts; a fuzz of the description."""

from __future__ import annotations

import json
import logging
import os
import random
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from app import jobs as jobs_module
from app.auth import Tokens
from app.jobs import PARENT_ENV, JobError, Jobs, Runner
from app.main import create_app
from app.settings import Settings
from solver.dp.build import build_table
from solver.model.parse import parse_description
from tests.conftest import ROOT, local_cluster, room_text, small_config, uvicorn_serving

TOKEN = "a-token-for-the-tests-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _room(**fields: object) -> dict[str, Any]:
    """A small room on the robot's dynamics, as a client sends it: the TOML read as data."""
    return tomllib.loads(room_text(dynamics="zoh", **fields))


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    """The app on an empty tables directory with a token, its lifespan (and runner) not run:
    requests are answered, no build starts."""
    settings = Settings(tables_dir=tmp_path, admin_token=TOKEN)
    yield TestClient(create_app(settings))


def _jobs(directory: Path) -> list[dict[str, Any]]:
    return Jobs(directory, Settings(tables_dir=directory)).all()


# -- tokens ---------------------------------------------------------------------------------


def test_a_write_without_a_valid_token_is_refused_and_the_token_never_echoed(
    client: TestClient, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    wrong = "not-the-token-" + TOKEN
    with caplog.at_level(logging.DEBUG):
        missing = client.put("/v1/tables/room", json=_room())
        bad = client.put(
            "/v1/tables/room", json=_room(), headers={"Authorization": f"Bearer {wrong}"}
        )
        basic = client.put("/v1/tables/room", json=_room(), headers={"Authorization": "Basic eDp5"})
        in_url = client.put(f"/v1/tables/room?access_token={TOKEN}", json=_room())
        in_url_too = client.put(f"/v1/tables/room?access_token={TOKEN}", json=_room(), headers=AUTH)
        deleted = client.delete("/v1/tables/room", headers={"Authorization": f"Bearer {wrong}"})
    for response in (missing, bad, basic, in_url, in_url_too, deleted):
        assert response.status_code == 401, response.text
        assert response.headers["www-authenticate"].startswith("Bearer")
        assert TOKEN not in response.text and wrong not in response.text
    assert "needs a token" in missing.json()["detail"][0]["msg"]
    assert bad.json()["detail"][0]["msg"] == "the bearer token is not valid"
    assert "in the URL" in in_url.json()["detail"][0]["msg"]
    served = [r for r in caplog.records if r.name.split(".")[0] in ("app", "uvicorn")]
    assert served and not any(TOKEN in r.getMessage() for r in served)
    assert _jobs(tmp_path) == []


def test_with_no_token_configured_the_writes_are_off(tmp_path: Path) -> None:
    client = TestClient(create_app(Settings(tables_dir=tmp_path)))
    for response in (
        client.put("/v1/tables/room", json=_room(), headers=AUTH),
        client.delete("/v1/tables/room", headers=AUTH),
        client.delete("/v1/jobs/" + "0" * 32, headers=AUTH),
    ):
        assert response.status_code == 403
        assert "SPHERE_DP_ADMIN_TOKEN" in response.json()["detail"][0]["msg"]
    assert client.get("/v1/jobs").json() == {"jobs": []}  # reads stay open


def test_tokens_from_a_file_and_reads_protected_where_asked(tmp_path: Path) -> None:
    tokens = tmp_path / "tokens"
    tokens.write_text(f"# the operators\n\n{TOKEN}  # alice\nsecond-token\n")
    settings = Settings(tables_dir=tmp_path, admin_tokens_file=tokens, protect_reads=True)
    client = TestClient(create_app(settings))
    assert client.get("/v1/tables").status_code == 401
    assert client.get("/v1/tables", headers=AUTH).status_code == 200
    assert (
        client.get("/v1/tables", headers={"Authorization": "Bearer second-token"}).status_code
        == 200
    )
    assert client.get("/v1/tables", headers={"Authorization": "Bearer alice"}).status_code == 401
    assert client.get("/healthz").status_code == 200  # the probes are not the API


def test_a_token_is_checked_in_the_same_time_whatever_it_shares_with_the_right_one() -> None:
    """The time to check a token that shares all but its last character with the right one
    and one of the same length that shares none: within 25 % of each other (the digests are
    compared, every configured token each time). Each the fastest of 9 rounds of 2,000 checks,
    the rounds taken in turn so that a busy moment slows them all. (A token of another length
    costs its own digest's time, a few percent apart: it tells nothing of the right one.)"""
    tokens = Tokens.from_settings(Settings(admin_token=TOKEN))
    candidates = {
        "all but the last": TOKEN[:-1] + "X",
        "none": "Y" * len(TOKEN),
        "shorter": "Z" * 5,
    }
    rounds: dict[str, list[float]] = {label: [] for label in candidates}
    for _ in range(9):
        for label, token in candidates.items():
            began = time.perf_counter()
            for _ in range(2000):
                tokens.matches(token)
            rounds[label].append(time.perf_counter() - began)
    fastest = {label: min(times) for label, times in rounds.items()}
    same_length = [fastest["all but the last"], fastest["none"]]
    assert max(same_length) / min(same_length) < 1.25, fastest
    assert tokens.matches(TOKEN) and not any(tokens.matches(t) for t in candidates.values())


# -- the description and the limits ---------------------------------------------------------


@pytest.mark.parametrize(
    ("body", "status", "words"),
    [
        ("{not json", 400, "not JSON"),
        ("[1, 2]", 422, "JSON object"),
        (json.dumps(_room() | {"colour": "red"}), 422, "unknown key 'colour'"),
        (json.dumps({**_room(), "robot": {"radius_m": None}}), 422, "robot.radius_m: null"),
        (json.dumps({**_room(), "robot": [1, 2]}), 422, "robot: must be a table"),
        (json.dumps(_room(nx=2000, ny=2000, ntd=50, npd=50)), 422, "the most allowed here"),
    ],
)
def test_a_bad_description_is_a_clear_error_and_starts_nothing(
    client: TestClient, tmp_path: Path, body: str, status: int, words: str
) -> None:
    response = client.put(
        "/v1/tables/room", content=body, headers=AUTH | {"Content-Type": "application/json"}
    )
    assert response.status_code == status, response.text
    assert words in response.json()["detail"][0]["msg"]
    assert _jobs(tmp_path) == []


def test_a_bad_name_is_refused(client: TestClient) -> None:
    response = client.put("/v1/tables/a.b", json=_room(), headers=AUTH)
    assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["path", "name"]


def test_the_description_is_the_toml_config_as_json_validated_by_the_same_code() -> None:
    """A TOML config read by ``tomllib`` is a valid description: the same table."""
    cfg = parse_description(_room(), "room", max_work=1e12)
    again = parse_description(tomllib.loads(cfg.source_toml), "room", max_work=1e12)
    assert again == cfg and cfg.dynamics == "zoh" and cfg.room is not None


def test_a_table_being_built_is_a_409_and_a_full_queue_a_429(tmp_path: Path) -> None:
    settings = Settings(tables_dir=tmp_path, max_queued_builds=2)
    jobs = Jobs(tmp_path, settings)
    cfg = parse_description(_room(), "first", max_work=1e12)
    jobs.submit(cfg, cfg.source_toml)
    with pytest.raises(JobError) as conflict:
        jobs.submit(cfg, cfg.source_toml)
    assert conflict.value.status == 409 and "being built" in conflict.value.message
    second = parse_description(_room(), "second", max_work=1e12)
    jobs.submit(second, second.source_toml)
    third = parse_description(_room(), "third", max_work=1e12)
    with pytest.raises(JobError) as full:
        jobs.submit(third, third.source_toml)
    assert full.value.status == 429 and full.value.headers == {"Retry-After": "30"}
    big = Settings(tables_dir=tmp_path, max_table_bytes=1000)
    with pytest.raises(JobError) as large:
        Jobs(tmp_path, big).submit(third, third.source_toml)
    assert large.value.status == 422 and "MB" in large.value.message


def test_a_queued_job_is_cancelled_at_once_and_leaves_nothing(tmp_path: Path) -> None:
    jobs = Jobs(tmp_path, Settings(tables_dir=tmp_path))
    cfg = parse_description(_room(), "room", max_work=1e12)
    job = jobs.submit(cfg, cfg.source_toml)
    assert jobs.cancel(job["id"])["state"] == "cancelled"
    assert [p.name for p in (tmp_path / ".jobs" / job["id"]).iterdir()] == ["job.json"]
    assert not list(tmp_path.glob("room.*"))


def test_a_build_without_the_disk_space_it_needs_fails_saying_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    jobs = Jobs(tmp_path, Settings(tables_dir=tmp_path))
    cfg = parse_description(_room(), "room", max_work=1e12)
    job = jobs.submit(cfg, cfg.source_toml)
    monkeypatch.setattr(jobs_module.shutil, "disk_usage", lambda _: type("U", (), {"free": 10}))
    runner = Runner(jobs)
    assert runner._take_lock()
    runner._tend()
    failed = jobs.get(job["id"])
    assert failed["state"] == "failed" and "not enough free space" in failed["reason"]
    assert not list(tmp_path.glob("room.*"))


def test_a_restart_marks_the_build_it_interrupted_failed_and_removes_its_files(
    tmp_path: Path,
) -> None:
    jobs = Jobs(tmp_path, Settings(tables_dir=tmp_path))
    cfg = parse_description(_room(), "room", max_work=1e12)
    job = jobs.claim(jobs.submit(cfg, cfg.source_toml)["id"])
    assert job is not None and job["state"] == "running"
    folder = tmp_path / ".jobs" / job["id"]
    (folder / "room.h5.tmp").write_bytes(b"half a table")  # what the stopped build left
    assert Runner(jobs)._take_lock()  # the restarted service's runner
    interrupted = jobs.get(job["id"])
    assert interrupted["state"] == "failed" and "interrupted" in interrupted["reason"]
    assert [p.name for p in folder.iterdir()] == ["job.json"]


# -- end to end: a real uvicorn, a real build process ---------------------------------------


def _until_finished(client: httpx.Client, job_id: str, timeout_s: float = 120) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in ("done", "failed", "cancelled"):
            return job
        assert time.monotonic() < deadline, job
        time.sleep(0.1)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    directory = tmp_path_factory.mktemp("on-demand")
    build_table(small_config("live", horizon_s=8.0), directory / "live.h5")
    with uvicorn_serving(directory, admin_token=TOKEN, reload_interval_s="0.2") as url:
        yield url, directory


def test_a_room_put_over_http_is_built_then_planned_in_then_withdrawn(
    service: tuple[str, Path],
) -> None:
    url, directory = service
    with httpx.Client(base_url=url, timeout=30, headers=AUTH) as client:
        put = client.put("/v1/tables/room", json=_room())
        assert put.status_code == 202, put.text
        assert put.headers["location"] == f"/v1/jobs/{put.json()['id']}"
        job = _until_finished(client, put.json()["id"])
        assert job["state"] == "done", job
        assert job["progress"]["stage"] == job["progress"]["stages"] == 4
        deadline = time.monotonic() + 30
        while client.get("/v1/tables/room").status_code != 200:  # the hot reload serves it
            assert time.monotonic() < deadline
            time.sleep(0.1)
        path = client.post(
            "/v1/tables/room/path", json={"start": {"x": 0.2, "y": 0.8, "psi": 0, "phi": 0}}
        )
        assert path.status_code == 200 and path.json()["table"] == "room"
        assert (directory / "room.toml").read_text() == tomllib_text(_room())
        assert client.delete("/v1/tables/room").status_code == 204
        assert client.get("/v1/tables/room").status_code == 404
        assert not list(directory.glob("room.*"))
        assert client.get("/v1/tables/live").status_code == 200


def tomllib_text(description: dict[str, Any]) -> str:
    return parse_description(description, "room", max_work=1e12).source_toml


def test_a_running_build_is_cancelled_and_leaves_nothing(service: tuple[str, Path]) -> None:
    url, directory = service
    slow = _room(stages=20, horizon_s=20.0, nx=41, ny=25, npsi=24, nphi=7, ntd=13, npd=11)
    with httpx.Client(base_url=url, timeout=30, headers=AUTH) as client:
        job_id = client.put("/v1/tables/slow", json=slow).json()["id"]
        deadline = time.monotonic() + 60
        while client.get(f"/v1/jobs/{job_id}").json()["state"] != "running":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert client.put("/v1/tables/slow", json=slow).status_code == 409
        cancelled = client.delete(f"/v1/jobs/{job_id}")
        assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    assert not list(directory.glob("slow*"))
    assert [p.name for p in (directory / ".jobs" / job_id).iterdir()] == ["job.json"]


def test_a_room_put_over_http_is_built_on_a_dask_cluster(tmp_path: Path) -> None:
    """With ``SPHERE_DP_SCHEDULER`` naming a real ``LocalCluster`` (two worker processes), the
    job's build runs there (``python -m solver build --scheduler``: its tasks reach the
    scheduler) and the table is served."""
    build_table(small_config("live", horizon_s=8.0), tmp_path / "live.h5")
    with (
        local_cluster() as cluster,
        uvicorn_serving(
            tmp_path, admin_token=TOKEN, reload_interval_s="0.2",
            scheduler=cluster.scheduler_address,
        ) as url,
        httpx.Client(base_url=url, timeout=30, headers=AUTH) as client,
    ):  # fmt: skip
        assert not cluster.scheduler.task_prefixes  # nothing has run on it
        put = client.put("/v1/tables/room", json=_room())
        assert put.status_code == 202, put.text
        job = _until_finished(client, put.json()["id"])
        assert job["state"] == "done", job
        assert cluster.scheduler.task_prefixes  # the build's tasks ran there
        deadline = time.monotonic() + 30
        while client.get("/v1/tables/room").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert client.get("/v1/tables/room").json()["dynamics"] == "zoh"


def test_a_build_stops_when_the_worker_that_started_it_dies(tmp_path: Path) -> None:
    """``app.build_process``: a build runs on ``SCHED_IDLE``; one whose parent dies mid-way is
    sent SIGTERM, stops within seconds and leaves no temporary file; one started for a parent
    already gone does not begin."""
    config = tmp_path / "slow.toml"
    config.write_text(
        room_text(stages=20, horizon_s=20.0, nx=41, ny=25, npsi=24, nphi=7, ntd=13, npd=11)
    )
    out = tmp_path / "out"
    out.mkdir()
    build = [sys.executable, "-m", "app.build_process", "build", str(config), "--out", str(out),
             "--no-warm-up"]  # fmt: skip
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT.format(command=build)],
        stdout=subprocess.PIPE,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert parent.stdout is not None
    child = int(parent.stdout.readline())
    deadline = time.monotonic() + 10
    while os.sched_getscheduler(child) != os.SCHED_IDLE:  # once it has started
        assert time.monotonic() < deadline, "the build does not yield the cores (SCHED_IDLE)"
        time.sleep(0.02)
    assert parent.wait(timeout=30) == 0
    deadline = time.monotonic() + 20
    while _alive(child):
        assert time.monotonic() < deadline, "the build outlived the worker that started it"
        time.sleep(0.1)
    assert list(out.iterdir()) == []
    orphan = subprocess.run(
        build, cwd=ROOT, capture_output=True, env={**os.environ, PARENT_ENV: "1"}, timeout=60
    )
    assert orphan.returncode == 1 and b"has stopped" in orphan.stderr


# A worker that starts a build (its pid printed), lets it run two seconds and dies at once.
PARENT = """
import os, subprocess, sys, time
env = {{**os.environ, "SPHERE_DP_BUILD_PARENT": str(os.getpid())}}
child = subprocess.Popen({command}, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
print(child.pid, flush=True)
time.sleep(2.0)
os._exit(0)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_failed_build_says_why_and_leaves_nothing(tmp_path: Path) -> None:
    """A build process that exits with an error: the job failed, its reason the build's last
    line, nothing left in the tables directory or the job's folder but ``job.json``."""

    class Failing(Runner):
        def _command(self, job: dict[str, Any], folder: Path) -> list[str]:
            return [
                sys.executable,
                "-c",
                "import sys; print('stage 1/4'); sys.exit('out of memory')",
            ]

    jobs = Jobs(tmp_path, Settings(tables_dir=tmp_path))
    cfg = parse_description(_room(), "room", max_work=1e12)
    job = jobs.submit(cfg, cfg.source_toml)
    runner = Failing(jobs)
    assert runner._take_lock()
    deadline = time.monotonic() + 30
    while jobs.get(job["id"])["state"] in ("queued", "running"):
        assert time.monotonic() < deadline
        runner._tend()
        time.sleep(0.05)
    failed = jobs.get(job["id"])
    assert failed["state"] == "failed" and failed["reason"] == "the build failed: out of memory"
    assert not list(tmp_path.glob("room.*"))
    assert [p.name for p in (tmp_path / ".jobs" / job["id"]).iterdir()] == ["job.json"]


def test_the_fuzzed_description_never_5xx_and_no_invalid_one_builds(tmp_path: Path) -> None:
    """1,200 mutations of a valid room (``_mutated``): every answer a 202 or a 4xx naming what
    is wrong, a job only for a 202, and each 202's description a valid config."""
    settings = Settings(tables_dir=tmp_path, admin_token=TOKEN, max_queued_builds=10_000)
    client = TestClient(create_app(settings))  # no lifespan: nothing builds
    rng = random.Random(20261225)
    accepted = 0
    for case in range(1200):
        body = _mutated(_room(), rng)
        response = client.put(f"/v1/tables/fuzz{case}", json=body, headers=AUTH)
        assert response.status_code in (202, 409, 413, 422), (body, response.text)
        if response.status_code == 202:
            accepted += 1
            parse_description(body, "check", max_work=settings.max_build_evaluations)
        else:
            assert response.json()["detail"][0]["msg"]
    assert len(_jobs(tmp_path)) == accepted
    assert 0 < accepted < 1200


_VALUES: list[Any] = [None, True, 0, -1, 1e308, 0.5, "", "x", [], [1], {}, {"a": 1}, [[[]]]]


def _mutated(description: dict[str, Any], rng: random.Random) -> dict[str, Any]:
    """``description`` with 0-3 random changes (the fuzz's generator), each at a random key
    or list item at any depth: dropped, replaced by another JSON value, a number scaled, a
    list cut short, or a key added."""
    body = json.loads(json.dumps(description))
    for _ in range(rng.choice([0, 1, 1, 2, 3])):
        parent, key = rng.choice(_places(body))
        item, change = parent[key], rng.random()
        if change < 0.2 and isinstance(parent, dict):
            del parent[key]
        elif change < 0.5:
            parent[key] = rng.choice(_VALUES)
        elif change < 0.75 and isinstance(item, int | float) and not isinstance(item, bool):
            parent[key] = item * rng.choice([-1, 0, 0.5, 2, 10, 1e6])
        elif change < 0.9 and isinstance(item, list):
            parent[key] = item[: rng.randrange(len(item) + 1)]
        elif isinstance(item, dict):
            item[rng.choice(["extra", "grid", "Robot", ""])] = rng.choice(_VALUES)
    return body


def _places(value: Any) -> list[tuple[Any, Any]]:
    """Every (container, key) pair in ``value``, at any depth."""
    items = value.items() if isinstance(value, dict) else enumerate(value)
    places = []
    for key, item in list(items):
        places.append((value, key))
        if isinstance(item, dict | list):
            places += _places(item)
    return places
