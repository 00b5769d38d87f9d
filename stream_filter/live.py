"""Live parameters: what the control surfaces changed on top of a chain — validated once, by one validator.

A :class:`LiveParams` is immutable: the :class:`~stream_filter.config.ChainConfig` a pipeline is built from
(its structure and its starting values) and the live changes on top of it. :meth:`LiveParams.with_changes`
checks a whole change set against the chain and returns a new value, or raises
:class:`~stream_filter.errors.ConfigError` naming the first bad key before anything changed. Nothing else
validates live changes, so a change means the same thing wherever it comes from (a slider, OSC, MQTT, a
config file's pending table) and whenever it is applied: to a running pipeline now, or to the pipeline a
performer gets when it (re)connects. Applying a validated change set cannot fail, which is what makes a
command all or nothing.

The rules (:func:`validate_changes`): the filter is in the chain; the parameter exists; the value is valid
for its spec (ranges, choices, joint tables whose ``@regions`` exist); offline-only parameters (they change
a take's length) never change live; a structural parameter (it sizes buffers or look-ahead) may only be
given its current value, which is then dropped; ``timing.mode = "retime"`` needs the chain to reserve
retime's look-ahead. Each rule depends on the chain alone, never on a pipeline's state, so a performer that
is stale, warming up or not connected yet is checked exactly like one that streams.

The hub keeps one ``LiveParams`` per performer, one for "every performer" and one per performer not here
yet.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from .config import ChainConfig
from .errors import ConfigError
from .filters import FILTERS

__all__ = ["LiveParams", "validate_changes", "Changes"]

Changes = Mapping[str, Mapping[str, Any]]


def _retime_possible(chain: ChainConfig) -> bool:
    """Does the chain reserve the look-ahead live retiming needs? (It is sized when the pipeline is built.)"""
    return "timing" in chain.order and FILTERS["timing"].lookahead_for(chain.filters["timing"], 1000.0) > 0


def validate_changes(chain: ChainConfig, changes: Any) -> dict[str, dict[str, Any]]:
    """Check a whole change set (``{filter: {param: value}}``) against ``chain``; return it cleaned (values
    coerced, structural parameters given their current value dropped) or raise :class:`ConfigError`
    naming the first bad key. Nothing is applied here."""
    if not isinstance(changes, Mapping):
        raise ConfigError("params", changes, "a table {filter: {param: value}}")
    clean: dict[str, dict[str, Any]] = {}
    for fname, params in changes.items():
        if not isinstance(fname, str) or fname not in FILTERS:
            raise ConfigError(str(fname)[:64], params, "a filter: " + ", ".join(FILTERS))
        if fname not in chain.order:
            raise ConfigError(fname, params, "a filter in this performer's chain: " + ", ".join(chain.order))
        if not isinstance(params, Mapping):
            raise ConfigError(fname, params, "a table of parameters")
        cls = FILTERS[fname]
        out: dict[str, Any] = {}
        for key, value in params.items():
            try:
                spec = cls.spec(key)
            except KeyError:
                raise ConfigError(f"{fname}.{str(key)[:64]}", value,
                                  f"{fname} has " + ", ".join(p.name for p in cls.PARAMS)) from None
            v = spec.validate(value, f"{fname}.{key}")
            now = chain.filters[fname][key]
            if spec.offline_only:
                if v != now:
                    raise ConfigError(f"{fname}.{key}", value, "an offline-only parameter (it changes a take's length)")
                continue
            if not spec.live:
                if v == now:
                    continue
                raise ConfigError(f"{fname}.{key}", value,
                                  "structural: change it in the config (or switch preset) to rebuild the pipeline")
            out[key] = v
        clean[fname] = out
    if clean.get("timing", {}).get("mode") == "retime" and not _retime_possible(chain):
        raise ConfigError("timing.mode", "retime", "retime needs its look-ahead reserved in the chain "
                          "(timing.mode = 'retime' and timing.max_segment_ms > 0 in the config)")
    return clean


def _frozen(changes: Mapping[str, Mapping[str, Any]]) -> Mapping[str, Mapping[str, Any]]:
    return MappingProxyType({f: MappingProxyType(dict(p)) for f, p in changes.items() if p})


@dataclass(frozen=True)
class LiveParams:
    """A chain and the live changes on top of it (see the module docstring)."""

    chain: ChainConfig
    changes: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: MappingProxyType({}))

    def with_changes(self, raw: Any) -> tuple[LiveParams, dict[str, dict[str, Any]]]:
        """The new value and the cleaned change set, or :class:`ConfigError` (nothing changes)."""
        clean = validate_changes(self.chain, raw)
        merged = {f: dict(p) for f, p in self.changes.items()}
        for f, p in clean.items():
            merged.setdefault(f, {}).update(p)
        return LiveParams(self.chain, _frozen(merged)), clean

    def current(self) -> dict[str, dict[str, Any]]:
        """Every filter's parameters now (ramp targets for numbers)."""
        out = {k: dict(v) for k, v in self.chain.filters.items()}
        for f, p in self.changes.items():
            out[f].update(p)
        return out

    def merged(self, other: LiveParams) -> tuple[LiveParams, list[ConfigError]]:
        """``other``'s changes applied on top of these, filter by filter: a filter this chain lacks is
        skipped, one whose changes this chain refuses is left out and its error returned."""
        live = self
        skipped: list[ConfigError] = []
        for f, p in other.changes.items():
            if f not in self.chain.order:
                continue
            try:
                live, _ = live.with_changes({f: p})
            except ConfigError as e:
                skipped.append(e)
        return live, skipped
