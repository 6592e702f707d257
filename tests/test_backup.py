"""The numba backup kernel against the plain-NumPy reference on tiny grids, in both modes and
both table kinds (a relative table's periodic heading included) and in a room with obstacles."""

from __future__ import annotations

import numpy as np
import pytest

from references.backup import reference_solve
from solver.dp.backup import NextStage, Stage, backup_stage, solve
from solver.dp.table import StageArrays, stored_controls
from solver.model.config import Config
from solver.model.dynamics import problem_of
from solver.model.grid import grid_of
from tests.conftest import relative_config, room_config, small_config

CASES = {
    "exact": dict(mode="exact", horizon_s=8.0),
    "paper-nearest": dict(mode="paper", solver='lookup = "nearest"\nterminal_penalty = 50.0'),
    "paper-linear": dict(mode="paper", solver='lookup = "linear"\nterminal_penalty = 50.0'),
    "exact-long": dict(mode="exact", stages=6, horizon_s=8.0, gx=0.6, gy=0.8, nphi=5, npd=5),
    "relative-exact": dict(kind="relative", stages=5, horizon_s=5.0),
    "relative-paper": dict(kind="relative", mode="paper", solver="terminal_penalty = 50.0"),
    # zoh: 1 s stages, as on the served tables (with 2 s stages the landing's Newton
    # iteration may pick another root than the reference's where one is near the bounds)
    # (the goal off the box's corner and a finer x-y grid: stages are judged along their arcs,
    # whose points between the ends keep a margin inside the box, and on a coarse grid most
    # nodes lie on its edge)
    "exact-zoh": dict(mode="exact", horizon_s=4.0, gx=0.7, gy=0.9, nx=11, ny=11, dynamics="zoh"),
    "exact-long-zoh": dict(
        mode="exact", stages=6, horizon_s=6.0, gx=0.6, gy=0.8, nphi=5, npd=5, dynamics="zoh"
    ),
    "relative-exact-zoh": dict(kind="relative", stages=5, horizon_s=5.0, dynamics="zoh"),
    "room-exact": dict(kind="room"),
    "room-paper": dict(kind="room", mode="paper", solver="terminal_penalty = 50.0"),
    "room-exact-zoh": dict(kind="room", dynamics="zoh", stages=6, horizon_s=6.0),  # (arcs)
}


def case_config(case: str) -> Config:
    kwargs = dict(CASES[case])
    kind = kwargs.pop("kind", "workspace")
    if kind == "relative":
        return relative_config(**kwargs)  # type: ignore[arg-type]
    if kind == "room":
        return room_config(**kwargs)  # type: ignore[arg-type]
    return small_config(**kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("case", CASES)
def test_kernel_equals_reference(case: str) -> None:
    cfg = case_config(case)
    fast = StageArrays.allocate(cfg)
    solve(cfg, fast)
    ref = reference_solve(cfg)

    v_fast, v_ref = fast.feasibility.astype(float), ref["feasibility"]
    assert np.allclose(v_fast, v_ref, rtol=1e-5, atol=1e-6)
    # the verdict agrees at every node, those within 1e-5 of V = 0 included (a float32 V that
    # close is settled by the float64 lookup; every case has such nodes: 4-749 of them)
    assert np.array_equal(v_fast <= 0, v_ref <= 0)
    clear = np.abs(v_ref) > 1e-5
    assert np.count_nonzero(~clear) >= 4
    feasible = (v_ref <= 0) & clear
    if cfg.mode == "exact":  # a non-trivial mix of reachable and unreachable nodes
        assert feasible.sum() >= 50 and (v_ref > 0).sum() >= 50
    assert np.allclose(fast.cost_to_go[feasible], ref["cost_to_go"][feasible], rtol=1e-5)
    assert np.all(np.isinf(fast.cost_to_go[(v_ref > 0) & clear]))
    # the kernel's control costs what the reference's best control costs (ties may differ)
    td, pd = (np.array(a.values()) for a in cfg.control_grid)
    stored = [stored_controls(fast, cfg, k) for k in range(cfg.stages)]
    i_td = np.abs(np.stack([u[0] for u in stored])[..., None] - td).argmin(-1)
    i_pd = np.abs(np.stack([u[1] for u in stored])[..., None] - pd).argmin(-1)
    q_chosen = np.take_along_axis(ref["q"], (i_td * pd.size + i_pd)[..., None], -1)[..., 0]
    grid_stages = slice(0, cfg.stages - 1) if cfg.mode == "exact" else slice(None)
    mask = feasible[grid_stages]
    q_best = ref["q"][grid_stages].min(-1)
    assert np.allclose(q_chosen[grid_stages][mask], q_best[mask], rtol=1e-5)


def test_exact_mode_last_stage_control_reaches_goal_from_every_feasible_node() -> None:
    cfg = small_config(mode="exact", horizon_s=8.0)
    out = StageArrays.allocate(cfg)
    solve(cfg, out)
    n = cfg.stages
    x, y, psi, phi = (np.array(a.values()) for a in cfg.state_grid)
    psi, phi, x, y = np.meshgrid(psi, phi, x, y, indexing="ij")
    td, pd = out.last_control[0].astype(float), out.last_control[1].astype(float)
    rdt = cfg.radius_m * cfg.dt_s
    x1 = x + rdt * (-td * np.cos(phi) * np.sin(psi) + pd * np.cos(psi))
    y1 = y + rdt * (td * np.cos(phi) * np.cos(psi) + pd * np.sin(psi))
    feasible = out.feasibility[n - 1] <= 0
    assert 0 < feasible.sum() < feasible.size
    assert np.allclose(x1[feasible], 1.0, atol=1e-5) and np.allclose(y1[feasible], 1.0, atol=1e-5)
    assert np.all(td[feasible] >= -1e-6) and np.all(td[feasible] <= np.pi / 2 + 1e-6)
    assert np.all(np.abs(pd[feasible]) <= np.pi / 4 + 1e-6)


def test_a_float32_verdict_too_close_to_call_is_the_float64_one() -> None:
    """A next stage whose V, interpolated at a successor, lies within float32 rounding of 0:
    V linear in x, ``A*(x - c)`` with c a hair (1e-11 to 2e-10 m) either side of the
    successor's x, so that the float32 blend's error (~1e-10) exceeds the value. The stored
    verdict is the sign of the float64 interpolation of the stored float32 values at every
    such c (the kernel settles a V that close in float64, ``solver.dp.backup.BORDER``)."""
    cfg = small_config(mode="paper", nx=6, ny=7, npsi=5, nphi=4)
    g, p = grid_of(cfg), problem_of(cfg)
    td, pd = np.array([0.0]), np.array([0.05])  # one control: psi kept, x moves by 0.01 m at psi 0
    shape = (g.npsi, g.nphi, g.nx, g.ny)
    node = (2, 1, 2, 3)  # psi = 0, phi = -0.17, x = 0.4, y = 0.5: successor x 0.41, y 0.5
    x1 = g.x0 + 2 * g.hx + 0.2 * p.dt_s * 0.05
    a = (x1 - g.x0) / g.hx - 2  # the successor's weight on x node 3
    checked = 0
    for delta in [k * 1e-11 for k in range(-20, 21) if k]:
        c = x1 + delta
        xs = np.array([g.x0 + i * g.hx for i in range(g.nx)])
        v_next = np.broadcast_to((xs - c)[None, None, :, None], shape).astype(np.float32)
        v64 = (1 - a) * float(v_next[2, 1, 2, 3]) + a * float(v_next[2, 1, 3, 3])
        if abs(v64) < 1e-13:  # too close to 0 for this replica's own rounding to decide
            continue
        next_stage = NextStage(
            v=np.ascontiguousarray(v_next),
            feasible=np.ascontiguousarray((v_next <= 0).astype(np.float32)),
            masked_cost=np.zeros(shape, np.float32),
        )
        out = Stage(*(np.empty(shape, np.float32) for _ in range(4)))
        backup_stage(next_stage, g, p, td, pd, False, out)
        assert (out.v[node] <= 0) == (v64 <= 0), (delta, v64, out.v[node])
        checked += 1
    assert checked >= 30
