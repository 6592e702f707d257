"""``python -m app``: serve the tables with uvicorn (default 127.0.0.1:8000, see app.settings)."""

import uvicorn

from app.settings import Settings

settings = Settings()
uvicorn.run(
    "app.main:app",
    host=settings.host,
    port=settings.port,
    workers=settings.workers,
    log_level=settings.log_level,
    proxy_headers=False,
)
