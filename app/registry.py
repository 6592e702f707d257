"""The tables served: every valid ``*.h5`` in the tables directory, memory-mapped.

Each file is validated by ``solver.dp.table.open_table`` (schema version, embedded config,
dataset presence, dtype, shape, contiguous layout, extent within the file) and mapped
read-only with numpy after its h5py handle is closed. A file that fails is skipped with a log
line naming it and the reason. Checksums are checked after start, in the background
(``verify_pending``), so that start does not wait to read every byte: a table whose bytes do not
match is then withdrawn with a log line.

Each table is served from a private copy (a *snapshot*, in a directory of this process's own
in ``snapshot_dir``), never from the file in the tables directory: a ``cp`` or ``truncate`` over a
served file rewrites that file's pages in place, and a mapping of it would then read the new
bytes unverified or, past a shortened end, kill the process (SIGBUS). The copy is read with
plain reads (a file cut short mid-copy gives a short copy, which validation refuses), costs
~0.1 s per 230 MB and the disk space of the tables, and is deleted when its table is replaced or
the registry closed.

Hot reload: ``refresh`` rescans the directory and opens every file whose inode, size or mtime
changed (a table replaced by atomic rename, as ``solver build`` writes them, or rewritten in
place), checksums included. A sound replacement is swapped in by replacing the dict of tables,
so a request that already holds the old ``Table`` finishes on the old mapping; a broken one is
refused with a log line and the old build stays served; a file removed from the directory
withdraws its table. A missing directory is logged, keeps what was served and serves nothing
new until it appears. The service calls it every ``SPHERE_DP_RELOAD_INTERVAL_S``.
"""

from __future__ import annotations

import logging
import re
import shutil
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from solver.dp.table import Table, TableError, open_table, verify_checksums
from solver.warmup import warm_up

log = logging.getLogger("app.registry")

# A table's name is its file's stem and a part of URLs: letters, digits, '_' and '-' only.
NAME = re.compile(r"[A-Za-z0-9_-]+")


@dataclass
class Registry:
    directory: Path
    snapshot_dir: Path | None = None  # where this process's snapshots go (None: the temp dir)
    tables: dict[str, Table] = field(default_factory=dict)
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)  # table name -> its file's name
    _stamps: dict[str, tuple[int, int, int]] = field(default_factory=dict)
    _unverified: list[str] = field(default_factory=list)
    _missing: bool = False  # the directory was missing at the last scan (logged once)
    _snapshots: Path | None = None  # this process's own directory in snapshot_dir, once made

    @classmethod
    def load(cls, directory: Path, snapshot_dir: Path | None = None) -> Registry:
        registry = cls(directory, snapshot_dir)
        registry.refresh(verify=False)
        registry._unverified = list(registry.tables)
        if not registry.tables and not registry._missing:
            log.error("no valid table in %s", directory)
        return registry

    def close(self) -> None:
        """Delete the snapshots (the tables stay mapped until their last reader lets go)."""
        if self._snapshots is not None:
            shutil.rmtree(self._snapshots, ignore_errors=True)

    def refresh(self, verify: bool = True) -> bool:
        """Open the files that are new or changed since the last call; True if any was."""
        if not self.directory.is_dir():
            if not self._missing:
                log.error("tables directory %s does not exist; retrying", self.directory)
            self._missing = True
            return False
        if self._missing:
            log.info("tables directory %s is back", self.directory)
        self._missing = False
        changed = False
        present = sorted(self.directory.glob("*.h5"))
        for gone in set(self._stamps) - {path.name for path in present}:
            del self._stamps[gone]
            self.skipped.pop(gone, None)
            changed |= self.withdraw(Path(gone).stem, f"its file {gone} was removed")
        for path in present:
            try:
                info = path.stat()
            except OSError as exc:  # a dangling link, say: nothing to open
                if path.name not in self.skipped:
                    self.skipped[path.name] = f"{path.name}: cannot be read ({exc.strerror})"
                    log.error("skipping table %s: cannot be read (%s)", path, exc.strerror)
                continue
            stamp = (info.st_ino, info.st_size, info.st_mtime_ns)
            if self._stamps.get(path.name) == stamp:
                continue
            if not NAME.fullmatch(path.stem):
                self._stamps[path.name] = stamp
                self.skipped[path.name] = (
                    f"{path.name}: a table's name (the file's stem) may hold only letters, "
                    "digits, '_' and '-'"
                )
                log.error("skipping table %s: %s", path, self.skipped[path.name])
                continue
            self._stamps[path.name] = stamp
            changed = True
            self._open(path, verify)
        return changed

    def withdraw(self, name: str, why: str, level: int = logging.INFO) -> bool:
        """Stop serving the table ``name`` (requests that hold it finish on its mapping), with a
        log line at ``level`` saying ``why``; True if it was served."""
        table = self.tables.get(name)
        if table is None:
            return False
        self.tables = {n: t for n, t in self.tables.items() if n != name}
        self.metadata = {n: m for n, m in self.metadata.items() if n != name}
        self.sources = {n: f for n, f in self.sources.items() if n != name}
        if table.path is not None:
            table.path.unlink(missing_ok=True)  # the snapshot; its mapping lives on
        log.log(level, "withdrawing table %r: %s", name, why)
        return True

    def verify_pending(self) -> bool:
        """Check the checksums of the tables served since start unchecked; withdraw any whose
        bytes do not match. True if one was withdrawn."""
        withdrawn = False
        while self._unverified:
            name = self._unverified.pop()
            table = self.tables.get(name)
            if table is None:
                continue
            try:
                verify_checksums(table)
            except TableError as exc:
                source = self.sources[name]
                self.skipped[source] = exc.brief.replace(str(table.path), source)
                withdrawn |= self.withdraw(name, str(exc), logging.ERROR)
        return withdrawn

    def _open(self, path: Path, verify: bool) -> None:
        """Copy ``path`` into the snapshots, validate the copy and serve it in place of the
        table's last build; or log why not (naming the file, never the copy)."""
        if self._snapshots is None:
            self._snapshots = Path(tempfile.mkdtemp(prefix="sphere-dp-", dir=self.snapshot_dir))
        copy = self._snapshots / f"{path.stem}-{uuid.uuid4().hex}.h5"
        try:
            if not path.is_file():
                raise TableError(f"{path.name}: not a regular file")
            shutil.copyfile(path, copy)
            table = open_table(copy, verify=verify, name=path.stem)
            log.info("table %r: loading its compiled code (minutes if not cached)", path.stem)
            log.info("table %r: compiled code ready in %.1f s", path.stem, warm_up(table.cfg))
        except (TableError, OSError) as exc:
            copy.unlink(missing_ok=True)
            message = str(exc).replace(str(copy), path.name)
            brief = exc.brief if isinstance(exc, TableError) else f"{path.name}: cannot be read"
            self.skipped[path.name] = brief.replace(str(copy), path.name)  # no library message
            if path.stem in self.tables:
                log.error(
                    "refusing the replacement of table %r: %s; still serving the build of %s",
                    path.stem,
                    message,
                    self.tables[path.stem].attrs.get("built_at"),
                )
            else:
                log.error("skipping table %s: %s", path, message)
            return
        self.skipped.pop(path.name, None)
        name = table.cfg.name
        previous = self.tables.get(name)
        verb = "reloaded" if previous is not None else "serving"
        self.metadata = {**self.metadata, name: table.metadata()}
        self.sources = {**self.sources, name: path.name}
        self.tables = {**self.tables, name: table}  # one reference swap: readers see either
        if previous is not None and previous.path is not None:
            previous.path.unlink(missing_ok=True)  # its mapping lives on while requests hold it
        if verify:
            self._unverified = [n for n in self._unverified if n != name]
        log.info("%s table %r from %s (built %s)", verb, name, path, table.attrs.get("built_at"))

    @property
    def ready(self) -> bool:
        return bool(self.tables)
