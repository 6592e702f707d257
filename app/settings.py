"""Service settings from the environment, prefix ``SPHERE_DP_`` (pydantic-settings)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SPHERE_DP_", frozen=True)

    tables_dir: Path = Field(Path("tables"), description="directory of NAME.h5 tables to serve")
    max_batch: int = Field(
        1000, ge=1, le=10_000, description="most states in one batch-controls request"
    )
    max_relative_batch: int = Field(
        16,
        ge=1,
        description="most states in one batch on a relative table (each state is planned in "
        "a few frames and polished: tens of milliseconds to a second)",
    )
    max_heavy: int = Field(
        8,
        ge=1,
        description="most heavy requests (relative plans, batches, polishes) a worker runs or "
        "queues at once; past it a 503 with Retry-After",
    )
    heavy_threads: int = Field(
        default_factory=lambda: max(1, len(os.sched_getaffinity(0)) - 1),
        ge=1,
        description="of those, how many run at once (the others wait their turn); default: "
        "the worker's cores less one, at least one (a core left to the event loop)",
    )
    heavy_wait_s: float = Field(
        5.0, gt=0, description="a heavy request not started by then: a 503 with Retry-After"
    )
    max_body_bytes: int = Field(1_000_000, ge=1024, description="largest request body")
    body_timeout_s: float = Field(
        10.0, gt=0, description="a request body's next part later than this: a 408"
    )
    head_timeout_s: float = Field(
        10.0, gt=0, description="a request's line and headers not all in by then: closed"
    )
    keep_alive_s: int = Field(5, ge=1, description="an idle keep-alive connection: closed")
    max_connections: int = Field(
        512, ge=1, description="connections and requests at once per worker; past it a 503"
    )
    reload_interval_s: float = Field(
        2.0, ge=0, description="rescan the tables directory this often (0: never)"
    )
    snapshot_dir: Path | None = Field(
        None,
        description="where each worker copies the tables it serves, so that a cp or truncate "
        "over a served file cannot reach what it maps (default: a new temporary directory; "
        "needs the tables' size in free disk space per worker)",
    )
    admin_token: SecretStr | None = Field(
        None,
        description="the bearer token that the write endpoints (tables built and withdrawn "
        "on request) require; with neither this nor admin_tokens_file they are off (403)",
    )
    admin_tokens_file: Path | None = Field(
        None, description="a file of such tokens, one a line ('#' starts a comment)"
    )
    protect_reads: bool = Field(
        False, description="require a token for every /v1 request, reads too"
    )
    max_builds: int = Field(1, ge=1, description="tables built on request at once")
    max_queued_builds: int = Field(
        4, ge=1, description="builds queued or running at once; past it a 429 with Retry-After"
    )
    max_build_evaluations: float = Field(
        2e10,
        gt=0,
        description="the most states x controls x stages a table built on request may have "
        "(tables/room.toml: 4.05e9, ~70 s on 2 cores); past it a 422 with the estimate",
    )
    max_table_bytes: int = Field(
        1_000_000_000, ge=1, description="the largest table file a request may ask for"
    )
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    workers: int = Field(1, ge=1)
