"""``python -m solver``: build, inspect, verify and roll out tables (docs/http-api.md).

Exit status: 0 success, 1 failure (a table that is not sound, a build that failed),
2 bad usage or a bad config.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from solver.dp.build import build_table, is_current
from solver.dp.cluster import (
    DEFAULT_TIMEOUT_S,
    SCHEDULER_ENV,
    TIMEOUT_ENV,
    ClusterError,
    build_on_cluster,
    timeout_from_env,
)
from solver.dp.progress import StageProgress
from solver.dp.table import Table, TableError, open_table, stage_evaluations
from solver.model.config import Config
from solver.model.errors import ConfigError, InputError
from solver.model.parse import load_config
from solver.plan.relative import plan
from solver.plan.rollout import MODES as PATH_MODES
from solver.warmup import warming_up

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (TableError, ClusterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except ValueError as exc:  # bad start, goal or mode for a path
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m solver", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(required=True, metavar="COMMAND")

    build = sub.add_parser("build", help="solve configs into HDF5 tables")
    build.add_argument(
        "configs",
        nargs="*",
        type=Path,
        metavar="CONFIG",
        help="TOML configs (default: every tables/*.toml)",
    )
    build.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="directory for NAME.h5 (default: beside each config)",
    )
    build.add_argument(
        "--if-missing",
        action="store_true",
        help="skip a table whose file is sound and was built from the same config text by "
        "the same code (its build_digest)",
    )
    build.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=os.environ.get(SCHEDULER_ENV) or None,
        help="build on the dask.distributed cluster whose scheduler is at ADDRESS, e.g. "
        f"tcp://10.0.0.5:8786 (default: ${SCHEDULER_ENV}; none: build here); waits at most "
        f"${TIMEOUT_ENV} seconds (default {DEFAULT_TIMEOUT_S:g}) for any task",
    )
    build.add_argument(
        "--progress-json",
        type=Path,
        metavar="FILE",
        help="also write each build's progress to FILE as JSON (stage, stages, "
        "evaluations_per_s, eta_s, elapsed_s), replaced whole at every stage",
    )
    build.add_argument(
        "--no-warm-up",
        action="store_true",
        help="do not compile the service's code beside the builds (the caller does: "
        "python -m app --build-missing)",
    )
    build.set_defaults(run=_build)

    info = sub.add_parser("info", help="print a table's metadata")
    info.add_argument("file", type=Path)
    info.add_argument("--json", action="store_true", help="the metadata as JSON (docs/http-api.md)")
    info.set_defaults(run=_info)

    verify = sub.add_parser("verify", help="check a table file, checksums included")
    verify.add_argument("file", type=Path)
    verify.set_defaults(run=_verify)

    path = sub.add_parser("path", help="roll out the path from a start")
    path.add_argument("file", type=Path)
    path.add_argument(
        "--start", nargs=4, type=float, required=True, metavar=("X", "Y", "PSI", "PHI")
    )
    path.add_argument("--mode", choices=PATH_MODES, default="closed_loop")
    path.add_argument(
        "--goal",
        nargs=2,
        type=float,
        metavar=("GX", "GY"),
        help="the goal (only for relative tables; a workspace table's is fixed)",
    )
    path.add_argument("--json", action="store_true", help="print the Path as JSON")
    path.set_defaults(run=_path)

    figure = sub.add_parser(
        "figure",
        help="render the paper's Fig. 1-3 from the paper table, or, from a relative table, "
        "paths to one goal from starts around it, or, from a room, paths to its goal from "
        "starts spread over it",
    )
    figure.add_argument("file", type=Path, nargs="?", default=Path("tables/paper.h5"))
    figure.add_argument(
        "--out",
        type=Path,
        help="PNG (default: docs/paper_fig3.png, docs/relative_paths.png for a relative table, "
        "docs/room_paths.png for a room)",
    )
    figure.set_defaults(run=_figure)
    return parser


def _build(args: argparse.Namespace) -> int:
    signal.signal(signal.SIGTERM, _terminated)  # a stopped build removes its temporary file
    configs = args.configs or sorted(Path("tables").glob("*.toml"))
    if not configs:
        raise ConfigError("no configs given and no tables/*.toml found")
    loaded = [load_config(c) for c in configs]  # validate all before building any
    jobs = []
    for path, cfg in zip(configs, loaded, strict=True):
        out = (args.out or path.parent) / f"{cfg.name}.h5"
        if args.if_missing and is_current(out, cfg.source_toml):
            print(f"{cfg.name}: {out} is current, not rebuilt")
            continue
        jobs.append((cfg, out))
    warming = [] if args.no_warm_up or not jobs else warming_up([cfg for cfg, _ in jobs])
    try:
        if args.scheduler:
            status = _build_on_cluster(jobs, args.scheduler, args.progress_json)
        else:
            for cfg, out in jobs:
                started = time.perf_counter()
                progress = StageProgress(
                    cfg.name, stage_evaluations(cfg), json_file=args.progress_json
                )
                table = build_table(cfg, out, progress)
                _report(table, out, time.perf_counter() - started)
            status = EXIT_OK
    except BaseException:
        for process in warming:
            process.terminate()
        raise
    if any(process.is_alive() for process in warming):
        print("waiting for the service's compiled code ...", flush=True)
    for process in warming:
        process.join()
    return status


def _terminated(signum: int, _frame: object) -> None:
    """SIGTERM raised as ``SystemExit`` (status 128 + 15): ``build_table`` then removes its
    temporary file, and the warm-up beside is stopped."""
    raise SystemExit(128 + signum)


def _build_on_cluster(
    jobs: list[tuple[Config, Path]], address: str, progress_json: Path | None
) -> int:
    started = time.perf_counter()
    tables = build_on_cluster(
        jobs,
        address,
        timeout_from_env(),
        lambda cfg: StageProgress(
            cfg.name, stage_evaluations(cfg), redraw=False, json_file=progress_json
        ),
    )
    wall = time.perf_counter() - started
    for table, (_, out) in zip(tables, jobs, strict=True):
        _report(table, out, wall, f" on the cluster at {address}")
    return EXIT_OK


def _report(table: Table, out: Path, wall: float, where: str = "") -> None:
    cfg, meta = table.cfg, table.metadata()
    states, controls = math.prod(cfg.state_shape), math.prod(cfg.control_shape)
    print(
        f"{cfg.name}: {states:,} states x {controls:,} controls x {cfg.stages} stages "
        f"in {meta['build_seconds']:.2f} s{where} "
        f"({meta['evaluations'] / meta['build_seconds']:.3g} evaluations/s; "
        f"{wall:.2f} s with I/O), {meta['size_bytes'] / 1e6:.1f} MB -> {out}"
    )


def _info(args: argparse.Namespace) -> int:
    meta = open_table(args.file).metadata()
    if args.json:
        print(json.dumps(meta, indent=2))
        return EXIT_OK
    for key, value in meta.items():
        print(f"{key:18} {value}")
    return EXIT_OK


def _verify(args: argparse.Namespace) -> int:
    open_table(args.file, verify=True)
    print(f"{args.file}: ok")
    return EXIT_OK


def _path(args: argparse.Namespace) -> int:
    table = open_table(args.file)
    goal = None if args.goal is None else tuple(args.goal)
    try:
        path = plan(table, tuple(args.start), goal, args.mode)
    except InputError as exc:
        flag = "--goal" if exc.field == "goal" else "--start"
        raise ValueError(f"{flag}: {exc}") from None
    if args.json:
        print(json.dumps(_finite(path.to_dict(table.cfg.name))))
        return EXIT_OK
    print(
        f"{path.mode} from {path.start}: end ({path.x[-1]:.4f}, {path.y[-1]:.4f}), "
        f"terminal error {path.terminal_error * 1e3:.3f} mm, cost {path.cost:.4f}, "
        f"energy {path.energy:.2f}, reached {path.reached}, feasible {path.feasible}"
    )
    return EXIT_OK


def _figure(args: argparse.Namespace) -> int:
    from solver.figure import render_paper_figure, render_relative_figure, render_room_figure

    table = open_table(args.file)
    if table.cfg.relative:
        lines = render_relative_figure(table, args.out or Path("docs/relative_paths.png"))
    elif table.cfg.room is not None:
        lines = render_room_figure(table, args.out or Path("docs/room_paths.png"))
    else:
        lines = render_paper_figure(table, args.out or Path("docs/paper_fig3.png"))
    for line in lines:
        print(line)
    return EXIT_OK


def _finite(value: Any) -> Any:
    """JSON has no inf/nan: they become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value
