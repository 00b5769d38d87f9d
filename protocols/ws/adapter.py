"""Thin asyncio adapter: one port serving WebSocket routes and plain HTTP endpoints (websockets 13+).

``routes`` maps a path to an ``async handler(connection, query)`` for WebSocket upgrades; ``http`` maps a
path to a function of the request returning ``(status, content_type, body[, headers])`` for plain GETs
(a path other than ``/`` ending in ``/`` is a prefix route). Anything else is 404.
``authorize(connection, request, query)`` guards the WebSocket routes: it returns ``None`` to let an
upgrade through, or ``(status, reason)`` to refuse it before any WebSocket exists. Compression is off
(per-message deflate costs more CPU per pose frame than it saves, PROTOCOLS.md §6) and ``max_size``
bounds any incoming message (1 MiB by default).
"""

from __future__ import annotations

import http
from collections.abc import Awaitable, Callable, Mapping
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

__all__ = ["HttpWsServer", "Query", "HttpHandler", "HttpResult", "WsHandler", "Authorize"]

Query = dict[str, list[str]]
WsHandler = Callable[[ServerConnection, Query], Awaitable[None]]
HttpResult = tuple[int, str, bytes] | tuple[int, str, bytes, Mapping[str, str]]
HttpHandler = Callable[[Request, Query], HttpResult]
Authorize = Callable[[ServerConnection, Request, Query], "tuple[int, str] | None"]


def _response(status: int, content_type: str, body: bytes, extra: Mapping[str, str] | None = None) -> Response:
    headers = Headers([("Content-Type", content_type), ("Content-Length", str(len(body))),
                       ("Cache-Control", "no-store")])
    for k, v in (extra or {}).items():
        headers[k] = v
    return Response(status, http.HTTPStatus(status).phrase, headers, body)


class HttpWsServer:
    def __init__(self, host: str, port: int, routes: Mapping[str, WsHandler], http_routes: Mapping[str, HttpHandler],
                 *, max_size: int = 1024 * 1024, authorize: Authorize | None = None) -> None:
        self.host = host
        self.port = port
        self.routes = dict(routes)
        self.http_routes = dict(http_routes)
        self.max_size = max_size
        self.authorize = authorize
        self._server: Server | None = None

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        parts = urlsplit(request.path)
        query = parse_qs(parts.query)
        path = parts.path
        if path in self.routes:
            refused = self.authorize(connection, request, query) if self.authorize is not None else None
            if refused is not None:
                return _response(refused[0], "text/plain; charset=utf-8", refused[1].encode() + b"\n")
            if "upgrade" not in request.headers.get("Connection", "").lower():
                return _response(426, "text/plain; charset=utf-8", b"this is a WebSocket endpoint\n",
                                 {"Upgrade": "websocket"})
            return None
        handler = self.http_routes.get(path)
        if handler is None:
            # a prefix route (static files) ends with "/"
            for prefix, h in self.http_routes.items():
                if len(prefix) > 1 and prefix.endswith("/") and path.startswith(prefix):
                    handler = h
                    break
        if handler is None:
            return _response(404, "text/plain; charset=utf-8", b"not found\n")
        result = handler(request, query)
        return _response(result[0], result[1], result[2], result[3] if len(result) == 4 else None)

    async def _handle(self, connection: ServerConnection) -> None:
        assert connection.request is not None
        parts = urlsplit(connection.request.path)
        handler = self.routes.get(parts.path)
        if handler is not None:
            await handler(connection, parse_qs(parts.query))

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

    @property
    def server(self) -> Any:
        return self._server
