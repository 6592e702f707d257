"""Shared fixtures: small configs written as TOML text, and tables built from them."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

import solver.plan.relative
from solver.dp.build import build_table
from solver.dp.table import Table
from solver.model.config import Config
from solver.model.parse import parse_config
from solver.warmup import warming_up


def pytest_sessionstart(session: pytest.Session) -> None:
    """numba's cache filled before the first test, on every core: the service's code in a
    process per part (``solver.warmup.warming_up``) while this one compiles the build's (a
    small table built); seconds where the cache is warm, and on a fresh one no test waits
    for a compile that a later one would have done anyway."""
    warming = warming_up([small_config()])
    with tempfile.TemporaryDirectory() as folder:
        build_table(small_config(stages=3, horizon_s=3.0), Path(folder) / "warm.h5")
    for process in warming:
        process.join()


@pytest.fixture(autouse=True)
def _unhurried_plans(monkeypatch: pytest.MonkeyPatch) -> None:
    """In-process plans without the service's wall-clock planning time
    (``solver.plan.relative.PLANNING_TIME_S``): a test checks what the restarts find, which on a
    busy machine a 2 s deadline could cut; the deadline has its own test."""
    monkeypatch.setattr(solver.plan.relative, "PLANNING_TIME_S", float("inf"))


ROOT = Path(__file__).resolve().parent.parent

TEMPLATE = """
kind = "workspace"
mode = "{mode}"
dynamics = "{dynamics}"

[robot]
radius_m = 0.2
gear_shaft = 8.0
gear_pendulum = 16.0

[task]
horizon_s = {horizon_s}
stages = {stages}
goal = [{gx}, {gy}]

[bounds]
x_m = [0.0, 1.0]
y_m = [0.0, 1.0]
psi_rad = [-1.5707963267948966, 1.5707963267948966]
phi_rad = [-0.5235987755982988, 0.5235987755982988]
theta_dot_rad_s = [0.0, 1.5707963267948966]
phi_dot_rad_s = [-0.7853981633974483, 0.7853981633974483]

[grid]
x = [0.0, 1.0, {nx}]
y = [0.0, 1.0, {ny}]
psi = [-1.5707963267948966, 1.5707963267948966, {npsi}]
phi = [-0.5235987755982988, 0.5235987755982988, {nphi}]
theta_dot = [0.0, 1.5707963267948966, {ntd}]
phi_dot = [-0.7853981633974483, 0.7853981633974483, {npd}]

[solver]
{solver}
"""


def config_text(
    mode: str = "exact",
    *,
    stages: int = 4,
    horizon_s: float = 4.0,
    gx: float = 1.0,
    gy: float = 1.0,
    nx: int = 6,
    ny: int = 7,
    npsi: int = 5,
    nphi: int = 4,
    ntd: int = 5,
    npd: int = 4,
    solver: str = "",
    dynamics: str = "euler",
) -> str:
    return TEMPLATE.format(**locals())


def small_config(name: str = "small", **kwargs: object) -> Config:
    return parse_config(config_text(**kwargs), name=name)  # type: ignore[arg-type]


RELATIVE_TEMPLATE = """
kind = "relative"
mode = "{mode}"
dynamics = "{dynamics}"

[robot]
radius_m = 0.2
gear_shaft = 8.0
gear_pendulum = 16.0

[task]
horizon_s = {horizon_s}
stages = {stages}

[bounds]
range_m = {range_m}
phi_rad = [-0.5235987755982988, 0.5235987755982988]
theta_dot_rad_s = [0.0, 1.5707963267948966]
phi_dot_rad_s = [-0.7853981633974483, 0.7853981633974483]

[grid]
x = [-{half}, {half}, {nx}]
y = [-{half}, {half}, {ny}]
psi = [-3.141592653589793, 3.141592653589793, {npsi}]
phi = [-0.5235987755982988, 0.5235987755982988, {nphi}]
theta_dot = [0.0, 1.5707963267948966, {ntd}]
phi_dot = [-0.7853981633974483, 0.7853981633974483, {npd}]

[solver]
{solver}
"""


def relative_config(
    name: str = "small_relative",
    mode: str = "exact",
    *,
    stages: int = 4,
    horizon_s: float = 4.0,
    range_m: float = 0.5,
    half: float = 0.6,
    nx: int = 7,
    ny: int = 6,
    npsi: int = 6,
    nphi: int = 4,
    ntd: int = 5,
    npd: int = 4,
    solver: str = "",
    dynamics: str = "euler",
) -> Config:
    """A goal-relative config (docs/algorithm.md, "Any start, any goal"): periodic heading, no
    box."""
    fields = {k: v for k, v in locals().items() if k != "name"}
    return parse_config(RELATIVE_TEMPLATE.format(**fields), name=name)


ROOM_TEMPLATE = """
kind = "workspace"
mode = "{mode}"
dynamics = "{dynamics}"

[robot]
radius_m = 0.2
gear_shaft = 8.0
gear_pendulum = 16.0

[task]
horizon_s = {horizon_s}
stages = {stages}
goal = [1.2, 0.35]

[room]
x_m = [0.0, 1.4]
y_m = [0.0, 1.0]
clearance_m = 0.1

[[room.discs]]
name = "pillar"
centre_m = [0.55, 0.5]
radius_m = 0.12

[[room.rectangles]]
name = "cabinet"
x_m = [0.85, 1.0]
y_m = [0.0, 0.45]

[bounds]
psi_rad = "periodic"
phi_rad = [-0.5235987755982988, 0.5235987755982988]
theta_dot_rad_s = [0.0, 1.5707963267948966]
phi_dot_rad_s = [-0.7853981633974483, 0.7853981633974483]

[grid]
x = [0.1, 1.3, {nx}]
y = [0.1, 0.9, {ny}]
psi = [-3.141592653589793, 3.141592653589793, {npsi}]
phi = [-0.5235987755982988, 0.5235987755982988, {nphi}]
theta_dot = [0.0, 1.5707963267948966, {ntd}]
phi_dot = [-0.7853981633974483, 0.7853981633974483, {npd}]

[solver]
{solver}
"""


def room_config(
    name: str = "small_room",
    mode: str = "exact",
    *,
    stages: int = 4,
    horizon_s: float = 6.0,
    nx: int = 13,
    ny: int = 9,
    npsi: int = 8,
    nphi: int = 3,
    ntd: int = 5,
    npd: int = 5,
    solver: str = "",
    dynamics: str = "euler",
) -> Config:
    """A small room (docs/algorithm.md, "Rooms"): 1.4 m x 1 m, a pillar and a cabinet, the
    goal behind the cabinet, clearance 0.1 m, a periodic heading; on Euler's dynamics or the
    zero-order hold's."""
    fields = {k: v for k, v in locals().items() if k != "name"}
    return parse_config(room_text(**fields), name=name)


def room_text(**fields: object) -> str:
    """``ROOM_TEMPLATE`` with ``room_config``'s defaults, ``fields`` over them."""
    defaults = {"mode": "exact", "stages": 4, "horizon_s": 6.0, "nx": 13, "ny": 9, "npsi": 8,
                "nphi": 3, "ntd": 5, "npd": 5, "solver": "", "dynamics": "euler"}  # fmt: skip
    return ROOM_TEMPLATE.format(**(defaults | fields))


def coarse_relative_config(name: str, dynamics: str = "euler") -> Config:
    """A coarse relative table of the paper's robot, T = 10 s, N = 10, starts up to 0.6 m
    from the goal: builds in about a second."""
    return relative_config(
        name, stages=10, horizon_s=10.0, range_m=0.6, half=0.8, nx=21, ny=21, npsi=24, nphi=13,
        ntd=12, npd=13, solver="rollout_refine = 2\nrotations = 6", dynamics=dynamics,
    )  # fmt: skip


# On ``small_exact_table`` the feedback rule alone leaves the box from here, though the table
# says the goal is reachable: the closed loop is rescued.
RESCUED_START = (0.76, 0.5, 0.09, 0.3)
# On ``small_exact_table`` the table's path from here is a detour, 2.5 times the optimum's cost.
DETOUR_START = (0.15, 0.93, -1.35, -0.39)


@pytest.fixture(scope="session")
def small_exact_table(tmp_path_factory: pytest.TempPathFactory) -> Table:
    """A coarse exact-mode table of the paper's task, T = 10 s, N = 10, built to a real file."""
    cfg = small_config(
        "small_exact",
        stages=10,
        horizon_s=10.0,
        nx=21,
        ny=21,
        npsi=15,
        nphi=9,
        ntd=12,
        npd=11,
        solver="rollout_refine = 2",
    )
    return build_table(cfg, tmp_path_factory.mktemp("tables") / "small_exact.h5")


@contextmanager
def local_cluster() -> Iterator[Any]:
    """A real dask.distributed ``LocalCluster`` on 127.0.0.1, 2 single-threaded worker
    processes."""
    import distributed

    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        yield cluster


@contextmanager
def uvicorn_serving(
    directory: Path,
    output: list[str] | None = None,
    arguments: Sequence[str] = (),
    **settings: str,
) -> Iterator[str]:
    """A real server process (``python -m app`` with ``arguments``) on a free loopback port
    serving ``directory`` (and ``settings``, e.g. ``reload_interval_s="0.2"``, as
    ``SPHERE_DP_`` variables); yields its URL once it is ready. Once it has stopped, its
    output's lines are appended to ``output``."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    env = {**os.environ, "SPHERE_DP_TABLES_DIR": str(directory), "PYTHONPATH": str(ROOT)}
    env |= {f"SPHERE_DP_{key.upper()}": value for key, value in settings.items()}
    env |= {"SPHERE_DP_HOST": "127.0.0.1", "SPHERE_DP_PORT": str(port)}
    command = [sys.executable, "-m", "app", *arguments]  # as the Docker image runs it
    process = subprocess.Popen(
        command, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if process.poll() is not None:
                raise RuntimeError(process.stdout.read().decode() if process.stdout else "exited")
            if time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not become ready in 60 s")
            time.sleep(0.2)
        yield url
    finally:
        process.terminate()
        process.wait(timeout=10)
        if output is not None and process.stdout is not None:
            output.extend(process.stdout.read().decode().splitlines())


def assert_answers_while_held(
    client: Any,
    monkeypatch: pytest.MonkeyPatch,
    target: str,
    method: str,
    url: str,
    body: Any,
) -> None:
    """While ``target`` (a solver call a route makes, e.g. ``app.routes.paths.plan``) is held
    mid-way (until released here) by a request, the service answers ``/healthz``: the request
    runs off the event loop."""
    import importlib
    import threading
    from concurrent.futures import ThreadPoolExecutor

    planning, release = threading.Event(), threading.Event()
    module, name = target.rsplit(".", 1)
    real = getattr(importlib.import_module(module), name)

    def held(*args: object) -> object:
        planning.set()
        release.wait(timeout=10)
        return real(*args)

    monkeypatch.setattr(target, held)
    with ThreadPoolExecutor(1) as pool:
        slow = pool.submit(client.request, method, url, json=body)
        assert planning.wait(timeout=10)
        assert client.get("/healthz").status_code == 200
        assert not slow.done()  # still planning: the health check did not wait for it
        release.set()
        assert slow.result(timeout=10).status_code == 200


def dop853_stage(cfg: Config, state: Any, td: float, pd: float, samples: int = 1) -> Any:
    """One stage of eq. 2 with the control held, by SciPy's DOP853 (apart from
    solver.model.dynamics): the states at ``samples + 1`` evenly spaced times, (samples + 1, 4)."""
    import math

    import numpy as np
    from scipy.integrate import solve_ivp

    rho = cfg.radius_m

    def rates(_: float, s: Any) -> list[float]:
        c = math.cos(s[3])
        return [
            rho * (-td * c * math.sin(s[2]) + pd * math.cos(s[2])),
            rho * (td * c * math.cos(s[2]) + pd * math.sin(s[2])),
            -td * math.sin(s[3]),
            pd,
        ]

    times = np.linspace(0.0, cfg.dt_s, samples + 1)
    out = solve_ivp(rates, (0.0, cfg.dt_s), state, method="DOP853", rtol=1e-12, atol=1e-12,
                    t_eval=times)  # fmt: skip
    return np.asarray(out.y.T)
