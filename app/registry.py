"""The tables served: every valid ``*.h5`` in the tables directory, memory-mapped at start.

Each file is validated by ``solver.table.open_table`` (schema version, embedded config,
dataset presence, dtype, shape, contiguous layout, extent within the file) and mapped
read-only with numpy after its h5py handle is closed. A file that fails is skipped with a log
line naming it and the reason; checksums are left to ``python -m solver verify`` so that start
does not read every byte.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

from solver.backup import StageArrays
from solver.config import Axis
from solver.policy import METHODS, control_at
from solver.rollout import rollout
from solver.table import Table, TableError, open_table

log = logging.getLogger("app.registry")


@dataclass
class Registry:
    directory: Path
    tables: dict[str, Table] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)

    @classmethod
    def load(cls, directory: Path) -> Registry:
        registry = cls(directory)
        if not directory.is_dir():
            log.error("tables directory %s does not exist: serving no tables", directory)
            return registry
        for path in sorted(directory.glob("*.h5")):
            try:
                table = open_table(path)
                _warm_up(table)
            except TableError as exc:
                registry.skipped[path.name] = str(exc)
                log.error("skipping table %s: %s", path, exc)
                continue
            registry.tables[table.cfg.name] = table
            log.info(
                "serving table %r from %s (built %s)",
                table.cfg.name,
                path,
                table.attrs.get("built_at"),
            )
        if not registry.tables:
            log.error("no valid table in %s", directory)
        return registry

    @property
    def ready(self) -> bool:
        return bool(self.tables)


def _warm_up(table: Table) -> None:
    """A control by each method and a path on a 2x2x2x2 stand-in with the table's config and
    array types (read-only float32), so numba's compiled code is loaded (or compiled) before
    the first request, without touching the table's own pages."""
    x, y, psi, phi = (Axis(a.lo, a.hi, 2) for a in table.cfg.state_grid)
    cfg = replace(table.cfg, state_grid=(x, y, psi, phi))
    arrays = StageArrays.allocate(cfg)
    arrays.feasibility.fill(-1.0)
    for array in (arrays.cost_to_go, arrays.theta_dot, arrays.phi_dot):
        array.fill(0.0)
    for array in (arrays.cost_to_go, arrays.feasibility, arrays.theta_dot, arrays.phi_dot):
        array.flags.writeable = False
    stand_in = Table(cfg, arrays)
    state = tuple((b.lo + b.hi) / 2 for b in cfg.state_bounds)
    for method in METHODS:
        control_at(stand_in, state, 0, method)  # type: ignore[arg-type]
    rollout(stand_in, state)  # type: ignore[arg-type]
