"""``python -m app [--build-missing]``: serve the tables (default 127.0.0.1:8000; settings in
app.settings); with ``--build-missing``, first build the tables directory's missing or stale
tables beside the service, serving each as it appears (``app.builder``)."""

import argparse
import sys
from contextlib import AbstractContextManager, nullcontext

from app.server import run
from app.settings import Settings
from solver.model.errors import ConfigError

parser = argparse.ArgumentParser(prog="python -m app", description="serve the tables")
parser.add_argument(
    "--build-missing",
    action="store_true",
    help="build the tables of the tables directory's *.toml that are missing or stale beside "
    "the service, serving each as it appears",
)
args = parser.parse_args()
settings = Settings()
builds: AbstractContextManager[None] = nullcontext()
if args.build_missing:
    from app.builder import building  # the solver's compiled modules: only where it builds

    builds = building(settings.tables_dir)
try:
    with builds:
        run(settings)
except ConfigError as exc:
    print(f"error: {exc}", file=sys.stderr)
    sys.exit(2)
