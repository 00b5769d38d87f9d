"""Who may use the WebSocket routes (control, ingest, subscribe), and keeping secrets out of the log.

Two checks, in order, on every upgrade:

* **Origin** — a browser always says which page opened the socket. Only this service's own page (same
  scheme-less host and port as the request's ``Host``) and the origins in ``[http] origins`` may; any
  other page a show machine's browser opens could otherwise drive a loopback service (cross-site
  WebSocket hijacking). Clients that are not browsers send no ``Origin`` and pass.
* **Token** — when ``[http] token`` is set: ``Authorization: Bearer TOKEN`` or ``?token=TOKEN`` (browsers
  cannot put headers on a WebSocket), compared in constant time.

Refusals are counted by reason and logged at a limited rate naming the source and the path — never the
query string, where a browser's token travels; :class:`RedactTokens` scrubs anything token-like from every
log line as a second line of defence.
"""

from __future__ import annotations

import hmac
import logging
import re
from collections.abc import Iterable, Mapping
from urllib.parse import urlsplit

from .logs import RateLimitedLog

__all__ = ["Access", "RedactTokens"]


class Access:
    def __init__(self, token: str, origins: Iterable[str], log: RateLimitedLog) -> None:
        self.token = token
        self.origins = set(origins)
        self.log = log
        self.refused: dict[str, int] = {"origin": 0, "token": 0}

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())

    @staticmethod
    def _given(headers: Mapping[str, str], query: Mapping[str, list[str]]) -> str:
        auth = headers.get("Authorization", "")
        if auth[:7].lower() == "bearer ":
            return auth[7:].strip()
        return (query.get("token") or [""])[0]

    def token_ok(self, headers: Mapping[str, str], query: Mapping[str, list[str]]) -> bool:
        if not self.token:
            return True
        return hmac.compare_digest(self._given(headers, query).encode(), self.token.encode())

    def origin_ok(self, origin: str, host: str) -> bool:
        if origin in self.origins:
            return True
        own = urlsplit(origin)
        return own.scheme in ("http", "https") and own.netloc.lower() == host.lower()

    def check(self, source: str, path: str, headers: Mapping[str, str],
              query: Mapping[str, list[str]]) -> tuple[int, str] | None:
        """``None`` to let the upgrade through, else ``(HTTP status, reason)``."""
        origin = headers.get("Origin")
        if origin is not None and not self.origin_ok(origin, headers.get("Host", "")):
            self.refused["origin"] += 1
            self.log.warn(source, "refused origin", f"{path} from a page at {origin[:100]}; refused (403)")
            return 403, "cross-origin WebSocket refused: add the page's origin to [http] origins"
        if self.token_ok(headers, query):
            return None
        self.refused["token"] += 1
        self.log.warn(source, "unauthorized", f"{path} without a valid token; refused (401)")
        return 401, "a token is needed: ?token=... or Authorization: Bearer ..."


class RedactTokens(logging.Filter):
    """Whatever a library logs, a ``token=...`` or ``Bearer ...`` never reaches the log."""

    PATTERN = re.compile(r"(token=|Bearer\s+)[^\s&'\"]+", re.IGNORECASE)

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        clean = self.PATTERN.sub(r"\1<redacted>", msg)
        if clean != msg:
            record.msg, record.args = clean, None
        return True
