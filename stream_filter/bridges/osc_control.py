"""OSC control: consoles (TouchOSC, QLab, Bitfocus Companion, Open Stage Control) drive the command model.

Address map (prefix ``/stream_filter`` by default; ``<performer>`` is an id or ``*`` for every performer):

=====================================================  ==========================================================
``<prefix>/<performer>/<filter>/<param>  value``       set a parameter (numbers ramp over ``ramp_ms``)
``<prefix>/<performer>/<filter>/<param>/norm  x``      the same with ``x`` in [0, 1] spread over the parameter's range
``<prefix>/<performer>/bypass  on``                    A/B: 1/true = raw, 0/false = stylised
``<prefix>/<performer>/preset  name``                  switch preset (or ``.../preset/<name>`` with no argument)
``<prefix>/<performer>/recalibrate``                   take the current pose as exaggeration's rest
=====================================================  ==========================================================

Consoles send what their widgets produce, so values are coerced the way a console means them: a float
``1.0`` for an integer parameter, 0/1 (int or float) or OSC true/false for a switch, an integer index for
a choice. Buttons send their value on press *and* release; a trigger (``preset/<name>``,
``recalibrate``) fires on a press — no argument or a non-zero one — and ignores the release.

OSC carries no credentials: messages from sources outside loopback are accepted only from
``control.osc_allow`` hosts; anything else, and anything malformed or invalid, is counted, dropped and
logged at a limited rate naming the source. Nothing is sent back (OSC has no replies; the outcome is
visible on the page, in ``/metrics`` and in the log).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Any

from protocols.vmc import osc
from protocols.vmc.adapter import UdpListener

from ..control import Command, CommandError, Controller
from ..errors import ConfigError, DecodeError
from ..filters import FILTERS
from ..params import Param
from ..settings import is_loopback

__all__ = ["command_from_osc", "OscControl", "coerce"]

Address = tuple[str, int]
IGNORE = Command("list")  # a button release: nothing to do


def _truthy(v: Any) -> bool | None:
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)):
        return v != 0
    if isinstance(v, str) and v.lower() in ("on", "off", "true", "false", "1", "0"):
        return v.lower() in ("on", "true", "1")
    return None


def coerce(spec: Param, value: Any, key: str, normalised: bool = False) -> Any:
    """An OSC argument as the parameter's type (validation of the range happens in the command model)."""
    if normalised:
        if spec.kind not in ("float", "int") or spec.lo is None or spec.hi is None:
            raise ConfigError(key, value, "a /norm address needs a bounded numeric parameter")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
            raise ConfigError(f"{key}/norm", value, "a number in [0, 1]")
        x = spec.lo + float(value) * (spec.hi - spec.lo)
        return round(x) if spec.kind == "int" else x
    if spec.kind == "float":
        return value  # ints are numbers too; strings and blobs are rejected by the spec
    if spec.kind == "int":
        return int(value) if isinstance(value, float) and value.is_integer() else value
    if spec.kind == "bool":
        b = _truthy(value)
        if b is None:
            raise ConfigError(key, value, "true/false, 1/0 or on/off")
        return b
    if spec.kind == "choice":
        if isinstance(value, (int, float)) and not isinstance(value, bool) and float(value).is_integer():
            i = int(value)
            if 0 <= i < len(spec.choices):
                return spec.choices[i]
            raise ConfigError(key, value, f"an index in [0, {len(spec.choices) - 1}] or one of " +
                              ", ".join(spec.choices))
        return value
    raise ConfigError(key, value, f"a {spec.kind} parameter cannot be set over OSC; use /ws/control or MQTT")


def command_from_osc(address: str, args: Sequence[Any], prefix: str = "/stream_filter") -> Command:
    """One OSC message → a :class:`Command` (``IGNORE`` for a button release). Raises
    :class:`CommandError` or :class:`ConfigError` with the reason."""
    if not address.startswith(prefix + "/"):
        raise CommandError(f"address {address!r} is not under {prefix}/")
    parts = address[len(prefix) + 1 :].split("/")
    if len(parts) < 2 or not parts[0]:
        raise CommandError(f"address {address!r}: expected {prefix}/<performer|*>/<filter>/<param>, .../bypass, "
                           ".../preset or .../recalibrate")
    who: str | None = None if parts[0] == "*" else parts[0]
    rest = parts[1:]
    first = args[0] if args else None
    press = not args or bool(_truthy(first))
    if rest == ["bypass"]:
        on = _truthy(first) if args else None
        if on is None:
            raise CommandError(f"{address} needs 1/0, true/false or on/off")
        return Command("bypass", who, on=on)
    if rest == ["recalibrate"]:
        return Command("recalibrate", who) if press else IGNORE
    if rest[0] == "preset" and len(rest) <= 2:
        if len(rest) == 2:
            return Command("preset", who, name=rest[1]) if press else IGNORE
        if not isinstance(first, str):
            raise CommandError(f"{address} needs the preset name as a string")
        return Command("preset", who, name=first)
    if len(rest) in (2, 3) and (len(rest) == 2 or rest[2] == "norm"):
        fname, pname = rest[0], rest[1]
        if fname not in FILTERS:
            raise ConfigError(fname, first, "a filter: " + ", ".join(FILTERS))
        try:
            spec = FILTERS[fname].spec(pname)
        except KeyError:
            raise ConfigError(f"{fname}.{pname}", first,
                              f"{fname} has " + ", ".join(p.name for p in FILTERS[fname].PARAMS)) from None
        if not args:
            raise CommandError(f"{address} needs a value")
        value = coerce(spec, first, f"{fname}.{pname}", normalised=len(rest) == 3)
        return Command("set", who, {fname: {pname: value}})
    raise CommandError(f"address {address!r} is not a control address")


class OscControl:
    """The UDP listener for OSC control and its hand-off to the :class:`Controller`."""

    def __init__(self, controller: Controller, settings: dict[str, Any]) -> None:
        self.controller = controller
        self.settings = settings
        self.prefix: str = settings["osc_prefix"]
        self.allow = set(settings["osc_allow"])
        self.listener: UdpListener | None = None
        self.refused = 0  # sources outside loopback and the allow-list
        self.malformed = 0

    async def start(self) -> None:
        host, port = self.settings["osc_listen"]
        self.listener = await UdpListener(host, port, rcvbuf=256 * 1024, rate_limit=self.settings["rate_limit"],
                                          on_flood=self._flood).start()

    def _flood(self, addr: Address) -> None:
        self.controller.reject("osc", f"{addr[0]}:{addr[1]}",
                               f"over {self.settings['rate_limit']} messages/s; dropping")

    async def run(self) -> None:
        assert self.listener is not None
        async for batch in self.listener:
            for addr, data, _t in batch:
                try:
                    self.handle(addr, data)
                except Exception as e:  # the fault boundary: this datagram is lost, nothing else
                    self.controller.hub.faults.record("osc-control", e, f"from {addr[0]}:{addr[1]}")

    def allowed(self, host: str) -> bool:
        return is_loopback(host) or host in self.allow

    def handle(self, addr: Address, data: bytes) -> None:
        source = f"{addr[0]}:{addr[1]}"
        if not self.allowed(addr[0]):
            self.refused += 1
            self.controller.reject("osc", source, "source not in control.osc_allow; dropped")
            return
        try:
            packet = osc.decode(data)
        except DecodeError as e:
            self.malformed += 1
            self.controller.reject("osc", source, f"malformed OSC: {e}")
            return
        for m in osc.iter_messages(packet.root):
            what = f"{m.address} {' '.join(map(repr, m.args))}".rstrip()
            try:
                cmd = command_from_osc(m.address, m.args, self.prefix)
            except (CommandError, ConfigError) as e:
                self.controller.reject("osc", source, f"{what}: {e}")
                continue
            if cmd is IGNORE:
                continue
            with contextlib.suppress(CommandError, ConfigError):  # counted and logged by the controller
                self.controller.run("osc", source, cmd)

    def close(self) -> None:
        if self.listener is not None:
            self.listener.close()

    @property
    def port(self) -> int:
        return self.listener.port if self.listener is not None else 0
