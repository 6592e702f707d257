"""Rollouts and policies: each step obeys the model, the closed loop lands on the goal, and the
re-optimised control at a node agrees with what the backup stored there."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from references.backup import reference_step
from references.optimum import optimum
from solver.dp.backup import solve
from solver.dp.table import StageArrays, Table, stored_controls
from solver.model.grid import excluded_by_floor, level_floor, locate_psi, lookup
from solver.plan.candidates import bound_controls, landing_controls, ranked
from solver.plan.cores import CORES, each
from solver.plan.policy import control_at, reoptimise
from solver.plan.rollout import RESCUE_CANDIDATES, improved, rollout
from solver.plan.scoring import scores, searched
from tests.conftest import RESCUED_START, relative_config, room_config, small_config

START = (0.0, 0.0, 0.0, 0.0)


def _nearest_node(table: Table, state: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(
        min(axis.values(), key=lambda node: abs(node - value))
        for axis, value in zip(table.cfg.state_grid, state, strict=True)
    )


@pytest.mark.parametrize("mode", ["closed_loop", "open_loop", "grid"])
def test_every_rollout_obeys_the_model(small_exact_table: Table, mode: str) -> None:
    path = rollout(small_exact_table, (0.1, 0.05, 0.2, -0.1), mode)
    cfg = small_exact_table.cfg
    assert len(path.x) == cfg.stages + 1 and len(path.theta_dot) == cfg.stages
    states = list(zip(path.x, path.y, path.psi, path.phi, strict=True))
    for k in range(cfg.stages):
        here = _nearest_node(small_exact_table, states[k]) if mode == "grid" else states[k]
        expected = reference_step(cfg, *here, path.theta_dot[k], path.phi_dot[k])
        assert states[k + 1] == pytest.approx(expected, abs=1e-12)
    assert path.t == pytest.approx([k * cfg.dt_s for k in range(cfg.stages + 1)])
    assert path.omega_shaft == pytest.approx([8 * u for u in path.theta_dot])
    assert path.omega_pendulum == pytest.approx([16 * u for u in path.phi_dot])
    assert path.cost == pytest.approx(
        sum(cfg.dt_s * (a**2 + 4 * b**2) for a, b in zip(path.theta_dot, path.phi_dot, strict=True))
    )
    assert path.energy == pytest.approx(64 * path.cost)
    assert path.terminal_error == pytest.approx(math.hypot(path.x[-1] - 1, path.y[-1] - 1))
    inside = all(
        b.lo - 1e-6 * b.width <= v <= b.hi + 1e-6 * b.width
        for state in states
        for v, b in zip(state, cfg.state_bounds, strict=True)
    ) and all(
        b.lo - 1e-6 * b.width <= v <= b.hi + 1e-6 * b.width
        for u in zip(path.theta_dot, path.phi_dot, strict=True)
        for v, b in zip(u, cfg.control_bounds, strict=True)
    )
    assert path.admissible == inside


def test_closed_loop_lands_on_the_goal_near_the_optimum(small_exact_table: Table) -> None:
    path = rollout(small_exact_table, START)
    assert path.reached and path.feasible
    assert path.terminal_error < 1e-9
    cfg = small_exact_table.cfg
    for k in range(cfg.stages):
        assert cfg.control_bounds[0].lo <= path.theta_dot[k] <= cfg.control_bounds[0].hi
        assert cfg.control_bounds[1].lo <= path.phi_dot[k] <= cfg.control_bounds[1].hi
        cfg.check_state((path.x[k + 1], path.y[k + 1], path.psi[k + 1], path.phi[k + 1]))
    best = optimum(cfg, START, guesses=4)
    assert best.feasible
    assert best.cost <= path.cost <= 1.03 * best.cost  # coarse table: within 3 %


def test_a_closed_loop_the_feedback_rule_cannot_finish_is_rescued(
    small_exact_table: Table,
) -> None:
    table, cfg = small_exact_table, small_exact_table.cfg
    rule = rollout(table, RESCUED_START, improve=False)
    assert rule.feasible and not (rule.reached and rule.admissible)
    path = rollout(table, RESCUED_START)
    assert path.reached and path.admissible and path.feasible
    k = path.deviates_at
    assert k is not None
    assert (path.theta_dot[:k], path.phi_dot[:k]) == (rule.theta_dot[:k], rule.phi_dot[:k])
    states = list(zip(path.x, path.y, path.psi, path.phi, strict=True))
    tried = ranked(table, k, states[k])[:RESCUE_CANDIDATES] + bound_controls(table, states[k])
    assert (path.theta_dot[k], path.phi_dot[k]) in tried
    assert (path.theta_dot[k], path.phi_dot[k]) != (rule.theta_dot[k], rule.phi_dot[k])
    for i in range(cfg.stages):
        expected = reference_step(cfg, *states[i], path.theta_dot[i], path.phi_dot[i])
        assert states[i + 1] == pytest.approx(expected, abs=1e-12)
    assert optimum(cfg, RESCUED_START, guesses=4).cost <= path.cost + 1e-9


def test_the_rescue_stops_at_its_deadline(small_exact_table: Table) -> None:
    """``improved`` with its deadline passed tries no rollout: the rule's path as it was; with
    one in the future, the same rescue as without (its candidates spread over the cores)."""
    table = small_exact_table
    rule = rollout(table, RESCUED_START, improve=False)
    late = improved(table, rule, deadline=time.monotonic() - 1.0)
    assert late.theta_dot == rule.theta_dot and not late.good
    rescued = improved(table, rule, deadline=time.monotonic() + 600.0)
    assert rescued.good and rescued == rollout(table, RESCUED_START)


def test_a_rescue_for_the_polish_ends_at_its_first_path_that_reaches(
    small_exact_table: Table,
) -> None:
    """``improved`` with ``reach_only``: the rescue's first reaching path, one control off the
    feedback rule at the stage where the full rescue first deviates too, the rule's path from
    the next state on; the full rescue goes on improving it, never to a dearer path."""
    table = small_exact_table
    rule = rollout(table, RESCUED_START, improve=False)
    full = improved(table, rule)
    first = improved(table, rule, reach_only=True)
    assert first.good and full.good and full.cost <= first.cost
    k = first.deviates_at
    assert k is not None and k == full.deviates_at
    assert first.theta_dot[:k] == rule.theta_dot[:k]
    after = (first.x[k + 1], first.y[k + 1], first.psi[k + 1], first.phi[k + 1])
    tail = rollout(table, after, stage=k + 1, improve=False)
    assert first.theta_dot[k + 1 :] == tail.theta_dot and first.phi_dot[k + 1 :] == tail.phi_dot


def test_a_closed_loop_that_reaches_follows_the_feedback_rule(small_exact_table: Table) -> None:
    path = rollout(small_exact_table, START)
    assert path.deviates_at is None
    assert path == rollout(small_exact_table, START, improve=False)
    for k, state in enumerate(zip(path.x, path.y, path.psi, path.phi, strict=True)):
        if k < small_exact_table.cfg.stages:
            control = control_at(small_exact_table, state, k, "reoptimised")
            assert (control.theta_dot, control.phi_dot) == (path.theta_dot[k], path.phi_dot[k])


def test_grid_and_open_loop_share_controls(small_exact_table: Table) -> None:
    grid = rollout(small_exact_table, (0.02, 0.01, 0.0, 0.0), "grid")
    open_loop = rollout(small_exact_table, (0.02, 0.01, 0.0, 0.0), "open_loop")
    assert grid.theta_dot == open_loop.theta_dot and grid.phi_dot == open_loop.phi_dot
    assert (grid.x[0], grid.y[0]) == (0.0, 0.0)  # the grid path starts at the nearest node
    assert (open_loop.x[0], open_loop.y[0]) == (0.02, 0.01)


def test_unreachable_start_is_reported_with_admissible_controls(small_exact_table: Table) -> None:
    path = rollout(small_exact_table, (0.0, 0.0, 1.5, 0.5))  # facing away, 1.4 m to go
    cfg = small_exact_table.cfg
    assert not path.feasible and not path.reached
    assert all(cfg.control_bounds[0].lo <= u <= cfg.control_bounds[0].hi for u in path.theta_dot)
    control = control_at(small_exact_table, (0.0, 0.0, 1.5, 0.5), 0, "reoptimised")
    assert not control.feasible and math.isinf(control.cost_to_go)


def test_bad_inputs_are_refused(small_exact_table: Table) -> None:
    with pytest.raises(ValueError, match="x=1.5 is outside"):
        rollout(small_exact_table, (1.5, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="mode='fast'"):
        rollout(small_exact_table, START, "fast")
    with pytest.raises(ValueError, match=r"stage=10 is out of range \[0, 9\]"):
        control_at(small_exact_table, START, 10, "nearest")
    with pytest.raises(ValueError, match="method='best'"):
        control_at(small_exact_table, START, 0, "best")
    with pytest.raises(ValueError, match="phi must be a finite number"):
        control_at(small_exact_table, (0.0, 0.0, 0.0, math.inf), 0, "nearest")


@pytest.mark.parametrize("mode", ["exact", "paper"])
def test_reoptimised_control_at_a_node_matches_the_backup(mode: str) -> None:
    solver = "" if mode == "exact" else 'lookup = "linear"\nterminal_penalty = 50.0'
    cfg = small_config(mode=mode, stages=5, horizon_s=8.0, solver=solver)
    arrays = StageArrays.allocate(cfg)
    solve(cfg, arrays)
    table = Table(cfg, arrays)
    # paper mode's last stage re-optimises against the true terminal penalty, not its samples
    stages = cfg.stages if mode == "exact" else cfg.stages - 1
    rng = np.random.default_rng(0)
    feasible = np.argwhere(arrays.feasibility[:stages] <= 0)
    anywhere = np.argwhere(arrays.feasibility[:stages] < np.inf)
    picks = [*rng.choice(feasible, 150), *rng.choice(anywhere, 150)]
    for index in map(tuple, picks):
        k, ip, iq, ix, iy = (int(i) for i in index)
        node = tuple(cfg.state_grid[a].values()[i] for a, i in ((0, ix), (1, iy), (2, ip), (3, iq)))
        control = control_at(table, node, k, "reoptimised")
        assert control.feasible == bool(arrays.feasibility[index] <= 0)
        if control.feasible:
            assert control.cost_to_go == pytest.approx(float(arrays.cost_to_go[index]), rel=1e-5)
        stored = control_at(table, node, k, "nearest")
        theta_dot, phi_dot = stored_controls(arrays, cfg, k)
        assert (stored.theta_dot, stored.phi_dot) == (
            float(theta_dot[ip, iq, ix, iy]),
            float(phi_dot[ip, iq, ix, iy]),
        )


@pytest.mark.parametrize(
    "state",
    [(0.9, 0.95, 0.3, 0.4), (0.05, 0.5, -1.4, -0.45), (0.5, 0.5, 0.0, 0.0), (0.97, 0.02, 1.5, 0.5)],
)
def test_bound_controls_land_exactly_on_a_bound(small_exact_table: Table, state: tuple) -> None:  # type: ignore[type-arg]
    """Each of the refined search's bound controls is admissible and puts the next state on a
    bound (eq. 10-11 by the independent reference step); every reachable bound gets some."""
    cfg, table = small_exact_table.cfg, small_exact_table
    tds, pds = landing_controls(*state, table.problem, *table.controls)
    (td_b, pd_b), hit = cfg.control_bounds, set()
    for td, pd in zip(tds, pds, strict=True):
        assert td_b.lo <= td <= td_b.hi and pd_b.lo <= pd <= pd_b.hi
        after = reference_step(cfg, *state, td, pd)
        on = {
            (axis, side)
            for axis, (value, bounds) in enumerate(zip(after, cfg.state_bounds, strict=True))
            for side, edge in (("lo", bounds.lo), ("hi", bounds.hi))
            if abs(value - edge) < 1e-12
        }
        assert on, f"({td}, {pd}) lands on no bound"
        hit |= on
    # every bound the next state crosses as phi_dot sweeps its range with a grid theta_dot
    # (x, y, phi), or as theta_dot sweeps its range with a grid phi_dot (psi)
    td_grid, pd_grid = (axis.values() for axis in cfg.control_grid)
    by_td = [
        (reference_step(cfg, *state, td, pd_b.lo), reference_step(cfg, *state, td, pd_b.hi))
        for td in td_grid
    ]
    by_pd = [
        (reference_step(cfg, *state, td_b.lo, pd), reference_step(cfg, *state, td_b.hi, pd))
        for pd in pd_grid
    ]
    for axis, bounds in enumerate(cfg.state_bounds):
        for side, edge in (("lo", bounds.lo), ("hi", bounds.hi)):
            sweeps = by_pd if axis == 2 else by_td
            crossed = any((a[axis] - edge) * (b[axis] - edge) <= 0 for a, b in sweeps)
            assert ((axis, side) in hit) == crossed, (axis, side)


def test_interpolated_control_at_a_node_is_the_stored_one(small_exact_table: Table) -> None:
    cfg = small_exact_table.cfg
    node = (cfg.state_grid[0].values()[3], cfg.state_grid[1].values()[2], 0.0, 0.0)
    interpolated = control_at(small_exact_table, node, 0, "interpolated")
    nearest = control_at(small_exact_table, node, 0, "nearest")
    assert interpolated.feasible and nearest.feasible
    assert interpolated.theta_dot == pytest.approx(nearest.theta_dot, abs=1e-6)
    assert interpolated.cost_to_go == pytest.approx(nearest.cost_to_go, rel=1e-6)


def test_random_starts_against_the_optimiser(small_exact_table: Table) -> None:
    """Seeded random starts: whatever the table's closed loop reaches, the cold reference
    reaches too, and on this coarse 21x21x15x9 table the median signed gap stays under 10 %."""
    cfg = small_exact_table.cfg
    rng = np.random.default_rng(7)
    gaps = []
    for _ in range(6):
        start = tuple(float(rng.uniform(b.lo, b.hi)) for b in cfg.state_bounds)
        start = (start[0] * 0.5, start[1] * 0.5, start[2] * 0.5, start[3])  # mostly reachable
        path = rollout(small_exact_table, start)
        if path.good:
            best = optimum(cfg, start, guesses=16)
            assert path.feasible and best.feasible
            gaps.append(path.cost / best.cost - 1)
    assert len(gaps) >= 4
    assert -0.01 < float(np.median(gaps)) < 0.10


@pytest.mark.parametrize(
    ("mode", "solver"),
    [
        ("exact", ""),
        ("paper", 'lookup = "linear"\nterminal_penalty = 50.0'),
        ("paper", 'lookup = "nearest"\nterminal_penalty = 50.0'),  # tables/paper.toml's lookup
    ],
)
def test_reoptimised_search_finds_the_grid_minimum_at_most_states(mode: str, solver: str) -> None:
    """The control search (``policy.descend``, the whole grid for nearest-node lookups) finds
    what the whole grid's scores say it costs, and at most random states exactly their minimum;
    at every stage it searches (all but an exact table's last, solved in closed form),
    interpolated tail or not."""
    cfg = small_config(
        mode=mode, stages=5, horizon_s=8.0, nx=9, ny=9, npsi=7, nphi=5, ntd=17, npd=15,
        solver=solver,
    )  # fmt: skip
    arrays = StageArrays.allocate(cfg)
    solve(cfg, arrays)
    table = Table(cfg, arrays)
    td_values, pd_values = table.controls
    searched = cfg.stages - 1 if mode == "exact" else cfg.stages
    rng = np.random.default_rng(3)
    found = minimal = 0
    for _ in range(400):
        k = int(rng.integers(0, searched))
        state = (
            rng.uniform(0, 1),
            rng.uniform(0, 1),
            rng.uniform(-1.5, 1.5),
            rng.uniform(-0.5, 0.5),
        )
        _, total = scores(table.view, k, *state)
        td, pd, cost, v = reoptimise(table.view._replace(refine=1), k, *state)
        if not np.isfinite(total).any():
            assert v > 0 and math.isinf(cost)
            continue
        a, b = int(np.flatnonzero(td_values == td)[0]), int(np.flatnonzero(pd_values == pd)[0])
        assert cost == total[a, b]
        found += 1
        minimal += cost == total.min()
    assert found >= 80 and minimal >= 0.95 * found, (found, minimal)


@pytest.mark.parametrize("mode", ["exact", "paper", "room-zoh"])
def test_the_pruned_grid_search_picks_what_the_whole_grids_scores_pick(mode: str) -> None:
    """``scoring.searched`` (the search where no local one finds a feasible control) gives the
    controls ``np.argmin`` picks from ``scores``, at feasible and infeasible states, at every
    stage: its pruning (per axis; in a zoh room, the arcs computed lazily) skips no control
    that could be either."""
    if mode == "room-zoh":
        cfg = room_config(dynamics="zoh", stages=4, horizon_s=6.0, ntd=7, npd=7)
        low, high = (0.0, 0.0), (1.4, 1.0)
    else:
        cfg = small_config(mode=mode, stages=5, horizon_s=8.0, nx=9, ny=9, npsi=7, nphi=5)
        low, high = (-0.1, -0.1), (1.1, 1.1)
    arrays = StageArrays.allocate(cfg)
    solve(cfg, arrays)
    view = Table(cfg, arrays).view
    assert (view.problem.arc_pieces > 1) == (mode == "room-zoh")
    rng = np.random.default_rng(5)
    infeasible = 0
    for _ in range(300):
        k = int(rng.integers(0, cfg.stages))
        state = (*rng.uniform(low, high), rng.uniform(-1.6, 1.6), 0.0)
        v_of, total_of = scores(view, k, *state)
        n_pd = v_of.shape[1]
        best, least = int(np.argmin(total_of)), int(np.argmin(v_of))
        expected = (
            best // n_pd, best % n_pd, total_of.flat[best],
            least // n_pd, least % n_pd, v_of.flat[least],
        )  # fmt: skip
        assert searched(view, k, *state) == expected
        infeasible += v_of.min() > 0
    assert 30 <= infeasible <= 270, infeasible


@pytest.mark.parametrize("kind", ["workspace", "relative"])
def test_the_level_floor_never_exceeds_an_interpolated_v_in_its_cell(kind: str) -> None:
    """``grid.level_floor`` is a lower bound of V wherever it prunes: at random states (some
    outside the grid, on cell edges and nodes; a periodic heading on the relative table), the
    floor never excludes a V above the true one, and it excludes a quarter of it at a tenth
    of the states where V > 0 at least (it prunes, even on grids this coarse)."""
    if kind == "workspace":
        cfg = small_config(stages=4, horizon_s=6.0, nx=9, ny=7, npsi=7, nphi=5)
    else:
        cfg = relative_config(stages=4, nx=9, ny=7, npsi=8, nphi=5)
    arrays = StageArrays.allocate(cfg)
    solve(cfg, arrays)
    table = Table(cfg, arrays)
    g, floor = table.grid, level_floor(arrays.feasibility)
    rng = np.random.default_rng(11)
    positive = excluded = 0
    for i in range(3000):
        k = int(rng.integers(0, cfg.stages))
        x = rng.uniform(g.x0 - 0.2, g.x0 + g.hx * (g.nx - 1) + 0.2)
        y = rng.uniform(g.y0 - 0.2, g.y0 + g.hy * (g.ny - 1) + 0.2)
        if i % 3 == 0:  # on a node or a cell edge
            x, y = g.x0 + g.hx * int(rng.integers(0, g.nx)), g.y0 + g.hy * rng.integers(0, g.ny)
        psi, phi = rng.uniform(-3.0, 3.0), rng.uniform(-0.6, 0.6)
        v, _ = lookup(arrays.feasibility[k], arrays.cost_to_go[k], g, x, y, psi, phi, False)
        ip0, ip1, _ = locate_psi(psi, g, False)
        assert not excluded_by_floor(floor[k], ip0, ip1, x, y, g, np.nextafter(v, np.inf))
        if v > 0:
            positive += 1
            excluded += excluded_by_floor(floor[k], ip0, ip1, x, y, g, 0.25 * v)
    assert positive >= 500 and excluded >= 0.1 * positive, (positive, excluded)


def test_reoptimised_on_a_control_grid_of_one_heading_rate() -> None:
    cfg = small_config(stages=4, ntd=1)  # theta_dot = 0 only: the robot can only swing sideways
    arrays = StageArrays.allocate(cfg)
    solve(cfg, arrays)
    table = Table(cfg, arrays)
    feasible = np.argwhere(arrays.feasibility[: cfg.stages - 1] <= 0)
    assert len(feasible)  # near the goal
    for k, ip, iq, ix, iy in feasible[:20]:
        axes = ((0, ix), (1, iy), (2, ip), (3, iq))
        node = tuple(cfg.state_grid[a].values()[i] for a, i in axes)
        control = control_at(table, node, int(k), "reoptimised")  # type: ignore[arg-type]
        assert control.feasible and control.theta_dot == 0.0
        expected = float(arrays.cost_to_go[k, ip, iq, ix, iy])
        assert control.cost_to_go == pytest.approx(expected, rel=1e-5)


def test_each_keeps_the_order_and_runs_on_every_core() -> None:
    """``solver.plan.cores.each``: the results in the items' order; several items run in the
    caller's thread and the helpers' (on a machine with more than one core), one in the
    caller's; an item's exception is raised in the caller after the others ran; a call from
    within an item does not deadlock."""

    def where(i: int) -> tuple[int, str]:
        time.sleep(0.002)  # long enough for a helper to take items
        return i * i, threading.current_thread().name

    caller = threading.current_thread().name
    many = each(where, list(range(40)))
    assert [r for r, _ in many] == [i * i for i in range(40)]
    names = {name for _, name in many}
    assert caller in names
    if CORES > 1:
        assert any(name.startswith("sphere-dp") for name in names)
    assert each(where, [3]) == [(9, caller)]

    ran: list[int] = []

    def failing(i: int) -> int:
        ran.append(i)
        if i == 5:
            raise ValueError("item 5")
        return i

    with pytest.raises(ValueError, match="item 5"):
        each(failing, list(range(12)))
    assert sorted(ran) == list(range(12))

    nested = each(lambda i: sum(each(lambda j: i * j, list(range(4)))), list(range(8)))
    assert nested == [6 * i for i in range(8)]


def test_each_begins_no_item_past_its_deadline() -> None:
    """``solver.plan.cores.each`` with a deadline: an item not begun by then is not run (None in
    its place); items begun before it finish."""
    ran: list[int] = []

    def slow(i: int) -> int:
        ran.append(i)
        time.sleep(0.05)
        return i

    assert each(slow, list(range(6)), deadline=time.monotonic() - 1.0) == [None] * 6
    assert each(slow, [7], deadline=time.monotonic() - 1.0) == [None] and not ran
    cut = each(slow, list(range(40)), deadline=time.monotonic() + 0.12)
    begun = [r for r in cut if r is not None]
    assert begun == sorted(ran) and 0 < len(begun) < 40
