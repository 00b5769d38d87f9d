"""/metrics (parsed by prometheus-client's own parser) and /healthz over real HTTP on loopback."""

from __future__ import annotations

import asyncio
import json
import socket
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from netutil import running_service
from prometheus_client.parser import text_string_to_metric_families
from websockets.asyncio.client import connect

from stream_filter.app.service import SyntheticSource
from stream_filter.synthetic import SyntheticPerformer

pytestmark = pytest.mark.timeout(60)


async def _get(svc, path: str) -> tuple[int, str, str]:  # type: ignore[no-untyped-def]
    host, port = svc.endpoints["http"]

    def fetch() -> tuple[int, str, str]:
        try:
            with urllib.request.urlopen(f"http://{host}:{port}{path}", timeout=5) as r:
                return r.status, r.headers.get("Content-Type", ""), r.read().decode()
        except urllib.error.HTTPError as e:
            return e.code, e.headers.get("Content-Type", ""), e.read().decode()

    return await asyncio.to_thread(fetch)


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def _value(samples: dict, name: str, **labels: str) -> float:  # type: ignore[type-arg]
    return samples[(name, tuple(sorted(labels.items())))]


async def _drain(ws) -> None:  # type: ignore[no-untyped-def]
    async for _ in ws:
        pass


async def test_metrics_parse_and_move_under_load() -> None:
    async with running_service("cartoony") as svc:
        status, ctype, _ = await _get(svc, "/metrics")
        assert status == 200 and ctype.startswith("text/plain")
        feed = asyncio.create_task(SyntheticSource(fps=120.0).run(svc.hub, time.monotonic))
        try:
            async with connect(f"ws://{svc.endpoints['http'][0]}:{svc.endpoints['http'][1]}/ws/subscribe") as ws:
                drain = asyncio.create_task(_drain(ws))  # a client that reads (so its close is prompt)
                await asyncio.sleep(1.0)
                first = _samples((await _get(svc, "/metrics"))[2])
                # bad input and a control command, then more load
                vmc_host, vmc_port = svc.endpoints["vmc_in"][0]
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    for _ in range(5):
                        s.sendto(b"\x00not osc", (vmc_host, vmc_port))
                svc.controller.handle("test", "here", {"op": "set", "params": {"exaggerate": {"amount": 1.5}}})
                await asyncio.sleep(1.0)
                second = _samples((await _get(svc, "/metrics"))[2])
                drain.cancel()
        finally:
            feed.cancel()
    p = {"performer": "synthetic"}
    for name in ("stream_filter_frames_in_total", "stream_filter_frames_out_total"):
        assert _value(second, name, **p) - _value(first, name, **p) >= 60, name  # ~120 in a second
    assert _value(second, "stream_filter_ws_subscribers", stream="styled") == 1
    assert _value(second, "stream_filter_ws_sent_total") > _value(first, "stream_filter_ws_sent_total")
    assert _value(second, "stream_filter_malformed_total", transport="vmc") == 5
    assert _value(first, "stream_filter_malformed_total", transport="vmc") == 0
    assert _value(second, "stream_filter_vmc_datagrams_total") == 5
    assert _value(second, "stream_filter_control_commands_total", surface="test", outcome="ok") == 1
    assert _value(second, "stream_filter_performer_state", performer="synthetic", state="streaming") == 1
    assert _value(second, "stream_filter_lookahead_seconds", **p) == pytest.approx(0.3, abs=0.01)
    # the latency histogram: cumulative buckets, a count that grows with the frames out
    n1 = _value(first, "stream_filter_latency_seconds_count", **p)
    n2 = _value(second, "stream_filter_latency_seconds_count", **p)
    assert n2 - n1 >= 60
    buckets = sorted((float(dict(k[1])["le"]), v) for k, v in second.items()
                     if k[0] == "stream_filter_latency_seconds_bucket" and dict(k[1])["performer"] == "synthetic")
    counts = [v for _, v in buckets]
    assert counts == sorted(counts) and buckets[-1] == (float("inf"), n2)
    assert _value(second, "stream_filter_latency_seconds_sum", **p) > 0


async def test_every_metric_is_documented() -> None:
    doc = (Path(__file__).resolve().parent.parent / "docs" / "CONTROL.md").read_text()
    async with running_service("neutral") as svc:
        svc.hub.ingest("p", "test", SyntheticPerformer(fps=60.0).frames(0, 1).frame(0), time.monotonic(), fps=60.0)
        text = (await _get(svc, "/metrics"))[2]
    names = {fam.name for fam in text_string_to_metric_families(text) if fam.name.startswith("stream_filter_")}
    assert len(names) > 15
    assert sorted(n for n in names if f"`{n}" not in doc) == []


async def test_healthz_is_ready_while_input_arrives_and_says_why_when_not() -> None:
    async with running_service("neutral", extra={"service": {"stale_ms": 300}}) as svc:
        status, _, body = await _get(svc, "/healthz")
        assert status == 503 and "no input" in json.loads(body)["reasons"][0]
        assert (await _get(svc, "/healthz?probe=live"))[0] == 200  # liveness: the process is fine
        feed = asyncio.create_task(SyntheticSource(fps=60.0).run(svc.hub, time.monotonic))
        try:
            deadline = time.monotonic() + 5
            while (status := (await _get(svc, "/healthz"))[0]) != 200 and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert status == 200
        finally:
            feed.cancel()
        deadline = time.monotonic() + 5  # past stale_ms with no input
        while (status := (await _get(svc, "/healthz"))[0]) != 503 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        status, _, body = await _get(svc, "/healthz")
        health = json.loads(body)
        assert status == 503 and not health["ready"]
        assert any("no input from performer synthetic for" in r for r in health["reasons"]), health
