"""JSON answers: bodies written straight from plain data, and the API's error shape."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from fastapi.responses import Response


def json_response(
    content: Any, status_code: int = 200, headers: Mapping[str, str] | None = None
) -> Response:
    """JSON without the encoder's round trip through pydantic: the bodies are plain data."""
    body = json.dumps(content, separators=(",", ":"), allow_nan=False).encode()
    return Response(body, status_code=status_code, media_type="application/json", headers=headers)


def problem(
    status_code: int,
    loc: list[Any],
    msg: str,
    kind: str = "value_error",
    headers: Mapping[str, str] | None = None,
) -> Response:
    """An error, as every error is answered: ``{"detail": [{"loc", "msg", "type"}]}``."""
    return json_response({"detail": [{"loc": loc, "msg": msg, "type": kind}]}, status_code, headers)
