"""The HTTP port against peers that do not play along: a Host that is not ours (DNS rebinding), duplicated
security headers, methods we do not serve, and raw malformed requests. Real sockets on 127.0.0.1 — raw
``socket`` for what no client library would send, the ``websockets`` client and ``http.client`` for the
rest — and the service's own log, which must never hold a traceback."""

from __future__ import annotations

import asyncio
import http.client
import json
import logging
import socket
from collections.abc import Iterator

import pytest
from netutil import running_service
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from stream_filter.config import load_config
from stream_filter.errors import ConfigError

pytestmark = pytest.mark.timeout(60)
TOKEN = "s3cret-Token-4-tests"
KEY = "dGhlIHNhbXBsZSBub25jZQ=="  # RFC 6455's sample Sec-WebSocket-Key


def exchange(port: int, request: bytes, timeout: float = 5.0) -> tuple[int | None, dict[str, list[str]], bytes]:
    """Send raw bytes, read the answer: ``(status or None when closed unanswered, headers, body)``. Reads
    to the end of the stream, except after a 101 (the WebSocket then stays open)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(request)
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        if not data:
            return None, {}, b""
        head, _, body = data.partition(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split(" ")[1])
        headers: dict[str, list[str]] = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers.setdefault(name.strip().lower(), []).append(value.strip())
        if status != 101:
            while chunk := s.recv(65536):
                body += chunk
        return status, headers, body


def get(port: int, path: str, host: str) -> int:
    """A GET through http.client, naming ``host`` in the Host header whatever the socket reaches."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        conn.putrequest("GET", path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", host)
        conn.endheaders()
        return conn.getresponse().status
    finally:
        conn.close()


def request(method: str, path: str, host: str | None, *extra: str, protocol: str = "HTTP/1.1") -> bytes:
    lines = [f"{method} {path} {protocol}"] + ([f"Host: {host}"] if host is not None else []) + list(extra)
    return ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")


def upgrade(path: str, host: str, *extra: str) -> bytes:
    return request("GET", path, host, "Connection: Upgrade", "Upgrade: websocket", f"Sec-WebSocket-Key: {KEY}",
                   "Sec-WebSocket-Version: 13", *extra)


@pytest.fixture
def service_log(caplog: pytest.LogCaptureFixture) -> Iterator[pytest.LogCaptureFixture]:
    """Everything logged at INFO and above, by us or by websockets."""
    caplog.set_level(logging.INFO)
    yield caplog


def assert_no_traceback(caplog: pytest.LogCaptureFixture) -> None:
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records if r.exc_info]
    assert "Traceback" not in caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text


def lines_of(caplog: pytest.LogCaptureFixture, kind: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if f": {kind}: " in r.getMessage()]


def test_the_host_header_is_parsed_strictly() -> None:
    from stream_filter.app.access import split_host

    assert split_host("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert split_host("LocalHost.") == ("localhost", None)
    assert split_host("[::1]:80") == ("::1", 80)
    assert split_host("[::ffff:127.0.0.1]") == ("127.0.0.1", None)
    for bad in ("", ":80", "::1", "[::1", "[::1]x", "[127.0.0.1]", "127.0.0.1:", "127.0.0.1:99999", "127.0.0.1:8a",
                "evil@127.0.0.1", "127.0.0.1/x", "a b", "127.0.0.1:+80"):
        assert split_host(bad) is None, bad


async def test_a_host_that_is_not_ours_is_refused_on_every_route(service_log: pytest.LogCaptureFixture) -> None:
    """DNS rebinding: a page at attacker.example whose name now points at 127.0.0.1 is same-origin with
    itself (Origin and Host agree), so the Origin check alone let it open /ws/control and switch bypass."""
    async with running_service("neutral") as svc:
        port = svc.endpoints["http"][1]
        evil = f"attacker.example:{port}"
        sock = socket.create_connection(("127.0.0.1", port))
        with pytest.raises(InvalidStatus) as e:
            async with connect(f"ws://{evil}/ws/control", sock=sock, origin=f"http://{evil}") as ws:  # type: ignore[arg-type]
                await ws.send(json.dumps({"id": 1, "op": "bypass", "on": True}))
                await asyncio.wait_for(ws.recv(), 5)
        assert e.value.response.status_code == 421
        assert svc.hub.global_bypass is False

        refused = 1
        for path in ("/", "/static/app.js", "/healthz", "/healthz?probe=live", "/metrics", "/api/session",
                     "/ws/subscribe", "/nowhere"):
            for host in (evil, "attacker.example", "127.evil.example", "127.0.0.1.evil.example.", "localhost.evil",
                         "0.0.0.0", f"0.0.0.0:{port}", "[::]", "[::1", "::1", "127.0.0.1:", "[127.0.0.1]"):
                assert await asyncio.to_thread(get, port, path, host) == 421, (path, host)
                refused += 1
        # no Host at all: HTTP/1.0, or an HTTP/1.1 request that left it out
        for proto in ("HTTP/1.0", "HTTP/1.1"):
            status, _, _ = await asyncio.to_thread(exchange, port, request("GET", "/metrics", None, protocol=proto))
            assert status == 421
            refused += 1
        # loopback by any spelling
        for host in (f"127.0.0.1:{port}", "127.0.0.1", "127.0.0.1.", "127.8.9.10", f"localhost:{port}", "LOCALHOST.",
                     f"[::1]:{port}", "[::ffff:127.0.0.1]"):
            assert await asyncio.to_thread(get, port, "/healthz?probe=live", host) == 200, host
        assert svc.access.refused["host"] == refused
        status, _, body = await asyncio.to_thread(exchange, port, request("GET", "/metrics", f"127.0.0.1:{port}"))
        assert status == 200
        assert f'stream_filter_http_refused_total{{reason="host"}} {refused}.0' in body.decode()
    assert_no_traceback(service_log)
    # one source host: one line, however many requests (each came from another port)
    assert len(lines_of(service_log, "misdirected")) == 1


async def test_names_in_http_hosts_and_the_address_connected_to_are_accepted() -> None:
    """Beyond loopback a service is reached by a name ([http] hosts) or by the IP address it listens on —
    an IP literal cannot be rebound, and the connection did arrive there."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.connect(("192.0.2.1", 9))  # routes only: nothing is sent
        lan = probe.getsockname()[0]
    except OSError:
        lan = ""
    finally:
        probe.close()
    extra = {"http": {"hosts": ["show.example"], "listen": "0.0.0.0:0", "token": TOKEN}}
    async with running_service("neutral", extra=extra) as svc:
        port = svc.endpoints["http"][1]
        for host in ("show.example", "Show.Example.:8443", f"127.0.0.1:{port}"):
            assert await asyncio.to_thread(get, port, "/healthz?probe=live", host) == 200, host
        for host in ("other.example", "show.example.evil", "sub.show.example", "192.0.2.99"):
            assert await asyncio.to_thread(get, port, "/healthz?probe=live", host) == 421, host
        if lan and lan != "127.0.0.1":
            def direct() -> int:  # Host: LAN:PORT, arriving at LAN
                conn = http.client.HTTPConnection(lan, port, timeout=5)
                try:
                    conn.request("GET", "/healthz?probe=live")
                    return conn.getresponse().status
                finally:
                    conn.close()

            assert await asyncio.to_thread(direct) == 200
            # the address connected to, not any address of this machine
            assert await asyncio.to_thread(get, port, "/healthz?probe=live", f"{lan}:{port}") == 421


def test_the_hosts_setting_takes_names_or_addresses_only() -> None:
    assert load_config(extra={"http": {"hosts": ["Show.Example.", "[2001:DB8::1]"]}}).section("http")["hosts"] == [
        "show.example", "2001:db8::1"]
    assert load_config(extra={"http": {"hosts": "show.example"}}).section("http")["hosts"] == ["show.example"]
    for bad in (["https://show.example"], ["show.example:8765"], ["*.example"], [""], [3], "a b"):
        with pytest.raises(ConfigError) as e:
            load_config(extra={"http": {"hosts": bad}})
        assert e.value.key == "http.hosts" and "host names or addresses" in str(e.value)


async def test_duplicated_security_headers_are_a_400_without_a_traceback(service_log: pytest.LogCaptureFixture) -> None:
    """websockets' Headers.get raises MultipleValuesError on a repeated header: it was a 500 and 1.2 KB of
    traceback per unauthenticated request."""
    async with running_service("neutral", extra={"http": {"token": TOKEN}}) as svc:
        port = svc.endpoints["http"][1]
        host = f"127.0.0.1:{port}"
        auth = f"Authorization: Bearer {TOKEN}"
        cases = [
            upgrade("/ws/control", host, f"Origin: http://{host}", "Origin: http://evil.example", auth),
            upgrade("/ws/control", host, auth, "Authorization: Bearer x"),
            upgrade("/ws/subscribe", host, f"Host: evil.example:{port}", auth),
            upgrade("/ws/control", host, f"Sec-WebSocket-Key: {KEY}", auth),
            upgrade("/ws/ingest", host, "Sec-WebSocket-Version: 13", auth),
            request("GET", "/api/session", host, auth, auth),
            request("GET", "/metrics", host, f"Host: {host}"),
        ]
        for raw in cases * 3:
            status, _, body = await asyncio.to_thread(exchange, port, raw)
            assert status == 400 and b"may appear only once" in body, raw
        assert svc.access.refused == {"header": 3 * len(cases), "host": 0, "origin": 0, "token": 0}
    assert_no_traceback(service_log)
    assert len(lines_of(service_log, "duplicated header")) == 1
    assert len(service_log.text) < 4000  # 21 refusals: a couple of lines, not 21 tracebacks
    assert TOKEN not in service_log.text


@pytest.mark.parametrize("token", ["", TOKEN])
async def test_malformed_requests_get_an_answer_or_a_close_never_a_traceback(
        token: str, service_log: pytest.LogCaptureFixture) -> None:
    async with running_service("neutral", extra={"http": {"token": token}}) as svc:
        port = svc.endpoints["http"][1]
        host = f"127.0.0.1:{port}"
        ws_ok = 401 if token else 101
        cases: list[tuple[bytes, set[int | None]]] = [
            (b"GARBAGE\r\n\r\n", {None}),  # websockets closes what it cannot parse
            (b"GET / HTTP/2.0\r\nHost: x\r\n\r\n", {None}),
            (b"GET /\xff HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", {None}),
            (b"GET / HTTP/1.1\r\nHost 127.0.0.1\r\n\r\n", {None}),
            (b"GET / HTTP/1.1\nHost: 127.0.0.1\n\n", {None}),
            (request("GET", "/", host, "Content-Length: 5") + b"hello", {None}),
            (request("GET", "/", host, "Transfer-Encoding: chunked") + b"0\r\n\r\n", {None}),
            (request("GET", "/" + "a" * 9000, host), {414}),
            (request("GET", "/", host, *[f"X-{i}: {i}" for i in range(200)]), {431}),
            (request("GET", "//[", host), {404}),  # urlsplit raised ValueError on this: a 500
            (request("GET", "//evil.example/ws/control", host), {404}),  # not /ws/control
            (request("GET", "http://evil.example/ws/control", host), {400}),  # absolute-form
            (request("GET", "/healthz?probe=%zz&&=&", host), {503}),
            (request("GET", "/static/../../etc/passwd", host), {404}),
            (upgrade("/ws/control", host, "Origin: http://["), {403}),  # urlsplit raised ValueError: a 500
            (upgrade("/ws/control", host, "Origin: null"), {403}),
            (upgrade("/ws/control", host, "Authorization: Bearer \xe9\xff"), {ws_ok}),
            (upgrade("/ws/control?token=%ff%00", host), {ws_ok}),
            (upgrade("/ws/control", host, "Connection: keep-alive"), {ws_ok}),  # a second Connection is allowed
            (upgrade("/ws/control", host, "Sec-WebSocket-Extensions: ;;;=="), {ws_ok}),
            (upgrade("/ws/control", host, "Sec-WebSocket-Version: 8").replace(b"Version: 13\r\n", b""), {400, 401}),
            (upgrade("/ws/control", host).replace(f"Sec-WebSocket-Key: {KEY}\r\n".encode(), b""), {400, 401}),
            (upgrade("/ws/control", host).replace(b"HTTP/1.1", b"HTTP/1.0"), {505, 401}),
        ]
        for raw, allowed in cases:
            status, _, _ = await asyncio.to_thread(exchange, port, raw)
            assert status in allowed, (raw[:80], status)
    assert_no_traceback(service_log)


async def test_only_get_and_head_are_served(service_log: pytest.LogCaptureFixture) -> None:
    """DELETE, TRACE, PATCH were answered like GET — on /ws/control too."""
    async with running_service("neutral") as svc:
        port = svc.endpoints["http"][1]
        host = f"127.0.0.1:{port}"
        for method in ("DELETE", "TRACE", "PATCH", "POST", "PUT", "OPTIONS", "CONNECT", "BREW"):
            for path in ("/", "/metrics", "/healthz?probe=live", "/api/session", "/static/app.js", "/ws/control",
                         "/nowhere", "*"):
                status, headers, _ = await asyncio.to_thread(exchange, port, request(method, path, host))
                assert status == 405 and headers["allow"] == ["GET, HEAD"], (method, path, status)
        status, _, _ = await asyncio.to_thread(exchange, port, upgrade("/ws/control", host).replace(b"GET", b"PATCH"))
        assert status == 405
        # HEAD: GET's headers, Content-Length included, and no body
        for path in ("/", "/metrics", "/healthz?probe=live"):
            get_status, get_headers, get_body = await asyncio.to_thread(exchange, port, request("GET", path, host))
            status, headers, body = await asyncio.to_thread(exchange, port, request("HEAD", path, host))
            assert status == get_status == 200 and body == b"" and get_body
            assert headers["content-type"] == get_headers["content-type"]
            if path == "/":  # the page does not change between two requests (metrics and health do)
                assert headers["content-length"] == [str(len(get_body))]
        status, headers, body = await asyncio.to_thread(exchange, port, upgrade("/ws/control", host).replace(
            b"GET", b"HEAD"))
        assert status == 426 and body == b""  # HEAD never upgrades
        # and GET still does
        async with connect(f"ws://{host}/ws/control") as ws:
            await ws.send(json.dumps({"id": 1, "op": "list"}))
            assert json.loads(await asyncio.wait_for(ws.recv(), 5))["ok"]
    assert_no_traceback(service_log)
