"""MQTT: raw frames in, styled frames out, live config, and scale-out across instances by ownership.

Theory of operation
-------------------
Every instance announces itself on ``<prefix>/nodes/<id>/status`` (retained ``online``; its Last Will,
also retained, says ``offline``) and watches every node's status, so all instances know the same set of
online nodes. Performers are discovered from their retained ``skeleton`` topic. Each performer is
*owned* by exactly one online node — the rendezvous (highest-random-weight) hash winner — and only its
owner subscribes to ``<prefix>/<performer>/raw``: all frames of a performer reach one instance, in
order, which is what stateful look-ahead filters need (a shared subscription would deal consecutive
frames of one performer to different instances). When a node's Last Will arrives, the survivors recompute
and the performers it owned move to them; their pipelines warm up before emitting. When a node joins,
it waits ``settle_s`` before taking its share, while the others drop theirs at once — a short gap
rather than two instances emitting the same performer.

Output is one message per performer-frame on ``<prefix>/<performer>/styled`` (QoS 0, message expiry
``expiry_s``, user property ``node`` = the emitting instance). While the broker is away, frames for it
are dropped and counted; the other inputs and outputs carry on.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import time
from collections.abc import Callable
from typing import Any

import orjson

from protocols.mqtt.adapter import MqttLink, publish_properties
from protocols.mqtt.codec import Topics, parse_status, rendezvous_owner, status_payload, valid_level
from protocols.ws.codec import (
    FrameMessage,
    Hello,
    decode_message,
    encode_frame_binary,
    encode_frame_json,
    encode_hello,
    frame_from_message,
)

from .. import control
from ..epoch import RESTART_BACK_FRAMES, Order, Verdict
from ..errors import ConfigError, DecodeError
from ..hub import Hub
from ..logs import RateLimitedLog
from ..performer import Performer
from ..pose import Frame, Layout

__all__ = ["MqttBridge", "default_node_id"]


def default_node_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}"


class MqttBridge:
    name = "mqtt"

    def __init__(self, hub: Hub, settings: dict[str, Any], log: RateLimitedLog,
                 clock: Callable[[], float] = time.monotonic, controller: control.Controller | None = None) -> None:
        self.hub = hub
        self.controller = controller or control.Controller(hub)
        self.settings = settings
        self.log = log
        self.clock = clock
        self.node = settings["node_id"] or default_node_id()
        if not valid_level(self.node):
            raise ConfigError("mqtt.node_id", self.node, "a topic level: no '/', '+', '#'")
        self.topics = Topics(settings["prefix"])
        host, port = settings["broker"]
        self.link = MqttLink(host, port, f"stream-filter-{self.node}",
                             will=(self.topics.node_status(self.node), status_payload(self.node, "offline")),
                             keepalive=settings["keepalive"], max_queue=settings["max_queue"])
        self.link.on_connect.append(self._announce)
        self.props = publish_properties(settings["expiry_s"], {"node": self.node})
        self.nodes: dict[str, bool] = {}  # node id -> online (from retained status topics)
        self.hellos: dict[str, Hello] = {}  # performers discovered from their retained skeleton
        self.layouts: dict[str, tuple[Layout, bool]] = {}  # pid -> (layout, layout changed since last frame)
        self.owned: set[str] = set()
        self.joined_at: float | None = None
        self.order: dict[str, Order] = {}  # the seq order of each owned performer's raw stream
        self.malformed = 0
        self.published_skeletons: set[str] = set()
        self._lock = asyncio.Lock()
        self._closing = False

    # -- membership and ownership ---------------------------------------------------------------------
    def online_nodes(self) -> set[str]:
        return {n for n, up in self.nodes.items() if up} | {self.node}

    def owner(self, pid: str) -> str | None:
        return rendezvous_owner(pid, self.online_nodes())

    def _announce(self) -> list[tuple[str, bytes, bool]]:
        """What to say on every (re)connect: our status, and the skeletons of the performers we emit that
        did not come from MQTT (a restarted broker without persistence has forgotten them)."""
        self.joined_at = self.clock()
        out = [(self.topics.node_status(self.node), self._status(), True)]
        if self.settings["output"]:
            for p in self.hub.performers.values():
                msg = self._hello_payload(p)
                if msg is not None:
                    out.append((self.topics.skeleton(p.pid), msg, True))
        return out

    def _hello_payload(self, p: Performer) -> bytes | None:
        if p.layout is None or p.source == "mqtt" or not valid_level(p.pid):
            return None
        self.published_skeletons.add(p.pid)
        return encode_hello(p.pid, p.layout.skeleton, p.fps, p.lookahead_ms)

    def _status(self) -> bytes:
        return status_payload(self.node, "online", self.owned, lookahead_ms=self.hub.config.chain.total_lookahead_ms())

    async def rebalance(self) -> None:
        """Take the performers this node owns now, drop the others (one rebalance at a time)."""
        if not self.settings["input"] or self._closing:
            return
        async with self._lock:
            if not self._closing:
                await self._rebalance()

    async def _rebalance(self) -> None:
        settled = self.joined_at is not None and self.clock() - self.joined_at >= self.settings["settle_s"]
        want = {p for p in self.hellos if self.owner(p) == self.node} if settled else set()
        for pid in sorted(want - self.owned):
            await self.link.subscribe(self.topics.raw(pid))
            self.order.pop(pid, None)
        for pid in sorted(self.owned - want):
            await self.link.unsubscribe(self.topics.raw(pid))
        if want != self.owned:
            self.owned = want
            await self.link.publish_now(self.topics.node_status(self.node), self._status())

    # -- incoming ------------------------------------------------------------------------------------------
    async def run(self) -> None:
        for t in (self.topics.all_nodes, self.topics.all_skeletons, self.topics.all_configs):
            await self.link.subscribe(t)
        ticker = asyncio.create_task(self._periodic(), name="mqtt-rebalance")
        try:
            async for m in self.link.messages():
                try:
                    payload = m.payload if isinstance(m.payload, (bytes, bytearray)) else str(m.payload or "").encode()
                    await self._handle(str(m.topic), bytes(payload))
                except Exception as e:  # the fault boundary: this message is lost, nothing else
                    self.hub.faults.record("mqtt", e, str(m.topic)[:200])
        finally:
            ticker.cancel()

    async def _periodic(self) -> None:
        while True:
            await asyncio.sleep(0.25)
            if self.link.connected:
                await self.rebalance()

    async def _handle(self, topic: str, payload: bytes) -> None:
        parsed = self.topics.parse(topic)
        if parsed is None:
            return
        who, kind = parsed
        if who.startswith("node:"):
            node = who[5:]
            if node == self.node:
                return
            try:
                status = parse_status(payload) if payload else {"state": "offline"}
            except DecodeError as e:
                self.log.warn(f"mqtt {topic}", "bad status", str(e))
                return
            up = status["state"] == "online"
            if self.nodes.get(node) != up:
                self.nodes[node] = up
                await self.rebalance()
            return
        if kind == "raw":
            self._raw(who, payload)
        elif kind == "skeleton":
            self._skeleton(who, payload)
            await self.rebalance()
        elif kind == "config":
            await self._config(who, payload)

    def _skeleton(self, pid: str, payload: bytes) -> None:
        if not payload:
            self.hellos.pop(pid, None)  # retained message cleared: the performer is retired
            return
        try:
            msg = decode_message(payload)
            if not isinstance(msg, Hello) or msg.performer != pid:
                raise DecodeError("the skeleton topic carries the performer's hello", 0)
        except DecodeError as e:
            self.malformed += 1
            self.log.warn(f"mqtt {self.topics.skeleton(pid)}", "bad skeleton", str(e))
            return
        if pid in self.published_skeletons:
            return  # our own announcement of a performer from another source
        old = self.hellos.get(pid)
        self.hellos[pid] = msg
        if old is None or old.skeleton.to_dict() != msg.skeleton.to_dict():
            self.layouts[pid] = (Layout(msg.skeleton), True)

    def _raw(self, pid: str, payload: bytes) -> None:
        now = self.clock()
        got = self.layouts.get(pid)
        hello = self.hellos.get(pid)
        if got is None or hello is None or pid not in self.owned:
            return
        layout, changed = got
        try:
            msg = decode_message(payload, layout.n_joints, layout.n_curves)
            if not isinstance(msg, FrameMessage):
                raise DecodeError("raw topics carry frames (the hello goes to the skeleton topic)", 0)
            if msg.performer != pid:
                raise DecodeError(f"frame for {msg.performer!r} on {pid!r}'s topic", 0)
            frame = frame_from_message(msg, layout)
        except DecodeError as e:
            self.malformed += 1
            self.hub.count(pid, "malformed")
            self.log.warn(f"mqtt {self.topics.raw(pid)}", "malformed frame", str(e))
            return
        order = self.order.get(pid)
        if order is None:
            order = self.order[pid] = Order(RESTART_BACK_FRAMES, self.hub.stale_s)
        verdict = order.check(msg.seq, now)
        if verdict is Verdict.LATE:
            self.hub.count(pid, "late")
            return
        self.layouts[pid] = (layout, False)
        self.hub.ingest(pid, "mqtt", frame, now, new_layout=changed, fps=hello.fps, seq=msg.seq,
                        restart=verdict is Verdict.RESTART)

    async def _config(self, pid: str, payload: bytes) -> None:
        """A retained config message: validated whole, applied, answered on config/status."""
        if not payload:
            return
        reply: dict[str, Any]
        counted = False  # the controller counts and logs what it executes itself
        reason = ""
        try:
            cmd = control.parse_command(orjson.loads(payload))
            if cmd.op in ("list", "describe"):
                raise control.CommandError(f"config messages change things; {cmd.op!r} is for /ws/control")
            cmd = control.Command(cmd.op, pid, cmd.params, cmd.name, cmd.on)
            if pid in self.hub.performers:
                counted = True
                result = self.controller.run("mqtt", pid, cmd)
            elif cmd.op == "set" and cmd.params is not None:
                # not here (yet): check it against the configured chain, keep it for when it arrives
                clean = self.hub.set_pending(pid, cmd.params)
                self.controller.stats.add("mqtt", "ok")
                result = {"applied": clean, "performers": [], "pending": True}
            else:
                raise control.CommandError(f"performer {pid!r} is not streaming on this instance")
            reply = {"v": 1, "ok": True, "node": self.node, **result}
        except (ValueError, orjson.JSONDecodeError) as e:
            reason = f"not JSON: {e}"
        except (ConfigError, control.CommandError) as e:
            reason = str(e)
        if reason:
            if not counted:
                self.controller.reject("mqtt", pid, reason)
            reply = {"v": 1, "ok": False, "node": self.node, "reason": reason}
        owner = self.owner(pid)
        if owner == self.node or (pid in self.hub.performers) or owner is None:
            await self.link.publish_now(self.topics.config_status(pid), orjson.dumps(reply))

    # -- the sink ----------------------------------------------------------------------------------------------
    def hello(self, performer: Performer) -> None:
        msg = self._hello_payload(performer) if self.settings["output"] else None
        if msg is not None:  # offline now: _announce says it on connect
            self.link.publish_nowait(self.topics.skeleton(performer.pid), msg, qos=0, retain=True)

    def frames(self, performer: Performer, frames: list[Frame], seqs: list[int]) -> None:
        if not self.settings["output"] or not frames or not valid_level(performer.pid):
            return
        topic = self.topics.styled(performer.pid)
        binary = self.settings["format"] == "binary"
        for f, seq in zip(frames, seqs, strict=True):
            payload = (encode_frame_binary(performer.pid, seq, f) if binary
                       else encode_frame_json(performer.pid, seq, f))
            self.link.publish_nowait(topic, payload, qos=self.settings["qos"], properties=self.props)

    def gone(self, performer: Performer) -> None:
        pass

    def reset(self, performer: Performer) -> None:
        pass  # nothing is held per performer on the way out

    async def goodbye(self) -> None:
        """A clean stop: say offline ourselves (a clean disconnect does not fire the Last Will). No
        subscription change is left in flight (a SUBACK for a cancelled call upsets the client)."""
        self._closing = True
        async with self._lock:
            pass
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self.link.publish_now(self.topics.node_status(self.node),
                                                         status_payload(self.node, "offline")), 2.0)
        self.link.stop()

    def stats(self) -> dict[str, Any]:
        st = self.link.stats
        return {"connected": self.link.connected, "node": self.node, "owned": sorted(self.owned),
                "nodes_online": sorted(self.online_nodes()), "published": st.published,
                "dropped_offline": st.dropped_offline, "dropped_full": st.dropped_full,
                "dropped_inbound": st.dropped_inbound,
                "connects": st.connects, "disconnects": st.disconnects, "malformed": self.malformed}
