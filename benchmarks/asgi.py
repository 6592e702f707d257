"""A GET through an app's ASGI callable in process (no server, no network): how the benchmarks
time what the app itself costs per request."""

from __future__ import annotations

from typing import Any


async def asgi_get(app: Any, path: str, query: str = "") -> int:
    """The status of ``GET path?query`` answered by ``app`` (inside its lifespan)."""
    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "GET",
        "scheme": "http", "path": path, "raw_path": path.encode(), "root_path": "",
        "query_string": query.encode(), "headers": [(b"host", b"127.0.0.1")],
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80),
    }  # fmt: skip
    status = []

    async def receive() -> dict[str, object]:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict[str, object]) -> None:
        if message["type"] == "http.response.start":
            status.append(message["status"])

    await app(scope, receive, send)
    return int(status[0])
