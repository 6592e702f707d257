"""The tables served: every valid ``*.h5`` in the tables directory, memory-mapped.

Each file is validated by ``solver.table.open_table`` (schema version, embedded config,
dataset presence, dtype, shape, contiguous layout, extent within the file) and mapped
read-only with numpy after its h5py handle is closed. A file that fails is skipped with a log
line naming it and the reason. Checksums are checked after start, in the background
(``verify_pending``), so that start does not wait to read every byte: a table whose bytes do not
match is then withdrawn with a log line.

Hot reload: ``refresh`` rescans the directory and opens every file whose inode, size or mtime
changed (a table replaced by atomic rename, as ``solver build`` writes them), checksums
included. A sound replacement is swapped in by replacing the dict of tables, so a request that
already holds the old ``Table`` finishes on the old mapping; a broken one is refused with a log
line and the old build stays served. The service calls it every ``SPHERE_DP_RELOAD_INTERVAL_S``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from solver.config import Axis
from solver.policy import TABLE_METHODS, control_at
from solver.rollout import rollout
from solver.table import StageArrays, Table, TableError, open_table, verify_checksums

log = logging.getLogger("app.registry")


@dataclass
class Registry:
    directory: Path
    tables: dict[str, Table] = field(default_factory=dict)
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    _stamps: dict[str, tuple[int, int, int]] = field(default_factory=dict)
    _unverified: list[str] = field(default_factory=list)

    @classmethod
    def load(cls, directory: Path) -> Registry:
        registry = cls(directory)
        if not directory.is_dir():
            log.error("tables directory %s does not exist: serving no tables", directory)
            return registry
        registry.refresh(verify=False)
        registry._unverified = list(registry.tables)
        if not registry.tables:
            log.error("no valid table in %s", directory)
        return registry

    def refresh(self, verify: bool = True) -> bool:
        """Open the files that are new or changed since the last call; True if any was."""
        changed = False
        for path in sorted(self.directory.glob("*.h5")):
            try:
                info = path.stat()
            except OSError as exc:  # a dangling link, say: nothing to open
                if path.name not in self.skipped:
                    self.skipped[path.name] = f"{path}: cannot be read ({exc.strerror})"
                    log.error("skipping table %s: cannot be read (%s)", path, exc.strerror)
                continue
            stamp = (info.st_ino, info.st_size, info.st_mtime_ns)
            if self._stamps.get(path.name) == stamp:
                continue
            self._stamps[path.name] = stamp
            changed = True
            self._open(path, verify)
        return changed

    @staticmethod
    def _replaced(table: Table) -> bool:
        try:
            info = table.path.stat()  # type: ignore[union-attr]
        except OSError:
            return False
        return (info.st_dev, info.st_ino) != table.attrs["file_id"]

    def verify_pending(self) -> bool:
        """Check the checksums of the tables served since start unchecked; withdraw any whose
        bytes do not match. True if one was withdrawn."""
        withdrawn = False
        while self._unverified:
            name = self._unverified.pop()
            table = self.tables.get(name)
            if table is None or self._replaced(table):  # a replacement is checked when opened
                continue
            try:
                verify_checksums(table)
            except TableError as exc:
                assert table.path is not None
                self.skipped[table.path.name] = str(exc)
                self.tables = {n: t for n, t in self.tables.items() if n != name}
                self.metadata = {n: m for n, m in self.metadata.items() if n != name}
                log.error("withdrawing table %r: %s", name, exc)
                withdrawn = True
        return withdrawn

    def _open(self, path: Path, verify: bool) -> None:
        try:
            table = open_table(path, verify=verify)
            _warm_up(table)
        except (TableError, OSError) as exc:
            self.skipped[path.name] = str(exc)
            if path.stem in self.tables:
                log.error(
                    "refusing the replacement of table %r: %s; still serving the build of %s",
                    path.stem,
                    exc,
                    self.tables[path.stem].attrs.get("built_at"),
                )
            else:
                log.error("skipping table %s: %s", path, exc)
            return
        self.skipped.pop(path.name, None)
        name = table.cfg.name
        verb = "reloaded" if name in self.tables else "serving"
        self.metadata = {**self.metadata, name: table.metadata()}
        self.tables = {**self.tables, name: table}  # one reference swap: readers see either
        log.info("%s table %r from %s (built %s)", verb, name, path, table.attrs.get("built_at"))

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
    for method in TABLE_METHODS:
        control_at(stand_in, state, 0, method)  # type: ignore[arg-type]
    rollout(stand_in, state)  # type: ignore[arg-type]
