"""``python -m app``: serve the tables (default 127.0.0.1:8000; settings in app.settings)."""

from app.server import run
from app.settings import Settings

run(Settings())
