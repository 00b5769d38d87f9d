"""Broker credentials and TLS: a private Mosquitto with a password file (``mosquitto_passwd``), and one with
TLS and client certificates from a CA made here with the ``openssl`` CLI. A wrong password or an
untrusted certificate leaves the service running, retrying with backoff, logging rate-limited, saying
on /healthz that the broker is not connected — and the password is never logged or echoed."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import pwd
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from brokers import Broker, free_port
from netutil import running_service
from test_mqtt import RUN, Peer, _mqtt, _publish_take, eventually

from protocols.pose.codec import encode_hello
from stream_filter.app.replay import prepare
from stream_filter.config import load_config
from stream_filter.errors import ConfigError

pytestmark = pytest.mark.timeout(120)
PASSWORD = "s3cret-Pa55-for-the-test"
MOSQUITTO_PASSWD = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
OPENSSL = shutil.which("openssl") or "/usr/bin/openssl"


@pytest.fixture
def workdir() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="sf-mqtt-auth-"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _for_the_broker(d: Path) -> None:
    """Mosquitto started as root drops to its own user before it reads password and key files: give
    them to that user (still 0600); as anyone else it reads them as their owner."""
    if os.geteuid() != 0:
        return
    try:
        user = pwd.getpwnam("mosquitto")
    except KeyError:
        return
    for path in [d, *d.iterdir()]:
        os.chown(path, user.pw_uid, user.pw_gid)


def _broker(conf: str) -> Broker:
    b = Broker()
    b.conf.write_text(conf.format(port=b.port) + "set_tcp_nodelay true\npersistence false\n")
    return b


async def _get(svc: Any, path: str) -> tuple[int, dict[str, Any]]:
    host, port = svc.endpoints["http"]

    def fetch() -> tuple[int, dict[str, Any]]:
        try:
            with urllib.request.urlopen(f"http://{host}:{port}{path}", timeout=5) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())

    return await asyncio.to_thread(fetch)


async def _round_trip(peer: Peer, frames: Any, fps: float, svc: Any) -> None:
    """A performer's skeleton and frames in through ``peer``, styled frames back: the link works."""
    peer.publish("stream-filter/alice/skeleton", encode_hello("alice", frames.layout.skeleton, fps), retain=True, qos=1)
    await eventually(lambda: "alice" in svc.mqtt.owned, 10, "ownership")
    await _publish_take(peer, "alice", frames, fps, count=60)
    await eventually(lambda: len(peer.on("/alice/styled")) >= 50, 10, "styled frames back")


# -- configuration ---------------------------------------------------------------------------------------
def _error(extra: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as e:
        load_config(preset="neutral", extra={"mqtt": {"broker": "127.0.0.1:1", **extra}})
    return str(e.value)


def test_credential_and_tls_settings_are_validated_naming_the_key(workdir: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("STREAM_FILTER_MQTT_PASSWORD", raising=False)
    pem = workdir / "x.pem"
    pem.write_text("-----BEGIN CERTIFICATE-----\nAA==\n-----END CERTIFICATE-----\n")
    (workdir / "not.pem").write_text("hello\n")
    msg = _error({"password": PASSWORD})
    assert "mqtt.username" in msg and "a password is set" in msg and PASSWORD not in msg
    msg = _error({"username": "u", "password": 1234})
    assert "mqtt.password = '<hidden>'" in msg and "a string" in msg and "1234" not in msg
    msg = _error({"username": "u", "passwd": PASSWORD})  # a misspelt key
    assert "mqtt.passwd = '<hidden>'" in msg and "[mqtt] has" in msg and PASSWORD not in msg
    msg = _error({"tls": True, "ca_file": str(workdir / "missing.pem")})
    assert "mqtt.ca_file" in msg and "missing.pem" in msg and "no such file" in msg
    assert "no -----BEGIN line" in _error({"tls": True, "ca_file": str(workdir / "not.pem")})
    assert "a directory" in _error({"tls": True, "ca_file": str(workdir)})
    msg = _error({"tls": True, "cert_file": str(pem)})
    assert "mqtt.key_file" in msg and "mqtt.cert_file is set" in msg
    msg = _error({"ca_file": str(pem)})
    assert "mqtt.tls = False" in msg and "mqtt.ca_file is set" in msg
    msg = _error({"heartbeat_s": 1.0, "node_timeout_s": 1.5})
    assert "mqtt.node_timeout_s = 1.5" in msg and "twice mqtt.heartbeat_s" in msg
    ok = load_config(preset="neutral", extra={"mqtt": {"tls": True, "ca_file": str(pem), "tls_insecure": True}})
    assert ok.section("mqtt")["ca_file"] == str(pem)
    # the password from the environment wins, and check-config never prints it
    monkeypatch.setenv("STREAM_FILTER_MQTT_PASSWORD", PASSWORD)
    cfg = load_config(preset="neutral", extra={"mqtt": {"username": "u", "password": "from-the-file"}})
    assert cfg.section("mqtt")["password"] == PASSWORD
    assert "$STREAM_FILTER_MQTT_PASSWORD" in _error({})
    toml = workdir / "c.toml"
    toml.write_text('[mqtt]\nusername = "u"\n')
    exe = str(Path(sys.executable).parent / "stream-filter")
    out = subprocess.run([exe, "check-config", str(toml)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and PASSWORD not in out.stdout + out.stderr


# -- user name and password ----------------------------------------------------------------------------------
@pytest.fixture
def password_broker(workdir: Path) -> Iterator[Broker]:
    passwd = workdir / "passwd"
    subprocess.run([MOSQUITTO_PASSWD, "-b", "-c", str(passwd), "stream-filter", PASSWORD], check=True, timeout=30,
                   capture_output=True)
    passwd.chmod(0o600)
    _for_the_broker(workdir)
    with _broker(f"listener {{port}} 127.0.0.1\nallow_anonymous false\npassword_file {passwd}\n") as b:
        yield b


async def test_username_and_password_from_the_environment_connect_and_relay(
        password_broker: Broker, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    frames, _, fps = prepare(RUN)
    caplog.set_level(logging.DEBUG)
    monkeypatch.setenv("STREAM_FILTER_MQTT_PASSWORD", PASSWORD)
    peer = Peer(password_broker.port)
    peer.c.username_pw_set("stream-filter", PASSWORD)
    peer.start()
    try:
        async with running_service("neutral", sets=("chain=[]",),
                                   extra=_mqtt(password_broker.port, username="stream-filter")) as svc:
            await eventually(lambda: svc.mqtt.link.connected, 10, "the authenticated connection")  # type: ignore[union-attr]
            await _round_trip(peer, frames, fps, svc)
            assert svc.health()["mqtt"]["state"] == "online"
    finally:
        peer.stop()
    assert PASSWORD not in caplog.text


async def test_a_wrong_password_retries_with_backoff_logs_rate_limited_and_reports_unready(
        password_broker: Broker, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.delenv("STREAM_FILTER_MQTT_PASSWORD", raising=False)
    caplog.set_level(logging.DEBUG)
    wrong = "not-the-" + PASSWORD
    async with running_service("neutral", sets=("chain=[]",),
                               extra=_mqtt(password_broker.port, username="stream-filter", password=wrong)) as svc:
        assert svc.mqtt is not None
        t0 = time.monotonic()
        await eventually(lambda: svc.mqtt.link.stats.connect_failures >= 4, 10, "four refused attempts")  # type: ignore[union-attr]
        took = time.monotonic() - t0
        assert took >= 0.6, took  # 0.25, 0.5, 1 s apart at least: backoff, not a tight loop
        status, body = await _get(svc, "/healthz")
        assert status == 503 and body["mqtt"]["state"] == "offline"
        assert any("is not connected (offline)" in r for r in body["reasons"]), body["reasons"]
        st = svc.mqtt.describe()
        assert not st["connected"] and st["last_error"]
        assert PASSWORD not in json.dumps(body) + json.dumps(st)
        assert not svc.mqtt.link.connected
    lines = [r.getMessage() for r in caplog.records if "cannot connect" in r.getMessage()]
    assert 1 <= len(lines) <= 2, lines  # rate-limited: one line, and a summary after 5 s at most
    assert "mqtt.username and mqtt.password" in lines[0]
    assert wrong not in caplog.text and PASSWORD not in caplog.text
    print(f"\nwrong password: {st['connect_failures']} attempts in {took:.2f} s, {len(lines)} log line(s): {lines[0]}")


# -- TLS -------------------------------------------------------------------------------------------------------
def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run([OPENSSL, *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _make_pki(d: Path) -> dict[str, Path]:
    """A CA, a broker certificate for the name ``localhost`` only, and a client certificate (EC keys)."""
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=sf-test-ca",
             cwd=d)
    for name, ext in (("server", "subjectAltName=DNS:localhost"), ("client", "extendedKeyUsage=clientAuth")):
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN=sf-{name}", cwd=d)
        (d / f"{name}.ext").write_text(ext + "\n")
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d)
    return {k: d / v for k, v in {"ca": "ca.pem", "cert": "client.pem", "key": "client.key",
                                  "server_cert": "server.pem", "server_key": "server.key"}.items()}


@pytest.fixture
def tls_broker(workdir: Path) -> Iterator[tuple[Broker, int, dict[str, Path]]]:
    """A plain listener (for the test's peer) and a TLS one that requires a client certificate."""
    pki = _make_pki(workdir)
    _for_the_broker(workdir)
    tls_port = free_port()
    conf = (f"listener {{port}} 127.0.0.1\nallow_anonymous true\n"
            f"listener {tls_port} 127.0.0.1\ncafile {pki['ca']}\ncertfile {pki['server_cert']}\n"
            f"keyfile {pki['server_key']}\nrequire_certificate true\n")
    with _broker(conf) as b:
        yield b, tls_port, pki


TlsBroker = tuple[Broker, int, dict[str, Path]]


async def test_tls_with_a_client_certificate_connects_and_relays(tls_broker: TlsBroker) -> None:
    broker, tls_port, pki = tls_broker
    frames, _, fps = prepare(RUN)
    peer = Peer(broker.port).start()
    tls = {"tls": True, "ca_file": str(pki["ca"]), "cert_file": str(pki["cert"]), "key_file": str(pki["key"])}
    try:
        async with running_service("neutral", sets=("chain=[]",),
                                   extra=_mqtt(tls_port, broker=f"localhost:{tls_port}", **tls)) as svc:
            await eventually(lambda: svc.mqtt.link.connected, 10, "the TLS connection")  # type: ignore[union-attr]
            await _round_trip(peer, frames, fps, svc)
    finally:
        peer.stop()


@pytest.mark.parametrize("case", ["system CAs", "no client certificate", "name mismatch", "name mismatch, insecure"])
async def test_tls_refusals_keep_the_service_running_and_unready(
        tls_broker: TlsBroker, case: str, caplog: pytest.LogCaptureFixture) -> None:
    """The broker's certificate is not trusted (its CA is not the system's), the broker wants a client
    certificate we do not send, or the certificate names ``localhost`` and we dialled 127.0.0.1 — each
    refused and retried; ``tls_insecure`` skips only the name check."""
    _, tls_port, pki = tls_broker
    caplog.set_level(logging.WARNING)
    client = {"cert_file": str(pki["cert"]), "key_file": str(pki["key"])}
    settings: dict[str, Any] = {
        "system CAs": {"broker": f"localhost:{tls_port}", **client},
        "no client certificate": {"broker": f"localhost:{tls_port}", "ca_file": str(pki["ca"])},
        "name mismatch": {"ca_file": str(pki["ca"]), **client},
        "name mismatch, insecure": {"ca_file": str(pki["ca"]), "tls_insecure": True, **client},
    }[case]
    async with running_service("neutral", sets=("chain=[]",), extra=_mqtt(tls_port, tls=True, **settings)) as svc:
        assert svc.mqtt is not None
        if case.endswith("insecure"):
            await eventually(lambda: svc.mqtt.link.connected, 10, "the connection without the name check")  # type: ignore[union-attr]
            return
        await eventually(lambda: svc.mqtt.link.stats.connect_failures >= 3, 10, "three refused attempts")  # type: ignore[union-attr]
        status, body = await _get(svc, "/healthz")
        assert status == 503 and any("is not connected (offline)" in r for r in body["reasons"]), body["reasons"]
        assert not svc.mqtt.link.connected
        print(f"\n{case}: {svc.mqtt.link.stats.last_error}")
    assert "cannot connect" in caplog.text


# -- the ACLs docs/MQTT.md recommends -----------------------------------------------------------------------
DOCS = Path(__file__).resolve().parent.parent / "docs" / "MQTT.md"


def _documented_acl() -> str:
    text = DOCS.read_text()
    start = text.index("```acl\n") + len("```acl\n")
    return text[start:text.index("```", start)]


async def test_the_documented_acls_keep_membership_to_the_service(workdir: Path, caplog: pytest.LogCaptureFixture,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/MQTT.md's acl_file, run by Mosquitto: a capture app streams a performer and an engine gets it
    styled, an operator retunes it, but the capture app's phantom nodes (retained statuses, heartbeats)
    never reach the service."""
    frames, _, fps = prepare(RUN)
    passwd, acl = workdir / "passwd", workdir / "acl"
    acl.write_text(_documented_acl())
    for i, user in enumerate(("stream-filter", "capture", "operator", "engine")):
        subprocess.run([MOSQUITTO_PASSWD, "-b", *([] if i else ["-c"]), str(passwd), user, f"{user}-{PASSWORD}"],
                       check=True, timeout=30, capture_output=True)
    passwd.chmod(0o600)
    _for_the_broker(workdir)
    monkeypatch.setenv("STREAM_FILTER_MQTT_PASSWORD", f"stream-filter-{PASSWORD}")
    caplog.set_level(logging.WARNING)

    def client(user: str, topic: str = "nothing/#") -> Peer:
        p = Peer(broker.port, topic)
        p.c.username_pw_set(user, f"{user}-{PASSWORD}")
        return p.start()

    with _broker(f"listener {{port}} 127.0.0.1\nallow_anonymous false\npassword_file {passwd}\n"
                 f"acl_file {acl}\n") as broker:
        capture, operator, engine = client("capture"), client("operator", "stream-filter/#"), \
            client("engine", "stream-filter/#")
        try:
            async with running_service("neutral", sets=("chain=[]",),
                                       extra=_mqtt(broker.port, username="stream-filter")) as svc:
                assert svc.mqtt is not None
                await eventually(lambda: svc.mqtt.self_live(time.monotonic()), 10, "n1 a member")  # type: ignore[union-attr]
                for i in range(20):  # the capture app tries to be 20 nodes
                    capture.publish(f"stream-filter/nodes/ghost{i}/status",
                                    json.dumps({"v": 1, "node": f"ghost{i}", "state": "online"}).encode(), retain=True)
                    capture.publish(f"stream-filter/nodes/ghost{i}/heartbeat", json.dumps(
                        {"v": 1, "node": f"ghost{i}", "session": "x", "seq": 1, "t": 0.0}).encode())
                capture.publish("stream-filter/alice/skeleton", encode_hello("alice", frames.layout.skeleton, fps),
                                retain=True, qos=1)
                await eventually(lambda: "alice" in svc.mqtt.owned, 10, "ownership")  # type: ignore[union-attr]
                await _publish_take(capture, "alice", frames, fps, count=60)
                await eventually(lambda: len(engine.on("/alice/styled")) >= 50, 10, "the engine's styled frames")
                operator.publish("stream-filter/alice/config", b'{"op": "bypass", "on": true}', retain=True, qos=1)
                await eventually(lambda: operator.on("/alice/config/status"), 10, "the operator's answer")
                assert json.loads(operator.on("/alice/config/status")[-1][1])["ok"]
                assert svc.mqtt.members.nodes == {}, svc.mqtt.members.nodes  # no ghost got through
                assert svc.mqtt.online_nodes() == {"n1"}
                assert not operator.on("/alice/raw") and not engine.on("/alice/raw")  # not theirs to read
                assert operator.on("/nodes/n1/status") and not engine.on("/nodes/n1/status")
        finally:
            for p in (capture, operator, engine):
                p.stop()
    assert "send no heartbeat" not in caplog.text
