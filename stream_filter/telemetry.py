"""Prometheus ``/metrics`` through prometheus-client, one registry per service.

Counters the service already keeps (per performer, per listener, per sink) are read at scrape time by a
custom collector — nothing on the hot path increments a second copy. The one thing only a histogram can
give, the distribution of processing latency per performer, is a client ``Histogram`` observed as each
frame leaves (its children are cached per performer and removed when the performer goes).

Every counter ends in ``_total``; per-performer series carry a ``performer`` label and disappear with the
performer (a performer that comes back starts from zero: Prometheus reads that as a counter reset).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from .performer import Performer, State

if TYPE_CHECKING:
    from .service import Service

__all__ = ["Telemetry", "LATENCY_BUCKETS", "CONTENT_TYPE"]

CONTENT_TYPE = CONTENT_TYPE_LATEST
# processing latency (arrival to hand-off), on top of the look-ahead: sub-millisecond when healthy
LATENCY_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0)

_PERFORMER_COUNTERS = (
    ("frames_in", "Frames received"),
    ("frames_out", "Stylised frames sent on"),
    ("dropped", "Frames refused (bad values, overflow)"),
    ("malformed", "Undecodable input attributed to the performer"),
    ("late", "Out-of-order or duplicate frames dropped"),
    ("rebuilds", "Pipeline rebuilds (new skeleton, structural preset change)"),
    ("restarts", "New stream epochs (the sender restarted its clock)"),
)


class _ServiceCollector(Collector):
    def __init__(self, service: Service) -> None:
        self.service = service

    def collect(self) -> Iterator[Metric]:
        svc = self.service
        performers = list(svc.hub.performers.values())
        yield from self._performers(performers)
        yield from self._inputs(svc)
        yield from self._outputs(svc)
        yield from self._control(svc)
        errors = CounterMetricFamily("stream_filter_internal_errors", "Unexpected exceptions caught at a fault "
                                     "boundary (the performer or connection was reset)", labels=["component"])
        for component, n in sorted(svc.faults.counts.items()):
            errors.add_metric([component], n)
        yield errors
        up = GaugeMetricFamily("stream_filter_uptime_seconds", "Seconds since the service started")
        up.add_metric([], svc.clock() - svc.started_at)
        yield up

    def _performers(self, performers: list[Performer]) -> Iterator[Metric]:
        for name, doc in _PERFORMER_COUNTERS:
            fam = CounterMetricFamily(f"stream_filter_{name}", doc, labels=["performer"])
            for p in performers:
                fam.add_metric([p.pid], getattr(p.counters, name))
            yield fam
        state = GaugeMetricFamily("stream_filter_performer_state", "1 for the state each performer is in",
                                  labels=["performer", "state"])
        look = GaugeMetricFamily("stream_filter_lookahead_seconds", "Look-ahead of each performer's chain",
                                 labels=["performer"])
        fps = GaugeMetricFamily("stream_filter_input_fps", "Frame rate of each performer's input",
                                labels=["performer"])
        bypass = GaugeMetricFamily("stream_filter_bypass", "1 while a performer is bypassed (raw out)",
                                   labels=["performer"])
        for p in performers:
            for s in (State.WARMING, State.STREAMING, State.STALE):
                state.add_metric([p.pid, s.value], 1.0 if p.state is s else 0.0)
            look.add_metric([p.pid], p.lookahead_ms / 1000.0)
            fps.add_metric([p.pid], p.fps or 0.0)
            bypass.add_metric([p.pid], 1.0 if p.bypass else 0.0)
        yield from (state, look, fps, bypass)

    def _inputs(self, svc: Service) -> Iterator[Metric]:
        vmc = svc.vmc_source.stats()
        dg = CounterMetricFamily("stream_filter_vmc_datagrams", "VMC/OSC datagrams received")
        dg.add_metric([], vmc.get("received", 0))
        yield dg
        drop = CounterMetricFamily("stream_filter_vmc_dropped", "VMC/OSC datagrams dropped before decoding",
                                   labels=["reason"])
        for reason in ("overflow", "oversize", "flood", "refused"):
            drop.add_metric([reason], vmc.get(reason, 0))
        drop.add_metric(["reply_refused"], svc.vmc_sink.refused)  # Set/Period, Set/Req from non-targets
        yield drop
        bad = CounterMetricFamily("stream_filter_malformed", "Malformed input by transport (all sources)",
                                  labels=["transport"])
        bad.add_metric(["vmc"], vmc["malformed"] + vmc["rejected"])
        bad.add_metric(["ws"], svc.ingest.malformed)
        if svc.mqtt is not None:
            bad.add_metric(["mqtt"], svc.mqtt.malformed)
        if svc.osc_control is not None:
            bad.add_metric(["osc_control"], svc.osc_control.malformed)
        yield bad

    def _outputs(self, svc: Service) -> Iterator[Metric]:
        ws = svc.subscribers.stats()
        subs = GaugeMetricFamily("stream_filter_ws_subscribers", "Connected WebSocket subscribers",
                                 labels=["stream"])
        subs.add_metric(["styled"], ws["subscribers"])
        subs.add_metric(["raw"], ws["raw_subscribers"])
        yield subs
        for key, doc in (("sent", "Frames sent to WebSocket subscribers"),
                         ("skipped", "Frames a slow subscriber skipped (latest wins)"),
                         ("refused", "Subscriber connections refused (limit reached)")):
            fam = CounterMetricFamily(f"stream_filter_ws_{key}", doc)
            fam.add_metric([], ws[key])
            yield fam
        vmc = CounterMetricFamily("stream_filter_vmc_sent", "VMC/OSC datagrams sent")
        vmc.add_metric([], svc.vmc_sink.sender.sent)
        yield vmc
        if svc.mqtt is not None:
            st: dict[str, Any] = svc.mqtt.stats()
            conn = GaugeMetricFamily("stream_filter_mqtt_connected", "1 while connected to the broker")
            conn.add_metric([], 1.0 if st["connected"] else 0.0)
            yield conn
            pub = CounterMetricFamily("stream_filter_mqtt_published", "MQTT messages published")
            pub.add_metric([], st["published"])
            yield pub
            dropped = CounterMetricFamily("stream_filter_mqtt_dropped", "MQTT messages dropped: not published "
                                          "(offline, queue_full) or not taken in (inbound_full)", labels=["reason"])
            dropped.add_metric(["offline"], st["dropped_offline"])
            dropped.add_metric(["queue_full"], st["dropped_full"])
            dropped.add_metric(["inbound_full"], st["dropped_inbound"])
            yield dropped

    def _control(self, svc: Service) -> Iterator[Metric]:
        fam = CounterMetricFamily("stream_filter_control_commands", "Live-control commands by surface and outcome",
                                  labels=["surface", "outcome"])
        for (surface, outcome), n in sorted(svc.controller.stats.counts.items()):
            fam.add_metric([surface, outcome], n)
        yield fam
        refused = CounterMetricFamily("stream_filter_http_refused", "HTTP requests and WebSocket upgrades refused "
                                      "(foreign Host, duplicated header, wrong origin, no token)", labels=["reason"])
        for reason, n in sorted(svc.access.refused.items()):
            refused.add_metric([reason], n)
        yield refused


class Telemetry:
    """The service's registry: the collector above plus the latency histogram the hub feeds."""

    def __init__(self, service: Service) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(_ServiceCollector(service))
        self.latency = Histogram("stream_filter_latency_seconds",
                                 "Processing latency per frame (arrival to hand-off), excluding the look-ahead",
                                 ["performer"], registry=self.registry, buckets=LATENCY_BUCKETS)
        self._children: dict[str, Any] = {}
        service.hub.observe_latency = self.observe
        service.hub.on_gone.append(self.forget)

    def observe(self, pid: str, seconds: float) -> None:
        child = self._children.get(pid)
        if child is None:
            child = self._children[pid] = self.latency.labels(pid)
        child.observe(seconds)

    def forget(self, performer: Performer) -> None:
        if self._children.pop(performer.pid, None) is not None:
            self.latency.remove(performer.pid)

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
