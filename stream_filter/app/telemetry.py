"""Prometheus ``/metrics`` through prometheus-client, one registry per service.

Counters the service already keeps (per performer, per listener, per sink) are read at scrape time by a
custom collector — nothing on the hot path increments a second copy. The collector knows the performers
and a set of named *stats providers* (each with ``stats() -> Mapping[str, int]``: the VMC listeners and
sender, WebSocket ingest and subscribers, MQTT, OSC control, the controller, access, the fault
boundaries), and :data:`FAMILIES` says which of their counters is which metric — never the service's
insides. The one thing only a histogram can
give, the distribution of processing latency per performer, is a client ``Histogram`` observed as each
frame leaves (its children are cached per performer and removed when the performer goes).

Every counter ends in ``_total``; per-performer series carry a ``performer`` label and disappear with the
performer (a performer that comes back starts from zero: Prometheus reads that as a counter reset).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any, Protocol

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from stream_filter.performer import Performer, State

__all__ = ["Telemetry", "StatsProvider", "FAMILIES", "LATENCY_BUCKETS", "CONTENT_TYPE"]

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
    ("nonfinite", "Output joint values that were not a pose (not finite, not a unit quaternion) and went out "
                  "as the input's"),
)


class StatsProvider(Protocol):
    """Anything that keeps counters: ``stats()`` returns them by name, read at scrape time."""

    def stats(self) -> Mapping[str, int]: ...


Samples = Callable[[Mapping[str, int]], Iterable[tuple[Sequence[str], float]]]


def _one(key: str) -> Samples:
    return lambda s: [((), s.get(key, 0))]


def _each(keys: Sequence[str]) -> Samples:
    """One sample per key, labelled by the key."""
    return lambda s: [((k,), s.get(k, 0)) for k in keys]


def _all(s: Mapping[str, int]) -> Iterable[tuple[Sequence[str], float]]:
    """One sample per key whatever the keys are; ``a:b`` keys carry two labels."""
    return [(tuple(k.split(":")), v) for k, v in sorted(s.items())]


#: (provider, family, type, help, labels, samples): every family read from a provider's stats()
FAMILIES: tuple[tuple[str, str, str, str, tuple[str, ...], Samples], ...] = (
    ("vmc_in", "stream_filter_vmc_datagrams", "counter", "VMC/OSC datagrams received", (), _one("received")),
    ("vmc_in", "stream_filter_vmc_dropped", "counter", "VMC/OSC datagrams dropped before decoding", ("reason",),
     _each(("overflow", "oversize", "flood", "refused", "share", "costly"))),
    ("vmc_out", "stream_filter_vmc_dropped", "counter", "", ("reason",),
     lambda s: [(("reply_refused",), s.get("reply_refused", 0))]),  # Set/Period, Set/Req from non-targets
    ("vmc_out", "stream_filter_vmc_sent", "counter", "VMC/OSC datagrams sent", (), _one("sent")),
    ("ws_subscribers", "stream_filter_ws_subscribers", "gauge", "Connected WebSocket subscribers", ("stream",),
     lambda s: [(("styled",), s.get("subscribers", 0)), (("raw",), s.get("raw_subscribers", 0))]),
    ("ws_subscribers", "stream_filter_ws_sent", "counter", "Frames sent to WebSocket subscribers", (), _one("sent")),
    ("ws_subscribers", "stream_filter_ws_skipped", "counter", "Frames a slow subscriber skipped (latest wins)", (),
     _one("skipped")),
    ("ws_subscribers", "stream_filter_ws_refused", "counter", "Subscriber connections refused (limit reached)", (),
     _one("refused")),
    ("mqtt", "stream_filter_mqtt_connected", "gauge", "1 while connected to the broker", (), _one("connected")),
    ("mqtt", "stream_filter_mqtt_published", "counter", "MQTT messages published", (), _one("published")),
    ("mqtt", "stream_filter_mqtt_dropped", "counter", "MQTT messages dropped: not published (offline, queue_full) "
     "or not taken in (inbound_full)", ("reason",),
     lambda s: [(("offline",), s.get("dropped_offline", 0)), (("queue_full",), s.get("dropped_full", 0)),
                (("inbound_full",), s.get("dropped_inbound", 0))]),
    ("control", "stream_filter_control_commands", "counter", "Live-control commands by surface and outcome",
     ("surface", "outcome"), _all),
    ("access", "stream_filter_http_refused", "counter", "HTTP requests and WebSocket upgrades refused (foreign "
     "Host, duplicated header, wrong origin, no token)", ("reason",), _all),
    ("recorder", "stream_filter_recording", "gauge", "Takes being recorded now", (), _one("recording")),
    ("recorder", "stream_filter_record_takes", "counter", "Takes recorded, by outcome (incomplete: frames "
     "missing, a disk error or the writer fell behind)", ("outcome",),
     lambda s: [(("complete",), s.get("takes_complete", 0)), (("incomplete",), s.get("takes_incomplete", 0))]),
    ("recorder", "stream_filter_record_frames", "counter", "Frames handed to the take writer", ("stream",),
     lambda s: [(("raw",), s.get("frames_raw", 0)), (("styled",), s.get("frames_styled", 0))]),
    ("recorder", "stream_filter_record_dropped", "counter", "Frames that could not be queued for the take "
     "writer (the disk fell behind)", (), _one("frames_dropped")),
    ("recorder", "stream_filter_record_errors", "counter", "Recording errors by kind (disk_full, permission, "
     "read_only, missing_folder, file_too_large, queue_full, io, writer)", ("kind",),
     lambda s: [((k.split(":", 1)[1],), v) for k, v in sorted(s.items()) if k.startswith("error:")]),
    ("recorder", "stream_filter_shows_saved", "counter", "Show files saved", (), _one("shows_saved")),
    ("faults", "stream_filter_internal_errors", "counter", "Unexpected exceptions caught at a fault boundary (the "
     "performer or connection was reset)", ("component",), _all),
)

#: malformed input by transport: the ``malformed`` counter (plus ``rejected`` messages) of each source
MALFORMED: tuple[tuple[str, str], ...] = (("vmc_in", "vmc"), ("ws_ingest", "ws"), ("mqtt", "mqtt"),
                                          ("osc_control", "osc_control"))


class _Collector(Collector):
    """Reads the performers and the named stats providers at scrape time (nothing else of the service)."""

    def __init__(self, providers: Mapping[str, StatsProvider], performers: Callable[[], Iterable[Performer]],
                 uptime: Callable[[], float]) -> None:
        self.providers = providers
        self.performers = performers
        self.uptime = uptime

    def collect(self) -> Iterator[Metric]:
        yield from self._performers(list(self.performers()))
        stats = {name: p.stats() for name, p in self.providers.items()}
        families: dict[str, CounterMetricFamily | GaugeMetricFamily] = {}
        for provider, name, kind, doc, labels, samples in FAMILIES:
            if provider not in stats:
                continue
            fam = families.get(name)
            if fam is None:
                fam = families[name] = (CounterMetricFamily(name, doc, labels=list(labels)) if kind == "counter"
                                        else GaugeMetricFamily(name, doc, labels=list(labels)))
            for values, v in samples(stats[provider]):
                fam.add_metric(list(values), v)
        yield from families.values()
        bad = CounterMetricFamily("stream_filter_malformed", "Malformed input by transport (all sources)",
                                  labels=["transport"])
        for provider, transport in MALFORMED:
            if provider in stats:
                bad.add_metric([transport], stats[provider].get("malformed", 0) + stats[provider].get("rejected", 0))
        yield bad
        up = GaugeMetricFamily("stream_filter_uptime_seconds", "Seconds since the service started")
        up.add_metric([], self.uptime())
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
            for st in (State.WARMING, State.STREAMING, State.STALE):
                state.add_metric([p.pid, st.value], 1.0 if p.state is st else 0.0)
            look.add_metric([p.pid], p.lookahead_ms / 1000.0)
            fps.add_metric([p.pid], p.fps or 0.0)
            bypass.add_metric([p.pid], 1.0 if p.bypass else 0.0)
        yield from (state, look, fps, bypass)


class Telemetry:
    """The service's registry: the collector above plus the latency histogram. The service wires it: the
    hub's ``observe_latency`` is :meth:`observe`, its ``on_gone`` calls :meth:`forget`."""

    def __init__(self, providers: Mapping[str, StatsProvider], performers: Callable[[], Iterable[Performer]],
                 uptime: Callable[[], float]) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(_Collector(providers, performers, uptime))
        self.latency = Histogram("stream_filter_latency_seconds",
                                 "Processing latency per frame (arrival to hand-off), excluding the look-ahead",
                                 ["performer"], registry=self.registry, buckets=LATENCY_BUCKETS)
        self._children: dict[str, Any] = {}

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
