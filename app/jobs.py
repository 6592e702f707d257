"""Tables built on request (docs/http-api.md, "Tables on demand"): ``PUT /v1/tables/{name}``
makes a *job*, a build of that table run by a process of its own (``python -m solver build``,
on the Dask cluster where ``SPHERE_DP_SCHEDULER`` names one), never inside a serving worker.

A job lives in the tables directory's ``.jobs`` folder, a folder per job: ``job.json`` (its
state, replaced whole at every change) and, while it runs, its config, the table being built,
the build's progress (``--progress-json``) and log. Every worker of the service reads the same
files; one of them, the one holding the runner lock (``Runner``), runs the builds, at most
``max_builds`` at once, in the order they were asked for; if that worker stops, another one
takes the lock over.

A job is ``queued``, ``running``, then ``done``, ``failed`` (with the reason) or ``cancelled``.
A build that succeeds is verified (``python -m solver verify``: its checksums) and published:
its config as ``NAME.toml`` and its table renamed to ``NAME.h5`` in the tables directory, where
the hot reload serves it (``app.registry``). A failed or cancelled build leaves nothing but its
``job.json``; a job found running by a runner that has just taken the lock was interrupted (its
service stopped) and is marked failed, its files removed.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from app.settings import Settings
from solver.dp.table import evaluations, table_bytes
from solver.model.config import Config

log = logging.getLogger("app.jobs")

JOBS_DIR = ".jobs"
ACTIVE = ("queued", "running")
FINISHED = ("done", "failed", "cancelled")
POLL_S = 0.25  # how often the runner looks at its builds and for queued jobs
FREE_SPACE_MARGIN = 1.1  # a build needs its table's size and a tenth more free to start
REASON_CHARS = 300  # the most of a failed build's last log line that its reason quotes
STOP_WAIT_S = 30.0  # how long a stopped build may take to remove its temporary file
PARENT_ENV = "SPHERE_DP_BUILD_PARENT"  # the worker's pid, for its build (app.build_process)


class JobError(Exception):
    """A request about jobs that cannot be served: its status, what it names, why."""

    def __init__(
        self, status: int, loc: list[str], message: str, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.status, self.loc, self.message, self.headers = status, loc, message, headers


def estimate(cfg: Config) -> dict[str, int]:
    """What a build of ``cfg`` asks for: its states, controls, stages, their product (the
    evaluations, ``solver.dp.table.evaluations``) and its file's size in bytes."""
    states, controls = math.prod(cfg.state_shape), math.prod(cfg.control_shape)
    size = table_bytes(cfg)
    return {
        "states": states,
        "controls": controls,
        "stages": cfg.stages,
        "evaluations": evaluations(cfg),
        "bytes": size,
    }


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")


def _write_json(path: Path, value: dict[str, Any]) -> None:
    partial = path.with_name(path.name + ".part")
    partial.write_text(json.dumps(value, indent=1))
    os.replace(partial, path)


class Jobs:
    """The jobs of one tables directory (module docstring)."""

    def __init__(self, tables_dir: Path, settings: Settings) -> None:
        self.tables_dir = tables_dir
        self.root = tables_dir / JOBS_DIR
        self.settings = settings

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        """The jobs' lock, across the service's processes: a change to a job is made whole.
        A JobError 503 while the tables directory is missing (it is never made here)."""
        if not self.tables_dir.is_dir():
            raise JobError(503, [], f"the tables directory {self.tables_dir} is missing")
        try:
            self.root.mkdir(exist_ok=True)
            handle = open(self.root / ".lock", "a")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise JobError(503, [], f"cannot keep jobs in {self.root}: {exc.strerror}") from None
        with handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def _file(self, job_id: str) -> Path:
        return self.root / job_id / "job.json"

    def _read(self, job_id: str) -> dict[str, Any] | None:
        try:
            return json.loads(self._file(job_id).read_text())
        except (OSError, ValueError):
            return None

    def _write(self, job: dict[str, Any]) -> None:
        _write_json(self._file(job["id"]), job)

    def all(self) -> list[dict[str, Any]]:
        """Every job, the oldest first."""
        if not self.root.is_dir():
            return []
        jobs = [self._read(d.name) for d in self.root.iterdir() if d.is_dir()]
        return sorted((j for j in jobs if j is not None), key=lambda j: j["created_at"])

    def active(self, table: str) -> dict[str, Any] | None:
        """The job queued or running for ``table``, if any."""
        return next((j for j in self.all() if j["table"] == table and j["state"] in ACTIVE), None)

    def submit(self, cfg: Config, config_toml: str) -> dict[str, Any]:
        """A new queued job building ``cfg`` (named as its table; its size in evaluations was
        checked as it was parsed, ``solver.model.parse.parse_description``); ``JobError``: 422
        for a file past ``max_table_bytes``, 409 for a table being built, 429 when
        ``max_queued_builds`` are queued or running."""
        asked = estimate(cfg)
        limits = self.settings
        if asked["bytes"] > limits.max_table_bytes:
            raise JobError(
                422,
                ["body", "grid"],
                f"this table's file would be {asked['bytes'] / 1e6:.1f} MB; the largest a "
                f"request may ask for is {limits.max_table_bytes / 1e6:.1f} MB",
            )
        with self._locked():
            jobs = [j for j in self.all() if j["state"] in ACTIVE]
            building = next((j for j in jobs if j["table"] == cfg.name), None)
            if building is not None:
                raise JobError(
                    409,
                    ["path", "name"],
                    f"table {cfg.name!r} is being built by job {building['id']} "
                    f"({building['state']}): cancel it or wait for it",
                )
            if len(jobs) >= limits.max_queued_builds:
                raise JobError(
                    429,
                    [],
                    f"{len(jobs)} builds are queued or running, the most this service takes; "
                    "retry later",
                    {"Retry-After": "30"},
                )
            job_id = uuid.uuid4().hex
            job: dict[str, Any] = {
                "id": job_id,
                "table": cfg.name,
                "state": "queued",
                "created_at": _now(),
                "started_at": None,
                "finished_at": None,
                "reason": None,
                "cancel_requested": False,
                "estimate": asked,
            }
            folder = self.root / job_id
            folder.mkdir()
            (folder / f"{cfg.name}.toml").write_text(config_toml, encoding="utf-8")
            self._write(job)
        log.info(
            "job %s: table %r queued (%.3g evaluations)", job["id"], cfg.name, asked["evaluations"]
        )
        return job

    def get(self, job_id: str) -> dict[str, Any]:
        """The job ``job_id`` with its build's progress (null until the first stage);
        ``JobError`` 404 for none."""
        job = self._read(job_id) if _valid_id(job_id) else None
        if job is None:
            raise JobError(404, ["path", "id"], f"no job {job_id!r}")
        return self._with_progress(job)

    def listed(self) -> list[dict[str, Any]]:
        """Every job as ``get`` gives it, the oldest first."""
        return [self._with_progress(job) for job in self.all()]

    def _with_progress(self, job: dict[str, Any]) -> dict[str, Any]:
        """``job`` with its running build's progress, or the last one kept when it ended."""
        progress = _progress(self.root / job["id"])
        return job | {"progress": progress if progress is not None else job.get("progress")}

    def cancel(self, job_id: str) -> dict[str, Any]:
        """Cancel ``job_id``: a queued job at once, a running one asked to stop (its runner
        stops the build within ``POLL_S``); a finished one as it is."""
        with self._locked():
            job = self.get(job_id)
            if job["state"] == "queued":
                _clear(self.root / job_id)
                job |= {"state": "cancelled", "finished_at": _now(), "reason": "cancelled"}
            elif job["state"] == "running":
                job["cancel_requested"] = True
            else:
                return job
            self._write({k: v for k, v in job.items() if k != "progress"})
        log.info("job %s: cancel asked (%s)", job_id, job["state"])
        return job

    def claim(self, job_id: str) -> dict[str, Any] | None:
        """Mark a queued job running (the runner, as it starts its build); None if it is no
        longer queued (cancelled meanwhile)."""
        with self._locked():
            job = self._read(job_id)
            if job is None or job["state"] != "queued":
                return None
            job |= {"state": "running", "started_at": _now()}
            self._write(job)
            return job

    def update(self, job_id: str, **changes: Any) -> dict[str, Any] | None:
        """Change a job under the lock (the runner's transitions); None if it is gone."""
        with self._locked():
            job = self._read(job_id)
            if job is None:
                return None
            job |= changes
            self._write(job)
            return job


def _progress(folder: Path) -> dict[str, Any] | None:
    """The progress a job's build last wrote (``--progress-json``), if it is running."""
    with contextlib.suppress(OSError, ValueError):
        return json.loads((folder / "progress.json").read_text())
    return None


def _valid_id(job_id: str) -> bool:
    return len(job_id) == 32 and all(c in "0123456789abcdef" for c in job_id)


def _clear(folder: Path) -> None:
    """Remove everything of a job's folder but its ``job.json``."""
    for path in folder.iterdir():
        if path.name != "job.json":
            path.unlink(missing_ok=True)


class Runner:
    """Runs the queued jobs of ``jobs`` while this process holds the runner lock (a thread;
    ``start``, ``stop``)."""

    def __init__(self, jobs: Jobs) -> None:
        self.jobs = jobs
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sphere-dp-builds", daemon=True)
        self._builds: dict[str, subprocess.Popen[bytes]] = {}
        self._lock_file: Any = None

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Stop the builds still running (each marked failed) and the thread."""
        self._stopping.set()
        self._thread.join(timeout=60)

    def _run(self) -> None:
        while not self._stopping.is_set():
            try:
                if self._lock_file is not None or self._take_lock():
                    self._tend()
            except Exception:  # pragma: no cover - logged; the next round tries again
                log.exception("the build runner failed a round")
            self._stopping.wait(POLL_S)
        for job_id, process in list(self._builds.items()):
            stop_build(process)
            self._finish(job_id, "failed", "interrupted: the service stopped during the build")
        if self._lock_file is not None:
            self._lock_file.close()

    def _take_lock(self) -> bool:
        """The runner lock, if no other process holds it and a job was ever asked for (the
        ``.jobs`` folder is made by the first); once taken, a job still marked running was
        interrupted: failed, its files removed."""
        if not self.jobs.root.is_dir():  # no job asked for yet: nothing in the directory
            return False
        handle = open(self.jobs.root / ".runner", "a")  # noqa: SIM115 - held while running
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            return False
        self._lock_file = handle
        for job in self.jobs.all():
            if job["state"] == "running":
                self._finish(
                    job["id"], "failed", "interrupted: the service stopped during the build"
                )
        return True

    def _tend(self) -> None:
        """One round: finish the builds that ended, stop those cancelled, start queued jobs."""
        for job_id, process in list(self._builds.items()):
            job = self.jobs._read(job_id)
            if process.poll() is not None:
                del self._builds[job_id]
                self._finished_build(job_id, process.returncode)
            elif job is None or job["cancel_requested"]:
                stop_build(process)
                del self._builds[job_id]
                self._finish(job_id, "cancelled", "cancelled")
        queued = [j for j in self.jobs.all() if j["state"] == "queued"]
        for job in queued[: max(0, self.jobs.settings.max_builds - len(self._builds))]:
            self._begin(job)

    def _begin(self, queued: dict[str, Any]) -> None:
        job = self.jobs.claim(queued["id"])
        if job is None:
            return
        folder = self.jobs.root / job["id"]
        free = shutil.disk_usage(self.jobs.tables_dir).free
        needed = job["estimate"]["bytes"] * FREE_SPACE_MARGIN
        if free < needed:
            self._finish(
                job["id"],
                "failed",
                f"not enough free space in the tables directory: the build needs "
                f"{needed / 1e6:.0f} MB, {free / 1e6:.0f} MB are free",
            )
            return
        with open(folder / "build.log", "wb") as output:
            process = subprocess.Popen(
                self._command(job, folder),
                stdout=output,
                stderr=subprocess.STDOUT,
                env={**os.environ, PARENT_ENV: str(os.getpid())},
            )
        self._builds[job["id"]] = process
        log.info("job %s: building table %r (process %d)", job["id"], job["table"], process.pid)

    def _command(self, job: dict[str, Any], folder: Path) -> list[str]:
        """The build's command line: ``python -m solver build`` into the job's folder (on the
        cluster of ``SPHERE_DP_SCHEDULER``, which it reads, where that is set), in
        ``app.build_process``."""
        config = str(folder / f"{job['table']}.toml")
        return [
            sys.executable, "-m", "app.build_process", "build", config, "--out", str(folder),
            "--no-warm-up", "--progress-json", str(folder / "progress.json"),
        ]  # fmt: skip

    def _finished_build(self, job_id: str, status: int) -> None:
        """A build that exited: verified and published if it succeeded, else failed."""
        job = self.jobs._read(job_id)
        if job is None:
            return
        folder = self.jobs.root / job_id
        name = job["table"]
        built, config = folder / f"{name}.h5", folder / f"{name}.toml"
        if status != 0:
            try:
                output = (folder / "build.log").read_text(errors="replace")
            except OSError:
                output = ""
            self._finish(job_id, "failed", f"the build failed: {_last_line(output)}")
            return
        check = subprocess.run(
            [sys.executable, "-m", "solver", "verify", str(built)], capture_output=True
        )
        if check.returncode != 0:
            reason = _last_line(check.stderr.decode(errors="replace"))
            self._finish(job_id, "failed", f"the built table failed its check: {reason}")
            return
        os.replace(config, self.jobs.tables_dir / f"{name}.toml")
        os.replace(built, self.jobs.tables_dir / f"{name}.h5")  # served from here on
        self._finish(job_id, "done", None)

    def _finish(self, job_id: str, state: str, reason: str | None) -> None:
        folder = self.jobs.root / job_id
        progress = _progress(folder)
        if folder.is_dir():
            _clear(folder)
        self.jobs.update(job_id, state=state, reason=reason, finished_at=_now(), progress=progress)
        log.info("job %s: %s%s", job_id, state, "" if reason is None else f" ({reason})")


def stop_build(process: subprocess.Popen[bytes]) -> None:
    """Stop a build's ``process`` if it still runs: SIGTERM (on which a build removes its
    temporary file), then SIGKILL after ``STOP_WAIT_S``."""
    if process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout=STOP_WAIT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _last_line(output: str) -> str:
    """The last line a failed command wrote (its error), cut to ``REASON_CHARS``."""
    lines = output.strip().splitlines()
    return lines[-1][:REASON_CHARS] if lines else "no output"
