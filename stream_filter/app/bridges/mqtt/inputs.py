"""What the MQTT bridge takes in for performers: their retained skeletons (discovery), their raw frames
(into the hub, for the performers this node owns) and their retained live config.

Performers are discovered from their retained ``skeleton`` topic, and retired only by a *retained* empty
message there — what clears the broker's copy (the bridge subscribes with retain-as-published, so that a
live clear keeps its flag). A non-retained empty message clears nothing on the broker, so it clears
nothing here either: anyone allowed to publish a skeleton could otherwise stop a performer whose source
still streams; it is counted (``skeleton_ignored``) and logged, rate-limited. A frame is decoded against the layout
of that skeleton, ordered by its ``seq`` (:class:`~stream_filter.epoch.Order`), and handed to the hub. A
config message is validated whole, applied, and answered on ``config/status``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import orjson

from protocols.mqtt.adapter import MqttLink
from protocols.mqtt.codec import Topics
from protocols.pose.codec import FrameMessage, Hello, decode_message, frame_from_message
from stream_filter import control
from stream_filter.epoch import RESTART_BACK_FRAMES, Order, Verdict
from stream_filter.errors import ConfigError, DecodeError
from stream_filter.hub import Hub
from stream_filter.logs import RateLimitedLog
from stream_filter.pose import Layout

__all__ = ["PerformerInputs"]


class PerformerInputs:
    """Skeletons, raw frames and config messages of MQTT performers.

    ``accepts(pid, now)``: whether raw frames of ``pid`` are this node's to process now;
    ``owner(pid)``: the member that owns ``pid`` (config answers come from it)."""

    def __init__(self, hub: Hub, controller: control.Controller, node: str, topics: Topics, link: MqttLink,
                 log: RateLimitedLog, clock: Callable[[], float], accepts: Callable[[str, float], bool],
                 owner: Callable[[str], str | None]) -> None:
        self.hub = hub
        self.controller = controller
        self.node = node
        self.topics = topics
        self.link = link
        self.log = log
        self.clock = clock
        self.accepts = accepts
        self.owner = owner
        self.hellos: dict[str, Hello] = {}  # performers discovered from their retained skeleton
        self.hellos_version = 0
        self.layouts: dict[str, tuple[Layout, bool]] = {}  # pid -> (layout, layout changed since last frame)
        self.order: dict[str, Order] = {}  # the seq order of each owned performer's raw stream
        self.malformed = 0
        self.skeleton_ignored = 0  # empty skeleton messages that were not retained: no clear, ignored
        self.published_skeletons: set[str] = set()  # performers this node announces (from other sources)

    def skeleton(self, pid: str, payload: bytes, retained: bool) -> None:
        """A message on ``pid``'s skeleton topic; ``retained``: its retain flag as published."""
        if not payload:
            if not retained:  # not a clear: the broker still holds the skeleton, and so do we
                self.skeleton_ignored += 1
                self.log.warn(f"mqtt {self.topics.skeleton(pid)}", "empty skeleton not retained",
                              "ignored: only a retained empty message retires a performer (it clears the "
                              "broker's skeleton too)")
                return
            if self.hellos.pop(pid, None) is not None:  # retained message cleared: the performer is retired
                self.hellos_version += 1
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
        if old is None:
            self.hellos_version += 1
        if old is None or old.skeleton.to_dict() != msg.skeleton.to_dict():
            self.layouts[pid] = (Layout(msg.skeleton), True)

    def raw(self, pid: str, payload: bytes) -> None:
        now = self.clock()
        got = self.layouts.get(pid)
        hello = self.hellos.get(pid)
        if got is None or hello is None or not self.accepts(pid, now):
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

    async def config(self, pid: str, payload: bytes) -> None:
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
