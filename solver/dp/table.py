"""Table files (docs/tables.md): one HDF5 file per table, memory-mapped by its readers.

Datasets, native-endian, contiguous, uncompressed, allocated early, of shape ``(N, npsi, nphi,
nx, ny)`` (stage, then the x-y plane innermost) unless said:

- ``cost_to_go`` (float32) J_k at each node (inf where the goal cannot be reached in time);
- ``feasibility`` (float32) V_k, the level-set value (<= 0: the goal is reachable from the node);
- ``control`` (uint16) the optimal control (the least-violating one where V_k > 0) at stages
  0..N-2 as its index ``i*n_phi_dot + j`` in the control grid (``NO_CONTROL``: none, served as
  (0, 0)); at stage N-1 ``NO_CONTROL``;
- ``last_control`` (float32, ``(2, npsi, nphi, nx, ny)``) stage N-1's control (theta_dot,
  phi_dot): exact mode's is off the grid.

A stored control is read as float32 (``stored_controls``): the grid's values rounded to it.

Root attributes hold the provenance: ``schema_version``, ``solver_version``, ``build_digest``
(``build_digest()``: of the code that computes a table's contents), ``config_toml`` (the full
config text), ``built_at`` (UTC), ``build_seconds`` (the backup's wall time), ``evaluations``;
each dataset carries the ``sha256`` of its bytes.

Files are written atomically: built in a temporary file in the same directory, fsynced, then
renamed over the final name. Readers open with h5py only to validate and find each dataset's
offset, close it, and ``numpy.memmap`` the bytes read-only: no HDF5 handle outlives the open.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Literal, NamedTuple

import h5py
import numpy as np

from solver import __version__
from solver.model.config import (
    CONTROL_AXES,
    CONTROL_BOUND_KEYS,
    STATE_AXES,
    STATE_BOUND_KEYS,
    Config,
)
from solver.model.dynamics import Problem, problem_of
from solver.model.errors import ConfigError
from solver.model.grid import Grid, control_values, grid_of, level_floor
from solver.model.parse import MAX_CONTROLS, parse_config

SCHEMA_VERSION = 2
DATASETS = ("cost_to_go", "feasibility", "control", "last_control")
_HASH_BLOCK = 1 << 24
_READ_BLOCK = 1 << 20  # verification reads the file in blocks of this size
TABLE_DTYPE = np.float32  # the values, and the controls as read
CONTROL_DTYPE = np.uint16
NO_CONTROL = np.iinfo(CONTROL_DTYPE).max
assert MAX_CONTROLS <= NO_CONTROL  # every index (below MAX_CONTROLS) is below NO_CONTROL


@dataclass(frozen=True)
class StageArrays:
    """A table's datasets (module docstring: ``dataset_layout``)."""

    cost_to_go: np.ndarray
    feasibility: np.ndarray
    control: np.ndarray
    last_control: np.ndarray

    @staticmethod
    def allocate(cfg: Config) -> StageArrays:
        return StageArrays(
            *(np.empty(shape, dtype) for dtype, shape in dataset_layout(cfg).values())
        )


def table_shape(cfg: Config) -> tuple[int, int, int, int, int]:
    nx, ny, npsi, nphi = cfg.state_shape
    return cfg.stages, npsi, nphi, nx, ny


def dataset_layout(cfg: Config) -> dict[str, tuple[np.dtype[Any], tuple[int, ...]]]:
    """Each dataset's dtype and shape (module docstring), in ``DATASETS``' order."""
    shape = table_shape(cfg)
    values, controls = np.dtype(TABLE_DTYPE), np.dtype(CONTROL_DTYPE)
    return {
        "cost_to_go": (values, shape),
        "feasibility": (values, shape),
        "control": (controls, shape),
        "last_control": (values, (2, *shape[1:])),
    }


def table_bytes(cfg: Config) -> int:
    """The size of a table's datasets together, in bytes (its file's, less ~10 kB)."""
    return sum(dtype.itemsize * math.prod(shape) for dtype, shape in dataset_layout(cfg).values())


def stored_values(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The control grid's values as a table stores them (float32), theta_dot and phi_dot."""
    td, pd = control_values(cfg)
    return td.astype(TABLE_DTYPE), pd.astype(TABLE_DTYPE)


def store_controls(
    arrays: StageArrays, cfg: Config, k: int, theta_dot: np.ndarray, phi_dot: np.ndarray
) -> None:
    """Write stage ``k``'s controls (float32, as a backup computes them: grid values, or (0, 0)
    where a node has none; exact mode's last stage off the grid) into ``arrays``."""
    if k == cfg.stages - 1:
        arrays.control[k] = NO_CONTROL
        arrays.last_control[0], arrays.last_control[1] = theta_dot, phi_dot
        return
    td, pd = stored_values(cfg)
    i, j = _nearest_index(theta_dot, td), _nearest_index(phi_dot, pd)
    index = (i * pd.size + j).astype(CONTROL_DTYPE)
    on_grid = (td[i] == theta_dot) & (pd[j] == phi_dot)
    none = ~on_grid & (theta_dot == 0.0) & (phi_dot == 0.0)
    if not np.all(on_grid | none):
        raise ValueError(f"stage {k}: a control off the grid cannot be stored as an index")
    index[none] = NO_CONTROL
    arrays.control[k] = index


def _nearest_index(values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """The index of the evenly spaced ``grid``'s value nearest to each of ``values``."""
    if grid.size == 1:
        return np.zeros(values.shape, np.int64)
    step = (float(grid[-1]) - float(grid[0])) / (grid.size - 1)
    index = np.rint((values.astype(np.float64) - float(grid[0])) / step)
    return index.clip(0, grid.size - 1).astype(np.int64)


def stored_controls(arrays: StageArrays, cfg: Config, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Stage ``k``'s controls (theta_dot, phi_dot), float32 arrays (npsi, nphi, nx, ny): the
    whole-stage reader (``solver.plan.policy.stored_control`` reads one node's)."""
    if k == cfg.stages - 1:
        return arrays.last_control[0], arrays.last_control[1]
    td, pd = stored_values(cfg)
    u = arrays.control[k].astype(np.int64)
    none = u == NO_CONTROL
    u[none] = 0
    theta_dot, phi_dot = td[u // pd.size], pd[u % pd.size]
    theta_dot[none] = phi_dot[none] = 0.0
    return theta_dot, phi_dot


def stage_evaluations(cfg: Config) -> list[int]:
    """The state-control evaluations a build performs per stage, in the order it solves them
    (N-1 first): one per state and control, except exact mode's last stage, solved in closed
    form once per state (``solver.dp.backup``)."""
    states, controls = math.prod(cfg.state_shape), math.prod(cfg.control_shape)
    last = states if cfg.mode == "exact" else states * controls
    return [last] + [states * controls] * (cfg.stages - 1)


def evaluations(cfg: Config) -> int:
    """State-control evaluations of a build (``stage_evaluations``, summed)."""
    return sum(stage_evaluations(cfg))


class TableError(Exception):
    """A table file that cannot be served; the message names the file and the problem, and
    then the underlying library's own message where there is one (``detail``: for logs and
    the command line, not for HTTP answers, which show ``brief``)."""

    def __init__(self, brief: str, detail: str = "") -> None:
        super().__init__(f"{brief} ({detail})" if detail else brief)
        self.brief = brief
        self.detail = detail


class TableView(NamedTuple):
    """A table as the compiled search reads it (``Table.view``: ``solver.plan.scoring``,
    ``solver.plan.policy``)."""

    stages: int
    exact: bool  # the config's mode is ``exact``
    nearest: bool  # nearest-node lookups, else multilinear
    feasibility: np.ndarray  # V, (N, npsi, nphi, nx, ny)
    floor: np.ndarray  # V's lower bound per x-y cell (``solver.model.grid.level_floor``)
    cost_to_go: np.ndarray
    control: np.ndarray  # the stored controls (module docstring)
    last_control: np.ndarray
    td_stored: np.ndarray  # the control grid as stored (float32)
    pd_stored: np.ndarray
    td_values: np.ndarray  # the control grid
    pd_values: np.ndarray
    refine: int  # the config's ``rollout_refine``
    grid: Grid
    problem: Problem


@dataclass(frozen=True)
class Table:
    """A solved table: its config, its per-stage arrays and the file's provenance."""

    cfg: Config
    arrays: StageArrays
    attrs: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @cached_property
    def grid(self) -> Grid:
        return grid_of(self.cfg)

    @cached_property
    def problem(self) -> Problem:
        return problem_of(self.cfg)

    @cached_property
    def controls(self) -> tuple[np.ndarray, np.ndarray]:
        """The control grid's values (theta_dot, phi_dot)."""
        return control_values(self.cfg)

    @cached_property
    def view(self) -> TableView:
        """The table as the compiled search reads it."""
        cfg, arrays = self.cfg, self.arrays
        td_stored, pd_stored = stored_values(cfg)
        return TableView(
            stages=cfg.stages,
            exact=cfg.mode == "exact",
            nearest=cfg.lookup == "nearest",
            feasibility=arrays.feasibility,
            floor=_floor_of(self),
            cost_to_go=arrays.cost_to_go,
            control=arrays.control,
            last_control=arrays.last_control,
            td_stored=td_stored,
            pd_stored=pd_stored,
            td_values=self.controls[0],
            pd_values=self.controls[1],
            refine=cfg.rollout_refine,
            grid=self.grid,
            problem=self.problem,
        )

    def metadata(self) -> dict[str, Any]:
        """The table's description (``info --json`` and ``GET /v1/tables/{name}``:
        docs/http-api.md)."""
        cfg = self.cfg
        return {
            "name": cfg.name,
            "kind": cfg.kind,
            "mode": cfg.mode,
            "dynamics": cfg.dynamics,
            "model": {
                "radius_m": cfg.radius_m,
                "gear_shaft": cfg.gear_shaft,
                "gear_pendulum": cfg.gear_pendulum,
                "phi_dot_weight": cfg.phi_dot_weight,
            },
            "T": cfg.horizon_s,
            "N": cfg.stages,
            "dt_s": cfg.dt_s,
            "goal": {"x": cfg.goal[0], "y": cfg.goal[1]},
            "goal_tolerance_m": cfg.goal_tolerance_m,
            "state_bounds": {
                n: [b.lo, b.hi] for n, b in zip(STATE_BOUND_KEYS, cfg.state_bounds, strict=True)
            },
            "control_bounds": {
                n: [b.lo, b.hi] for n, b in zip(CONTROL_BOUND_KEYS, cfg.control_bounds, strict=True)
            },
            "state_grid": {
                n: {"lo": a.lo, "hi": a.hi, "n": a.n, "periodic": a.periodic}
                for n, a in zip(STATE_AXES, cfg.state_grid, strict=True)
            },
            "control_grid": {
                n: {"lo": a.lo, "hi": a.hi, "n": a.n}
                for n, a in zip(CONTROL_AXES, cfg.control_grid, strict=True)
            },
            "state_shape": list(cfg.state_shape),
            "control_shape": list(cfg.control_shape),
            "lookup": cfg.lookup,
            "terminal_penalty": cfg.terminal_penalty if cfg.mode == "paper" else None,
            "rollout_refine": cfg.rollout_refine,
            "range_m": cfg.range_m,
            "room": _room_metadata(cfg),
            "rotations": cfg.rotations,
            "rollout_candidates": cfg.rollout_candidates,
            "schema_version": self.attrs.get("schema_version", SCHEMA_VERSION),
            "solver_version": self.attrs.get("solver_version", __version__),
            "build_digest": self.attrs.get("build_digest"),
            "built_at": self.attrs.get("built_at"),
            "build_seconds": self.attrs.get("build_seconds"),
            "evaluations": self.attrs.get("evaluations", evaluations(cfg)),
            "size_bytes": self.path.stat().st_size if self.path else None,
            "checksums": self.attrs.get("checksums", {}),
        }


def _room_metadata(cfg: Config) -> dict[str, Any] | None:
    """A room's walls, clearance and obstacles (physical outlines), or None."""
    room = cfg.room
    if room is None:
        return None
    obstacles = []
    for o in room.obstacles:
        a, b, c, d = o.numbers
        shape = (
            {"centre_m": [a, b], "radius_m": c}
            if o.shape == "disc"
            else {"x_m": [a, c], "y_m": [b, d]}
        )
        obstacles.append({"name": o.name, "shape": o.shape, **shape})
    return {
        "x_m": [room.walls[0].lo, room.walls[0].hi],
        "y_m": [room.walls[1].lo, room.walls[1].hi],
        "clearance_m": room.clearance_m,
        "obstacles": obstacles,
    }


# ----------------------------------------------------------------------------- writing
# (``solver.dp.build`` solves into these; the reader below never needs the solver)


# The modules whose code decides what a table holds: a file built by other code is stale.
BUILD_SOURCES = (
    "dp/analytic.py", "dp/arcs.py", "dp/backup.py", "dp/build.py", "dp/cell.py",
    "dp/interpolated.py", "dp/table.py",
    "model/config.py", "model/dynamics.py", "model/grid.py", "model/parse.py", "model/room.py",
)  # fmt: skip


def build_digest() -> str:
    """The first 16 hex digits of the SHA-256 of ``BUILD_SOURCES`` (files of ``solver``)."""
    digest = hashlib.sha256()
    for name in BUILD_SOURCES:
        digest.update((Path(__file__).parents[1] / name).read_bytes())
    return digest.hexdigest()[:16]


def create_datasets(tmp: Path, cfg: Config) -> dict[str, int]:
    """Create the file with its datasets allocated (uninitialised); return their offsets."""
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
    dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
    with h5py.File(tmp, "w", libver="latest") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["solver_version"] = __version__
        f.attrs["build_digest"] = build_digest()
        f.attrs["config_toml"] = cfg.source_toml
        f.attrs["name"] = cfg.name
        f.attrs["evaluations"] = evaluations(cfg)
        datasets = {
            name: f.create_dataset(name, shape=shape, dtype=dtype, dcpl=dcpl)
            for name, (dtype, shape) in dataset_layout(cfg).items()
        }
        return {name: int(ds.id.get_offset()) for name, ds in datasets.items()}


def fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def arrays_of(arrays: StageArrays) -> dict[str, np.ndarray]:
    return {name: getattr(arrays, name) for name in DATASETS}


def sha256_of(array: np.ndarray) -> str:
    flat = array.reshape(-1).view(np.uint8)
    digest = hashlib.sha256()
    for start in range(0, flat.size, _HASH_BLOCK):
        digest.update(flat[start : start + _HASH_BLOCK].data)
    return digest.hexdigest()


# ----------------------------------------------------------------------------- reading


def open_table(path: str | Path, verify: bool = False, name: str | None = None) -> Table:
    """Validate a table file and memory-map its datasets read-only; the table is named
    ``name``, by default the file's stem.

    Checks the schema version, the config, every dataset's presence, dtype, shape, layout and
    extent within the file; ``verify=True`` also recomputes every checksum. Raises
    ``TableError`` naming the file and the problem.
    """
    path = Path(path)
    try:
        cfg, attrs, offsets = _inspect(path, name or path.stem)
        arrays = map_datasets(path, "r", cfg, offsets)
        info = path.stat()
        attrs = {**attrs, "offsets": offsets, "file_id": (info.st_dev, info.st_ino)}
    except TableError:
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise TableError(f"{path}: cannot be read", str(exc)) from exc
    table = Table(cfg, arrays, attrs, path)
    if verify:
        verify_checksums(table)
    return table


def _floor_of(table: Table) -> np.ndarray:
    """``solver.model.grid.level_floor`` of the table's V. From a table file, V is read stage by
    stage with plain reads, not through the mapping (as ``verify_checksums`` reads it), so that
    the floor does not make V's pages resident in the process; through the mapping where the
    table has no file or its file was replaced since it was opened."""
    v = table.arrays.feasibility
    if table.path is None or "offsets" not in table.attrs:
        return level_floor(v)
    stage = np.empty((1, *v.shape[1:]), dtype=TABLE_DTYPE)
    floors = []
    try:
        with open(table.path, "rb", buffering=0) as f:
            info = os.fstat(f.fileno())
            if (info.st_dev, info.st_ino) != table.attrs["file_id"]:
                return level_floor(v)
            for k in range(v.shape[0]):
                f.seek(table.attrs["offsets"]["feasibility"] + k * stage.nbytes)
                if f.readinto(stage.data) != stage.nbytes:
                    return level_floor(v)
                floors.append(level_floor(stage))
    except OSError:
        return level_floor(v)
    return np.concatenate(floors)


def verify_checksums(table: Table) -> None:
    """Recompute every dataset's sha256 from the file the table maps; ``TableError`` names the
    first that does not match what the writer recorded, or a file replaced since it was mapped.

    The bytes are read with plain reads, not through the mapping, so that checking a table does
    not make its pages resident in the process (they stay in the page cache only)."""
    layout = dataset_layout(table.cfg)
    buffer = memoryview(bytearray(_READ_BLOCK))
    assert table.path is not None
    with open(table.path, "rb", buffering=0) as f:
        info = os.fstat(f.fileno())
        if (info.st_dev, info.st_ino) != table.attrs["file_id"]:
            raise TableError(f"{table.path}: replaced since it was opened")
        for name in DATASETS:
            f.seek(table.attrs["offsets"][name])
            digest = hashlib.sha256()
            dtype, shape = layout[name]
            left = dtype.itemsize * math.prod(shape)
            while left:
                got = f.readinto(buffer[: min(left, _READ_BLOCK)])
                if not got:
                    raise TableError(f"{table.path}: dataset {name!r} is cut short")
                digest.update(buffer[:got])
                left -= got
            if digest.hexdigest() != table.attrs.get("checksums", {}).get(name):
                raise TableError(
                    f"{table.path}: dataset {name!r} does not match its sha256 checksum"
                )


def _inspect(path: Path, name: str) -> tuple[Config, dict[str, Any], dict[str, int]]:
    def fail(problem: str, detail: str = "") -> TableError:
        return TableError(f"{path}: {problem}", detail)

    if not path.exists():
        raise fail("no such file")
    if not path.is_file():
        raise fail("not a regular file")
    try:
        f = h5py.File(path, "r", locking=False)
    except OSError as exc:
        raise fail("not a readable HDF5 file", str(exc)) from exc
    with f:
        version = f.attrs.get("schema_version")
        if version is None:
            raise fail("no schema_version attribute: not a sphere-dp table")
        if int(version) != SCHEMA_VERSION:
            raise fail(
                f"schema version {int(version)} is not supported (expected {SCHEMA_VERSION})"
            )
        try:
            cfg = parse_config(_text(f.attrs.get("config_toml", "")), name=name)
        except ConfigError as exc:
            raise fail(f"embedded config is invalid: {exc}") from exc
        layout = dataset_layout(cfg)
        size = path.stat().st_size
        offsets: dict[str, int] = {}
        checksums: dict[str, str] = {}
        for name in DATASETS:
            if name not in f:
                raise fail(f"dataset {name!r} is missing")
            ds = f[name]
            dtype, shape = layout[name]
            if ds.shape != shape:
                raise fail(f"dataset {name!r} has shape {ds.shape}, expected {shape}")
            if ds.dtype != dtype:
                raise fail(f"dataset {name!r} has dtype {ds.dtype}, expected native {dtype}")
            if ds.chunks is not None or ds.compression is not None:
                raise fail(f"dataset {name!r} is chunked or compressed: it cannot be memory-mapped")
            offset = ds.id.get_offset()
            if offset is None:
                raise fail(f"dataset {name!r} has no storage allocated")
            if offset + ds.nbytes > size:
                raise fail(f"dataset {name!r} extends past the end of the file (truncated?)")
            offsets[name] = int(offset)
            checksums[name] = _text(ds.attrs.get("sha256", ""))
        attrs = {
            "schema_version": int(version),
            "solver_version": _text(f.attrs.get("solver_version", "")),
            "build_digest": _text(f.attrs.get("build_digest", "")),
            "built_at": _text(f.attrs.get("built_at", "")) or None,
            "build_seconds": _float_or_none(f.attrs.get("build_seconds")),
            "evaluations": int(f.attrs.get("evaluations", evaluations(cfg))),
            "checksums": checksums,
        }
    return cfg, attrs, offsets


def map_datasets(
    path: Path, mode: Literal["r", "r+"], cfg: Config, offsets: dict[str, int]
) -> StageArrays:
    maps = {
        name: np.memmap(path, dtype=dtype, mode=mode, offset=offsets[name], shape=shape)
        for name, (dtype, shape) in dataset_layout(cfg).items()
    }
    if mode == "r":  # plain ndarray views of the mapping: memmap's own indexing is slow
        return StageArrays(**{name: m.view(np.ndarray) for name, m in maps.items()})
    return StageArrays(**maps)


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _float_or_none(value: Any) -> float | None:
    if value is None:
        return None
    number = float(value)
    return number if math.isfinite(number) else None
