"""One command model for live control, whatever carries it (WebSocket, OSC, MQTT, the operator page).

A command is validated whole before anything changes, so an invalid change is rejected with its reason
and never half-applied. Commands (JSON objects; ``performer`` omitted or ``"*"`` means every performer):

* ``{"op": "set", "performer": P, "params": {"exaggerate": {"amount": 1.4}, ...}}`` — live parameters;
  numbers ramp over ``ramp_ms``;
* ``{"op": "preset", "performer": P, "name": "subtle"}`` — switch style; parameters that need no rebuild
  ramp, a chain whose look-ahead or order differs rebuilds the performer's pipeline (it warms up again);
* ``{"op": "bypass", "performer": P, "on": true}`` — A/B: output the raw input (stages keep running);
* ``{"op": "recalibrate", "performer": P}`` — take the current pose as the ``rest`` base of exaggeration;
* ``{"op": "list"}`` — performers, their state, chain, look-ahead and counters.

``{"exaggerate": {"amount": 1.4}}`` alone (an MQTT config message) is short for ``set``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .config import ChainConfig, load_config
from .errors import ConfigError, StreamFilterError
from .filters import FILTERS
from .hub import Hub
from .performer import Performer

__all__ = ["Command", "CommandError", "parse_command", "validate_changes", "execute", "describe_params"]

OPS = ("set", "preset", "bypass", "recalibrate", "list")


class CommandError(StreamFilterError):
    """A command that cannot be carried out, with the reason."""


@dataclass(frozen=True)
class Command:
    op: str
    performer: str | None = None  # None: every performer
    params: Mapping[str, Mapping[str, Any]] | None = None
    name: str | None = None
    on: bool | None = None


def parse_command(msg: Any) -> Command:
    if not isinstance(msg, Mapping):
        raise CommandError("a command is a JSON object")
    if "op" not in msg:
        # the short form: {filter: {param: value}}
        if msg and all(k in FILTERS for k in msg):
            return Command("set", None, {k: v for k, v in msg.items()})
        raise CommandError("a command needs 'op': one of " + ", ".join(OPS))
    op = msg["op"]
    if op not in OPS:
        raise CommandError(f"unknown op {op!r}: one of " + ", ".join(OPS))
    perf = msg.get("performer")
    if perf is not None and not isinstance(perf, str):
        raise CommandError("performer is a string (or '*' for all)")
    performer = None if perf in (None, "*") else perf
    if op == "set":
        params = msg.get("params")
        if not isinstance(params, Mapping) or not all(isinstance(v, Mapping) for v in params.values()):
            raise CommandError("set needs params: {filter: {param: value}}")
        return Command(op, performer, params)
    if op == "preset":
        if not isinstance(msg.get("name"), str):
            raise CommandError("preset needs a name")
        return Command(op, performer, name=msg["name"])
    if op == "bypass":
        if not isinstance(msg.get("on"), bool):
            raise CommandError("bypass needs on: true or false")
        return Command(op, performer, on=msg["on"])
    return Command(op, performer)


def validate_changes(chain: ChainConfig, changes: Mapping[str, Mapping[str, Any]],
                     current: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """Check a whole change set against a chain: every filter in it, every parameter known, live and in
    range. Returns the cleaned set; raises :class:`ConfigError` naming the first bad key."""
    clean: dict[str, dict[str, Any]] = {}
    for fname, params in changes.items():
        if fname not in FILTERS:
            raise ConfigError(fname, params, "a filter: " + ", ".join(FILTERS))
        if fname not in chain.order:
            raise ConfigError(fname, params, "a filter in this performer's chain: " + ", ".join(chain.order))
        if not isinstance(params, Mapping):
            raise ConfigError(fname, params, "a table of parameters")
        cls = FILTERS[fname]
        clean[fname] = {}
        for key, value in params.items():
            try:
                spec = cls.spec(key)
            except KeyError:
                raise ConfigError(f"{fname}.{key}", value,
                                  f"{fname} has " + ", ".join(p.name for p in cls.PARAMS)) from None
            v = spec.validate(value, f"{fname}.{key}")
            now = (current or chain.filters)[fname][key]
            if spec.offline_only and v != now:
                raise ConfigError(f"{fname}.{key}", value, "an offline-only parameter (it changes a take's length)")
            if not spec.live:
                if v == now:
                    continue
                raise ConfigError(f"{fname}.{key}", value,
                                  "structural: change it in the config (or switch preset) to rebuild the pipeline")
            clean[fname][key] = v
    if "timing" in clean and clean["timing"].get("mode") == "retime" and not FILTERS["timing"].lookahead_for(
            {**chain.filters["timing"], "mode": "retime"}, 1000.0):
        raise ConfigError("timing.mode", "retime", "retime needs look-ahead (max_segment_ms > 0)")
    return clean


def _targets(hub: Hub, performer: str | None) -> list[Performer]:
    if performer is None:
        return list(hub.performers.values())
    p = hub.performers.get(performer)
    if p is None:
        raise CommandError(f"no performer {performer!r}; known: " + ", ".join(sorted(hub.performers)))
    return [p]


def describe_params() -> dict[str, Any]:
    return {name: [p.describe() for p in cls.PARAMS] for name, cls in FILTERS.items()}


def execute(hub: Hub, cmd: Command) -> dict[str, Any]:
    """Carry out a validated command; returns a JSON-able result. Raises :class:`CommandError` or
    :class:`ConfigError` before changing anything."""
    if cmd.op == "list":
        return {"performers": [p.describe() for p in hub.performers.values()],
                "bypass": hub.global_bypass}
    if cmd.op == "bypass":
        assert cmd.on is not None
        if cmd.performer is None:
            hub.set_bypass(cmd.on)
        else:
            _targets(hub, cmd.performer)[0].set_bypass(cmd.on)
        return {"bypass": cmd.on, "performer": cmd.performer or "*"}
    targets = _targets(hub, cmd.performer)
    if cmd.op == "set":
        assert cmd.params is not None
        plans = [(p, validate_changes(p.chain, cmd.params, _current(p))) for p in targets]  # all first
        for p, clean in plans:
            p.update(clean)
        return {"applied": plans[0][1] if plans else validate_changes(hub.config.chain, cmd.params),
                "performers": [p.pid for p, _ in plans]}
    if cmd.op == "preset":
        assert cmd.name is not None
        new = load_config(preset=cmd.name).chain
        rebuilt = []
        for p in targets:
            if _structural(p.chain, new):
                p.replace_chain(new)
                rebuilt.append(p.pid)
            else:
                p.replace_chain(new, live=_live_part(new))
        return {"preset": cmd.name, "performers": [p.pid for p in targets], "rebuilt": rebuilt}
    if cmd.op == "recalibrate":
        done = []
        for p in targets:
            if p.recalibrate():
                done.append(p.pid)
        return {"recalibrated": done}
    raise CommandError(f"unknown op {cmd.op!r}")  # pragma: no cover - parse_command checks


def _current(p: Performer) -> Mapping[str, Mapping[str, Any]]:
    if p.pipeline is None:
        return p.chain.filters
    return {f.name: f.params for f in p.pipeline.filters} | {
        k: v for k, v in p.chain.filters.items() if k not in p.chain.order}


def _structural(old: ChainConfig, new: ChainConfig) -> bool:
    if old.order != new.order or old.ramp_ms != new.ramp_ms:
        return True
    for name in new.order:
        for spec in FILTERS[name].PARAMS:
            if not spec.live and old.filters[name][spec.name] != new.filters[name][spec.name]:
                return True
    return False


def _live_part(chain: ChainConfig) -> dict[str, dict[str, Any]]:
    return {name: {s.name: chain.filters[name][s.name] for s in FILTERS[name].PARAMS if s.live and not s.offline_only}
            for name in chain.order}
