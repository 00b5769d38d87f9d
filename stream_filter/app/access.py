"""Who may use the HTTP port (the page, health, metrics, and the control, ingest and subscribe WebSockets),
and keeping secrets out of the log.

Every request, whatever its route, is first **admitted**:

* **One of each security header** — a request carrying ``Host``, ``Origin``, ``Authorization``,
  ``Sec-WebSocket-Key`` or ``Sec-WebSocket-Version`` more than once is ambiguous (which one would a proxy
  have checked?) and is refused with ``400``.
* **Host** — the name the client used to reach us must be a loopback name or address (``localhost``,
  ``127.0.0.0/8``, ``[::1]``, with or without a port and one trailing dot), the IP address the connection
  arrived on, or a name in ``[http] hosts``; anything else — and no ``Host`` at all — is ``421``. This is
  what defeats DNS rebinding: a page at ``attacker.example`` whose name is re-pointed at 127.0.0.1 is
  same-origin with itself, so its ``Origin`` matches its ``Host``; only the ``Host`` gives it away.

The WebSocket routes are then **authorized**, in order:

* **Origin** — a browser always says which page opened the socket. Only this service's own page (same
  scheme-less host and port as the request's ``Host``) and the origins in ``[http] origins`` may; any
  other page a show machine's browser opens could otherwise drive a loopback service (cross-site
  WebSocket hijacking). Clients that are not browsers send no ``Origin`` and pass.
* **Token** — when ``[http] token`` is set: ``Authorization: Bearer TOKEN`` or ``?token=TOKEN`` (browsers
  cannot put headers on a WebSocket), compared in constant time.

Refusals are counted by reason (``header``, ``host``, ``origin``, ``token``) and logged at a limited rate
naming the source and the path — never the query string, where a browser's token travels;
:class:`RedactTokens` scrubs anything token-like from every log line as a second line of defence.
"""

from __future__ import annotations

import hmac
import logging
import re
from collections.abc import Iterable, Mapping
from typing import Protocol
from urllib.parse import urlsplit

from stream_filter.logs import RateLimitedLog
from stream_filter.service_config import host_name, is_loopback

__all__ = ["Access", "RedactTokens", "Headers", "split_host", "SECURITY_HEADERS"]

# headers a request may carry at most once: each decides who is asking or what is allowed
SECURITY_HEADERS = ("Host", "Origin", "Authorization", "Sec-WebSocket-Key", "Sec-WebSocket-Version")


class Headers(Protocol):
    """The request headers as the HTTP layer has them (websockets' ``Headers``): every value of a name."""

    def get_all(self, key: str) -> list[str]: ...


def _one(headers: Headers, name: str) -> str | None:
    """The header's value; ``None`` when absent. (Duplicates were refused by :meth:`Access.admit`; should
    one get here anyway it counts as absent, never as an exception.)"""
    values = headers.get_all(name)
    return values[0] if len(values) == 1 else None


def _shown(value: str, limit: int = 80) -> str:
    """A peer's header value fit for a log line: bounded, control characters escaped."""
    text = value if len(value) <= limit else value[:limit] + "..."
    return repr(text)


def split_host(value: str) -> tuple[str, int | None] | None:
    """A ``Host`` header (RFC 9110 §7.2: ``uri-host [ ":" port ]``) → ``(canonical host, port)``, or
    ``None`` when it is not one: an IPv6 address must be bracketed, a port is 1-5 digits."""
    value = value.strip()
    port_s = ""
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        host, rest = value[1:end], value[end + 1 :]
        if rest:
            if not rest.startswith(":"):
                return None
            port_s = rest[1:]
        if ":" not in host:  # brackets hold an IPv6 address, nothing else (RFC 3986 §3.2.2)
            return None
    else:
        host, sep, port_s = value.rpartition(":")
        if not sep:
            host, port_s = value, ""
        elif ":" in host or not port_s:  # an unbracketed IPv6 address is ambiguous; ":" needs a port
            return None
    if port_s and not (port_s.isascii() and port_s.isdigit() and len(port_s) <= 5 and int(port_s) <= 65535):
        return None
    name = host_name(host)
    if not name or any(c.isspace() or c in "/\\@?#" for c in name):
        return None
    return name, int(port_s) if port_s else None


class Access:
    def __init__(self, token: str, origins: Iterable[str], log: RateLimitedLog, hosts: Iterable[str] = ()) -> None:
        self.token = token
        self.origins = set(origins)
        self.hosts = {host_name(h) for h in hosts}
        self.log = log
        self.refused: dict[str, int] = {"header": 0, "host": 0, "origin": 0, "token": 0}

    def stats(self) -> dict[str, int]:
        """Refusals by reason."""
        return dict(self.refused)

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())

    @staticmethod
    def _given(headers: Headers, query: Mapping[str, list[str]]) -> str:
        auth = _one(headers, "Authorization") or ""
        if auth[:7].lower() == "bearer ":
            return auth[7:].strip()
        return (query.get("token") or [""])[0]

    def token_ok(self, headers: Headers, query: Mapping[str, list[str]]) -> bool:
        if not self.token:
            return True
        return hmac.compare_digest(self._given(headers, query).encode(), self.token.encode())

    def origin_ok(self, origin: str, host: str) -> bool:
        if origin in self.origins:
            return True
        try:
            own = urlsplit(origin)
        except ValueError:  # "http://[" is no origin at all
            return False
        return own.scheme in ("http", "https") and own.netloc.lower() == host.lower()

    def host_ok(self, host: str, local: str | None = None) -> bool:
        """``host`` is the ``Host`` header; ``local`` the address the connection arrived on."""
        parsed = split_host(host)
        if parsed is None:
            return False
        name = parsed[0]
        return is_loopback(name) or name in self.hosts or (local is not None and name == host_name(local))

    def admit(self, source: str, path: str, headers: Headers, local: str | None = None) -> tuple[int, str] | None:
        """For every request: ``None`` to go on, else ``(HTTP status, reason)``."""
        for name in SECURITY_HEADERS:
            if len(headers.get_all(name)) > 1:
                self.refused["header"] += 1
                self.log.warn(source, "duplicated header", f"{path} with {name} more than once; refused (400)")
                return 400, f"the {name} header may appear only once"
        host = _one(headers, "Host")
        if host is None:
            self.refused["host"] += 1
            self.log.warn(source, "misdirected", f"{path} without a Host header; refused (421)")
            return 421, "a Host header is needed (HTTP/1.1)"
        if not self.host_ok(host, local):
            self.refused["host"] += 1
            self.log.warn(source, "misdirected", f"{path} for host {_shown(host)}; refused (421)")
            return 421, "this service is not reached by that name: add it to [http] hosts"
        return None

    def check(self, source: str, path: str, headers: Headers,
              query: Mapping[str, list[str]]) -> tuple[int, str] | None:
        """For a WebSocket upgrade (after :meth:`admit`): ``None`` to let it through, else ``(HTTP status,
        reason)``."""
        origin = _one(headers, "Origin")
        if origin is not None and not self.origin_ok(origin, _one(headers, "Host") or ""):
            self.refused["origin"] += 1
            self.log.warn(source, "refused origin", f"{path} from a page at {_shown(origin, 100)}; refused (403)")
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
