"""The raw-topic subscriptions of the MQTT bridge, kept in line with what ownership wants — in a task of
their own, one change at a time, so that neither the clock nor message handling waits on the broker's
answers. A kick during a change runs another one after it."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

from protocols.mqtt.adapter import MqttLink
from protocols.mqtt.codec import Topics

__all__ = ["RawSubscriptions", "retrieve"]


def retrieve(task: asyncio.Task[Any]) -> None:
    if not task.cancelled():
        task.exception()


class RawSubscriptions:
    """``rebalance()`` (a coroutine of the bridge) runs soon after each :meth:`kick`, under :attr:`lock`,
    while the link is up; :meth:`sync` is what it calls to subscribe and unsubscribe."""

    def __init__(self, link: MqttLink, topics: Topics, rebalance: Callable[[], Awaitable[None]],
                 enabled: bool) -> None:
        self.link = link
        self.topics = topics
        self._rebalance = rebalance
        self.enabled = enabled
        self.subscribed: set[str] = set()  # performers whose raw topic this node is subscribed to
        self.lock = asyncio.Lock()
        self.closing = False
        self._task: asyncio.Task[None] | None = None
        self._due = False

    @property
    def task(self) -> asyncio.Task[None] | None:
        return self._task

    def kick(self) -> None:
        """Rebalance soon, in its own task; a kick during a rebalance runs another one after it."""
        if self.closing or not self.enabled:
            return
        self._due = True
        if self._task is None or self._task.done():
            self._task = asyncio.create_task(self._soon(), name="mqtt-rebalance")
            self._task.add_done_callback(retrieve)

    async def _soon(self) -> None:
        while self._due and not self.closing:
            self._due = False
            if self.link.connected:
                await self.rebalance()

    async def rebalance(self) -> None:
        """One rebalance at a time."""
        if not self.enabled or self.closing:
            return
        async with self.lock:
            if not self.closing:
                await self._rebalance()

    async def sync(self, want: set[str], fresh: Callable[[str], object]) -> None:
        """Unsubscribe what is not wanted, subscribe what is (``fresh(pid)`` after each new one)."""
        for pid in sorted(self.subscribed - want):
            self.subscribed.discard(pid)
            await self.link.unsubscribe(self.topics.raw(pid))
        for pid in sorted(want - self.subscribed):
            await self.link.subscribe(self.topics.raw(pid))
            self.subscribed.add(pid)
            fresh(pid)
