"""VMC/OSC sources and sinks: UDP listeners → per-source decoders → per-performer frame assembly → hub;
hub → per-target encoders → UDP, honouring the receivers' ``Set/Period`` and ``Set/Req``."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocols.vmc import osc
from protocols.vmc.adapter import UdpListener, UdpSender
from protocols.vmc.codec import (
    PASS,
    SET_PERIOD,
    SET_REQ,
    EncoderOptions,
    FrameAssembler,
    VmcDecoder,
    VmcEncoder,
)

from ..errors import DecodeError
from ..hub import Hub
from ..logs import RateLimitedLog
from ..performer import Performer
from ..pose import Frame

__all__ = ["VmcSource", "VmcSink"]

Address = tuple[str, int]


class VmcSource:
    """Datagrams from the listeners become frames for the hub."""

    def __init__(self, hub: Hub, settings: dict[str, Any], log: RateLimitedLog, sink: VmcSink | None = None) -> None:
        self.hub = hub
        self.settings = settings
        self.log = log
        self.sink = sink
        self.listeners: list[UdpListener] = []
        self._decoders: OrderedDict[Address, VmcDecoder] = OrderedDict()
        self._assemblers: dict[str, FrameAssembler] = {}
        self.malformed = 0
        self.rejected = 0
        self.refused = 0  # datagrams from sources outside vmc.allow
        self.allow = set(settings.get("allow") or ())
        self.timeout_s = float(settings["frame_timeout_ms"]) / 1000.0
        self._pids: dict[tuple[int, Address], str] = {}

    async def start(self) -> None:
        s = self.settings
        for host, port in s["listen"]:
            lst = UdpListener(host, port, rcvbuf=s["rcvbuf"], max_packet=s["max_packet"], rate_limit=s["rate_limit"],
                              on_flood=self._flood)
            self.listeners.append(await lst.start())

    def _flood(self, addr: Address) -> None:
        self.log.warn(f"vmc {addr[0]}:{addr[1]}", "flood", f"over {self.settings['rate_limit']} datagrams/s; dropping")

    def pid_for(self, port: int, addr: Address) -> str:
        """The performer a datagram belongs to (remembered per listener and source: this runs per datagram)."""
        key = (port, addr)
        pid = self._pids.get(key)
        if pid is None:
            if len(self._pids) >= 4096:  # bounded under a spray of sources
                self._pids.clear()
            pid = self._pids[key] = self._pid_for(port, addr)
        return pid

    def _pid_for(self, port: int, addr: Address) -> str:
        names = self.settings["names"]
        if self.settings["performer_by"] == "address":
            key = f"{addr[0]}:{addr[1]}"
            return names.get(key) or names.get(addr[0]) or f"vmc-{addr[0]}-{addr[1]}"
        return names.get(str(port)) or f"vmc-{port}"

    async def run(self, listener: UdpListener) -> None:
        async for batch in listener:
            for addr, data, t in batch:
                self.handle(listener.port, addr, data, t)

    def _decoder(self, addr: Address) -> VmcDecoder:
        dec = self._decoders.get(addr)
        if dec is None:
            dec = self._decoders[addr] = VmcDecoder()
            if len(self._decoders) > 1024:  # bounded under a spray of sources
                self._decoders.popitem(last=False)
        return dec

    def handle(self, port: int, addr: Address, data: bytes, now: float) -> None:
        if self.allow and addr[0] not in self.allow:
            self.refused += 1
            self.log.warn(f"vmc {addr[0]}:{addr[1]}", "refused", "source not in vmc.allow; dropped")
            return
        pid = self.pid_for(port, addr)
        try:
            dg = self._decoder(addr).decode(data)
        except DecodeError as e:
            self.malformed += 1
            self.hub.count(pid, "malformed")
            self.log.warn(f"vmc {addr[0]}:{addr[1]}", "malformed datagram", str(e))
            return
        if dg.rejected:
            self.rejected += len(dg.rejected)
            self.hub.count(pid, "malformed", len(dg.rejected))
            self.log.warn(f"vmc {addr[0]}:{addr[1]}", "message dropped", dg.rejected[0][1])
        asm = self._assemblers.get(pid)
        if asm is None:
            asm = self._assemblers[pid] = FrameAssembler(self.timeout_s)
        if self.sink is not None and not dg.fast:
            for op in dg.ops:
                if op.kind == PASS:
                    self.sink.passthrough(pid, op.raw)
        late = asm.late
        for af in asm.feed(dg, now):
            self._ingest(pid, asm, af, now)
        if asm.late != late:
            self.hub.count(pid, "late", asm.late - late)
            self.log.warn(f"vmc {addr[0]}:{addr[1]}", "late frame", "/VMC/Ext/T did not advance; frame dropped")

    def _ingest(self, pid: str, asm: FrameAssembler, af: Any, now: float) -> None:
        self.hub.ingest(pid, "vmc", af.frame, now, new_layout=af.new_layout,
                        extras={"sent": af.sent, "wire_names": asm.wire_names, "curve_names": asm.curve_names,
                                "status": asm.status})

    def tick(self, now: float) -> None:
        for pid, asm in self._assemblers.items():
            for af in asm.poll(now):
                self._ingest(pid, asm, af, now)

    def close(self) -> None:
        for lst in self.listeners:
            lst.close()

    def stats(self) -> dict[str, int]:
        out = {"malformed": self.malformed, "rejected": self.rejected, "refused": self.refused}
        for lst in self.listeners:
            for k in ("received", "overflow", "oversize", "flood"):
                out[k] = out.get(k, 0) + int(getattr(lst.stats, k))
        return out


@dataclass
class _Target:
    encoder: VmcEncoder
    # Set/Period divisors: status, root, bone, blend, camera, devices (VMC protocol)
    period: list[int] = field(default_factory=lambda: [1, 1, 1, 1, 1, 1])
    count: int = 0
    last: tuple[Performer, Frame] | None = None


class VmcSink:
    """Stylised frames out as VMC to the configured targets."""

    name = "vmc"

    def __init__(self, settings: dict[str, Any], log: RateLimitedLog) -> None:
        self.settings = settings
        self.log = log
        self.default_targets: list[Address] = list(settings["targets"])
        self.routes: dict[str, list[Address]] = dict(settings["routes"])
        # sent from the local address each target is reached from (loopback for loopback), never the wildcard
        destinations = {a: "vmc.targets" for a in self.default_targets}
        for pid, addrs in self.routes.items():
            destinations.update({a: f"vmc.routes.{pid}" for a in addrs if a not in destinations})
        self.sender = UdpSender(self._reply, destinations=destinations)
        self._targets: dict[Address, _Target] = {}
        self.opts = EncoderOptions(settings["bundling"], settings["max_datagram"], settings["ok_every"])
        self.passed = 0
        self.refused = 0  # datagrams to the sender from hosts that are not targets: ignored

    async def start(self) -> None:
        await self.sender.start()
        for host, port in self.sender.unrouted:
            self.log.warn(f"vmc out {host}:{port}", "no route", "sending from the wildcard address until restarted")

    def targets_for(self, pid: str) -> list[Address]:
        return self.routes.get(pid, self.default_targets)

    def _target(self, addr: Address) -> _Target:
        t = self._targets.get(addr)
        if t is None:
            t = self._targets[addr] = _Target(VmcEncoder(self.opts))
        return t

    def hello(self, performer: Performer) -> None:
        pass

    def gone(self, performer: Performer) -> None:
        pass

    def frames(self, performer: Performer, frames: list[Frame]) -> None:
        targets = self.targets_for(performer.pid)
        if not targets:
            return
        ex = performer.extras
        for f in frames:
            sent = ex.get("sent")
            if sent is None or len(sent) != f.layout.n_joints:
                sent = ex["sent"] = np.ones(f.layout.n_joints, dtype=bool)
            names = ex.get("wire_names") or list(f.layout.skeleton.names)
            t_rel = f.time - (performer.started or 0.0)
            status = tuple(ex.get("status") or (1, 3, 0, 1))
            for addr in targets:
                self._send(self._target(addr), addr, performer, f, sent, names, t_rel, status, False)

    def _send(self, tg: _Target, addr: Address, performer: Performer, f: Frame, sent: Any, names: Any,
              t_rel: float, status: tuple[int, ...], force: bool) -> None:
        p = tg.period
        c = tg.count
        tg.count += 1
        dgs = tg.encoder.encode(
            f, sent, names, t_rel, status=status,
            bones=force or c % p[2] == 0, root=force or c % p[1] == 0, blends=force or c % p[3] == 0,
            force_ok=force or (p[0] > 1 and c % p[0] == 0),
        )
        for d in dgs:
            self.sender.send(d, addr)
        tg.last = (performer, f)

    def passthrough(self, pid: str, raw: bytes) -> None:
        """A message the filters do not own (camera, devices, /VMC/Thru/...), forwarded unchanged."""
        for addr in self.targets_for(pid):
            self.sender.send(raw, addr)
            self.passed += 1

    def _reply(self, data: bytes, addr: Address) -> None:
        """A receiver talking back: Set/Period divisors or a Set/Req resend — from a target's host only
        (anyone who can reach the sender's address could send one)."""
        senders = self.sender.destinations_of(addr)
        if not senders:
            self.refused += 1
            self.log.warn(f"vmc reply {addr[0]}:{addr[1]}", "refused", "not from a VMC target; ignored")
            return
        try:
            packet = osc.decode(data)
        except DecodeError as e:
            self.log.warn(f"vmc reply {addr[0]}:{addr[1]}", "malformed datagram", str(e))
            return
        for m in osc.iter_messages(packet.root):
            hits = [a for a in senders if a in self._targets]
            if m.address == SET_PERIOD and m.tags == "iiiiii":
                for a in hits:
                    self._targets[a].period = [max(1, int(x)) for x in m.args]
            elif m.address == SET_REQ:
                for a in hits:
                    tg = self._targets[a]
                    if tg.last is not None:
                        perf, f = tg.last
                        ex = perf.extras
                        self._send(tg, a, perf, f, ex["sent"], ex.get("wire_names") or list(f.layout.skeleton.names),
                                   f.time - (perf.started or 0.0), tuple(ex.get("status") or (1, 3, 0, 1)), True)

    def close(self) -> None:
        self.sender.close()
