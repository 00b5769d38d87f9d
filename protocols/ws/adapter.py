"""Thin asyncio adapter: one port serving WebSocket routes and plain HTTP endpoints (websockets 13+).

``routes`` maps a path to an ``async handler(connection, query)`` for WebSocket upgrades; ``http`` maps a
path to a function of the request returning ``(status, content_type, body[, headers])`` for plain GETs
(a path other than ``/`` ending in ``/`` is a prefix route). Anything else is 404.

Every request goes through the same gate, in this order, before any route sees it:

1. ``admit(connection, request)`` — the caller's policy for every route (which ``Host`` may be named,
   duplicated security headers): ``None`` to go on, or ``(status, reason)`` to answer that instead.
2. The method: websockets 17 parses any request line (``Request.parse`` accepts every token as the method
   and leaves it in ``request.method``) and hands it to ``process_request``, so this adapter answers what
   it does not implement itself: anything but ``GET`` and ``HEAD`` is ``405`` with ``Allow: GET, HEAD``
   (RFC 9110 §15.5.6). ``HEAD`` gets exactly the headers ``GET`` would, without the body (§9.3.2), and
   never upgrades.
3. The request target must be a path (origin-form, RFC 9112 §3.2.1): anything else is ``400``.
4. ``authorize(connection, request, query)`` for the WebSocket routes only: ``None`` lets the upgrade
   through, ``(status, reason)`` refuses it before any WebSocket exists.

Nothing a peer sends raises out of this path: a handler reading a header that came twice gets ``400``.
Requests websockets itself cannot parse (a malformed request line or header, a body, ``Transfer-Encoding``,
non-ASCII in the request line) are closed by websockets without an answer, before any of the above runs.
Compression is off (per-message deflate costs more CPU per pose frame than it saves, PROTOCOLS.md §6) and
``max_size`` bounds any incoming message (1 MiB by default).
"""

from __future__ import annotations

import http
from collections.abc import Awaitable, Callable, Mapping
from urllib.parse import parse_qs

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers, MultipleValuesError
from websockets.http11 import Request, Response

__all__ = ["HttpWsServer", "Query", "HttpHandler", "HttpResult", "WsHandler", "Authorize", "Admit", "ALLOW"]

Query = dict[str, list[str]]
WsHandler = Callable[[ServerConnection, Query], Awaitable[None]]
HttpResult = tuple[int, str, bytes] | tuple[int, str, bytes, Mapping[str, str]]
HttpHandler = Callable[[Request, Query], HttpResult]
Authorize = Callable[[ServerConnection, Request, Query], "tuple[int, str] | None"]
Admit = Callable[[ServerConnection, Request], "tuple[int, str] | None"]

ALLOW = "GET, HEAD"  # the methods served; anything else is 405


def split_target(target: str) -> tuple[str, Query]:
    """``/path?query`` → ``(path, query)`` — by hand: ``urlsplit`` reads ``//host/...`` as an authority
    and raises on ``//[``, and neither belongs to a request target in origin-form."""
    path, _, query = target.partition("?")
    return path, parse_qs(query.partition("#")[0])


def _text(status: int, text: str, extra: Mapping[str, str] | None = None) -> Response:
    return _response(status, "text/plain; charset=utf-8", text.encode() + b"\n", extra)


def _response(status: int, content_type: str, body: bytes, extra: Mapping[str, str] | None = None) -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", "no-store"), ("Connection", "close")])
    for k, v in (extra or {}).items():
        headers[k] = v
    return Response(status, http.HTTPStatus(status).phrase, headers, body)


class HttpWsServer:
    def __init__(self, host: str, port: int, routes: Mapping[str, WsHandler], http_routes: Mapping[str, HttpHandler],
                 *, max_size: int = 1024 * 1024, authorize: Authorize | None = None,
                 admit: Admit | None = None) -> None:
        self.host = host
        self.port = port
        self.routes = dict(routes)
        self.http_routes = dict(http_routes)
        self.max_size = max_size
        self.authorize = authorize
        self.admit = admit
        self._server: Server | None = None

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        response = self._answer(connection, request)
        if response is not None and request.method == "HEAD":
            response.body = b""  # the headers (Content-Length included) of the GET, not its body
        return response

    def _answer(self, connection: ServerConnection, request: Request) -> Response | None:
        if self.admit is not None:
            refused = self.admit(connection, request)
            if refused is not None:
                return _text(refused[0], refused[1])
        if request.method not in ("GET", "HEAD"):
            return _text(405, f"method not allowed: {ALLOW}", {"Allow": ALLOW})
        if not request.path.startswith("/"):
            return _text(400, "the request target must be a path")
        path, query = split_target(request.path)
        try:
            if path in self.routes:
                refused = self.authorize(connection, request, query) if self.authorize is not None else None
                if refused is not None:
                    return _text(refused[0], refused[1])
                upgrade = ",".join(request.headers.get_all("Connection")).lower()
                if request.method != "GET" or "upgrade" not in upgrade:
                    return _text(426, "this is a WebSocket endpoint", {"Upgrade": "websocket"})
                return None
            handler = self.http_routes.get(path)
            if handler is None:
                # a prefix route (static files) ends with "/"
                for prefix, h in self.http_routes.items():
                    if len(prefix) > 1 and prefix.endswith("/") and path.startswith(prefix):
                        handler = h
                        break
            if handler is None:
                return _text(404, "not found")
            result = handler(request, query)
        except MultipleValuesError as e:  # a header the route reads came twice: the peer's error, not ours
            name = e.args[0] if e.args else "a"
            return _text(400, f"the {name} header may appear only once")
        return _response(result[0], result[1], result[2], result[3] if len(result) == 4 else None)

    async def _handle(self, connection: ServerConnection) -> None:
        assert connection.request is not None
        path, query = split_target(connection.request.path)
        handler = self.routes.get(path)
        if handler is not None:
            await handler(connection, query)

    async def start(self) -> HttpWsServer:
        self._server = await serve(
            self._handle, self.host, self.port, process_request=self._process_request, compression=None,
            max_size=self.max_size, ping_interval=20, ping_timeout=20, server_header="stream-filter",
        )
        sockets = self._server.sockets
        if sockets:
            self.port = sockets[0].getsockname()[1]
        return self

    def close(self) -> None:
        if self._server is not None:
            self._server.close()

    async def wait_closed(self) -> None:
        if self._server is not None:
            await self._server.wait_closed()
