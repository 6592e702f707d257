"""How a table's figures move with its grids (docs/benchmarks.md, "Grids sized for the polish").

    python benchmarks/grids.py [tables/default.toml] --grid 0.5 --grid 0.75 --grid 1
        [--grid 0.75,0.5] [--seed 0] [--cases 1500]

Each ``--grid S[,C]`` is the config with every state axis's spacing divided by S ((n - 1)*S + 1
nodes, n*S on a periodic heading, rounded so that an axis whose middle is a node keeps it) and
the control grid's by C (default 1): ``--grid 1`` is the
config as it is. Each is built into a temporary folder (``solver.dp.build.build_table``, the
build command's own) and planned on the accuracy benchmark's seeded cases
(``accuracy.measured``) against the reference's cached optima, which do not depend on the grids
(``accuracy.py TABLE --seed N --references-only`` computes them). Prints per grid: the table's
size and build time, the served plans that reach of the starts the reference reaches, the
signed gap's median, p90, p99 and share above 1 %, the verdict's agreement with the reference,
the served path's time per plan (p50 / p90 / p99) with its median's ratio to the first grid's
in the same run and, on a workspace table, the polish of the rule's path alone (p50 / p90).
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from pathlib import Path

import numpy as np
from accuracy import (  # type: ignore[import-not-found]
    _goal_frame,
    _optima_cached,
    _random_case,
    gap_figures,
    measured,
)

from solver.dp.build import build_table
from solver.model.parse import parse_config

STATE_AXES = ("x", "y", "psi", "phi")
CONTROL_AXES = ("theta_dot", "phi_dot")


def scaled(text: str, name: str, states: float, controls: float) -> str:
    """The config ``name``'s TOML ``text`` with its ``[grid]`` counts scaled (module
    docstring)."""
    periodic = parse_config(text, name).state_grid[2].periodic
    head, grid = text.split("[grid]", 1)
    body, rest = (grid.split("\n[", 1) + [""])[:2]

    def count(match: re.Match[str]) -> str:
        name, n = match.group(1), int(match.group(3))
        scale = states if name in STATE_AXES else controls
        if name == "psi" and periodic:
            new = max(4, 2 * round(n * scale / 2) if n % 2 == 0 else 2 * round(n * scale / 2) + 1)
        elif (n - 1) % 2 == 0:  # the middle a node still (phi = 0, phi_dot = 0)
            new = max(3, 2 * round((n - 1) * scale / 2) + 1)
        else:
            new = max(2, round((n - 1) * scale) + 1)
        return f"{name} = [{match.group(2)}, {new}]"

    body = re.sub(r"^(\w+) = \[(.*), (\d+)\]$", count, body, flags=re.M)
    return head + "[grid]" + body + ("\n[" + rest if rest else "")


def _polish_alone(polish_ms: list[float]) -> str:
    """The polish of the rule's path alone, p50 / p90 (a workspace table's)."""
    if not polish_ms:
        return ""
    p50, p90 = np.percentile(polish_ms, [50, 90])
    return f"; the polish of the rule's path alone p50 / p90 {p50:.1f} / {p90:.1f} ms"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("config", nargs="?", default="tables/default.toml")
    parser.add_argument("--grid", action="append", default=[], help="S or S,C (module docstring)")
    parser.add_argument("--cases", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    source = Path(args.config)
    text = source.read_text()
    grids = [tuple(float(v) for v in g.split(",")) + (1.0,) for g in args.grid or ["1"]]
    base_cfg = parse_config(text, source.stem)
    rng = np.random.default_rng(args.seed)
    cases = [_random_case(base_cfg, rng) for _ in range(args.cases)]
    refs = _optima_cached(base_cfg, [_goal_frame(s, g) for s, g in cases], args.seed)
    if refs is None:
        raise SystemExit(
            f"the reference's optima for {args.cases} cases of seed {args.seed} are not cached: "
            f"python benchmarks/accuracy.py <{source.stem} table> --cases {args.cases} "
            f"--seed {args.seed} --references-only"
        )
    print(f"{source}: {args.cases} cases (seed {args.seed}), the reference's optima cached")
    first_p50 = None
    with tempfile.TemporaryDirectory(prefix="grids-") as folder:
        for states, controls, *_ in grids:
            cfg = parse_config(scaled(text, source.stem, states, controls), source.stem)
            file = Path(folder) / f"{source.stem}.h5"
            began = time.perf_counter()
            table = build_table(cfg, file)
            built = time.perf_counter() - began
            rows, _, served_ms, polish_ms = measured(table, cases, refs)
            figures = gap_figures(rows, "served")
            gaps = figures["gaps"]
            p50, p90, p99 = np.percentile(served_ms, [50, 90, 99])
            first_p50 = first_p50 or p50
            g50, g90, g99 = np.percentile(gaps, [50, 90, 99]) if gaps.size else (np.nan,) * 3
            print(
                f"grid {states:g},{controls:g}: states {cfg.state_shape}, controls "
                f"{cfg.control_shape}, {file.stat().st_size / 1e6:.0f} MB, built in {built:.0f} s; "
                f"reached {figures['reached']}/{figures['of']}, gap median {g50:+.3%}, p90 "
                f"{g90:+.2%}, p99 {g99:+.2%}, above 1 % {np.mean(gaps > 0.01):.1%}; verdict "
                f"{figures['verdict']:.1%}; served p50 / p90 / p99 {p50:.1f} / {p90:.1f} / "
                f"{p99:.1f} ms (median x{p50 / first_p50:.2f})" + _polish_alone(polish_ms),
                flush=True,
            )
            del table
            file.unlink()


if __name__ == "__main__":
    main()
