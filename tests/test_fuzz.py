"""Schemathesis against the app's own OpenAPI schema: generated requests, valid and not, never
yield a 5xx, and responses conform to the schema. 25 examples per operation keep the suite fast;
``SPHERE_DP_FUZZ_EXAMPLES=1000 pytest tests/test_fuzz.py`` is the longer run."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings

from app.main import create_app
from app.settings import Settings
from solver.build import build_table
from tests.conftest import small_config

# schemathesis parametrizes at import time, so the served table is built here
_directory = Path(tempfile.mkdtemp(prefix="sphere-dp-fuzz-"))
atexit.register(shutil.rmtree, _directory, ignore_errors=True)
build_table(small_config("fuzzed", horizon_s=8.0), _directory / "fuzzed.h5")
app = create_app(Settings(tables_dir=_directory, max_batch=16, reload_interval_s=0))
_lifespan = TestClient(app)
_lifespan.__enter__()  # the tables stay loaded for every generated call
atexit.register(_lifespan.__exit__, None, None, None)

schema = schemathesis.openapi.from_asgi("/openapi.json", app)


@schema.parametrize()
@settings(
    max_examples=int(os.environ.get("SPHERE_DP_FUZZ_EXAMPLES", "25")),
    deadline=None,
    suppress_health_check=list(HealthCheck),
)
def test_no_server_error_and_conforming_responses(case) -> None:  # type: ignore[no-untyped-def]
    response = case.call()
    assert response.status_code < 500, response.text
    case.validate_response(response)
