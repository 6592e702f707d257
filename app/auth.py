"""Bearer tokens (docs/operations.md, "Tokens"): every write (a table built or withdrawn on
request, a build cancelled) needs ``Authorization: Bearer <token>`` with one of the tokens
configured (``SPHERE_DP_ADMIN_TOKEN``, ``SPHERE_DP_ADMIN_TOKENS_FILE``); with none configured
the writes are off. Reads need one too where ``SPHERE_DP_PROTECT_READS`` says so.

A presented token is compared with every configured one, each by its SHA-256 digest with
``hmac.compare_digest`` and none skipped, so that the time taken says nothing about how much of
a token matched or which one did. Tokens are never logged nor echoed; one in the query string
(``access_token``, RFC 6750 section 2.3) is refused unread: URLs end up in logs and histories.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qsl

from app.settings import Settings

QUERY_TOKEN = "access_token"


class Unauthorized(Exception):
    """A 401 (no token, a wrong one, one in the URL) or, with no token configured, a 403."""

    def __init__(self, status: int, message: str, challenge: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = {} if challenge is None else {"WWW-Authenticate": challenge}


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode()).digest()


@dataclass(frozen=True)
class Tokens:
    """The configured tokens' digests (none: the writes are off)."""

    digests: tuple[bytes, ...]

    @classmethod
    def from_settings(cls, settings: Settings) -> Tokens:
        """``admin_token`` and the lines of ``admin_tokens_file`` (blank ones and ``#``
        comments skipped); an unreadable file is an ``OSError`` at start, not a service
        silently without its writes."""
        tokens = []
        if settings.admin_token is not None:
            tokens.append(settings.admin_token.get_secret_value())
        if settings.admin_tokens_file is not None:
            text = Path(settings.admin_tokens_file).read_text(encoding="utf-8")
            for line in text.splitlines():
                token = line.split("#", 1)[0].strip()
                if token:
                    tokens.append(token)
        return cls(tuple(_digest(t) for t in tokens if t))

    @property
    def enabled(self) -> bool:
        return bool(self.digests)

    def matches(self, token: str) -> bool:
        """Whether ``token`` is one of the configured ones (module docstring: constant time)."""
        presented = _digest(token)
        found = False
        for digest in self.digests:
            found |= hmac.compare_digest(presented, digest)
        return found

    def authorize(self, headers: Mapping[str, str], query_string: str, what: str) -> None:
        """Nothing if the request's ``Authorization`` header carries a configured token; else
        ``Unauthorized`` naming what is missing (``what``: the action refused)."""
        if not self.enabled:
            raise Unauthorized(
                403,
                f"{what} is off: this service has no admin token (set SPHERE_DP_ADMIN_TOKEN "
                "or SPHERE_DP_ADMIN_TOKENS_FILE)",
            )
        if any(key == QUERY_TOKEN for key, _ in parse_qsl(query_string, keep_blank_values=True)):
            raise Unauthorized(
                401,
                f"a token in the URL ({QUERY_TOKEN}) is refused: send it in the Authorization "
                "header, 'Authorization: Bearer <token>'",
                'Bearer error="invalid_request"',
            )
        scheme, _, token = headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise Unauthorized(
                401, f"{what} needs a token: 'Authorization: Bearer <token>'", "Bearer"
            )
        if not self.matches(token.strip()):
            raise Unauthorized(401, "the bearer token is not valid", 'Bearer error="invalid_token"')
