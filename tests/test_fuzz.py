"""Schemathesis against the app's own OpenAPI schema: generated requests, valid and not, never
yield a 5xx, and responses conform to the schema. A table's name is a free string in the
schema (tables come and go with the directory), so most generated names would be 404s before
any solver code runs: every case asks the served table, ``fuzzed``, and what is generated is
the rest (queries, bodies, headers). 150 examples per operation (over 1,000 per run);
``SPHERE_DP_FUZZ_EXAMPLES=1000 pytest tests/test_fuzz.py`` is the longer run."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import schemathesis
from fastapi.testclient import TestClient
from hypothesis import settings
from schemathesis.checks import positive_data_acceptance
from schemathesis.errors import FailureGroup

from app.main import create_app
from app.settings import Settings
from solver.dp.build import build_table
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
@settings(max_examples=int(os.environ.get("SPHERE_DP_FUZZ_EXAMPLES", "150")), deadline=None)
def test_no_server_error_and_conforming_responses(case) -> None:  # type: ignore[no-untyped-def]
    if "name" in (case.path_parameters or {}):
        case.path_parameters["name"] = "fuzzed"
    response = case.call()
    assert response.status_code < 500, response.text
    # a schema-valid request may still be a 422: the schema cannot state a table's bounds (a
    # start outside the box, a goal on a workspace table), which the answer then names
    try:
        case.validate_response(response, excluded_checks=[positive_data_acceptance])
    except FailureGroup as group:
        # a body over the size limit is refused with a 413 before it is parsed: schemathesis
        # counts only 4xx codes of its own list as rejecting invalid data (ST201)
        if response.status_code != 413 or any(f.code != "ST201" for f in group.exceptions):
            raise
