"""Takes and show files, the pure part: names, the take's sidecar, and live settings as TOML. No I/O.

A *take* is one folder under ``[record] dir``: ``<UTC>_<performer>`` holding, per performer,
``<performer>_raw_<UTC>.bvh`` (the input as it came in, values written round-trip), ``<performer>_styled_<UTC>.bvh``
(what went out), ``<performer>_raw_<UTC>.times`` (each raw frame's capture time, one a line: the smoothing
filter reads time), ``<performer>_<UTC>.show.toml`` (the settings the take started with, loadable by ``run
--config`` and ``apply --config``) and ``<performer>_<UTC>.take.json`` (the sidecar below). The writer lives in
:mod:`stream_filter.app.recorder`; replaying a take offline is :func:`stream_filter.offline.apply.apply_take`.

The sidecar (:class:`TakeInfo`) says what makes the replay exact: the frame rate and unit of the live
skeleton, the neutral pose the pipeline started with, and every live change during the take with the raw
frame index it took effect at (``{"frame": 120, "params": {...}}``, ``{"frame": 300, "bypass": true}``,
``{"frame": 400, "recalibrate": 399}``: the neutral pose became raw frame 399).

A *show file* (:func:`show_toml`) is the look now: the chain of "every performer" with every parameter
spelt out, a ``[performers.<id>]`` table for each performer whose settings differ, and ``[show] bypass``.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from .control import CommandError
from .hub import Hub
from .live import LiveParams

__all__ = ["utc_stamp", "file_stem", "show_name", "take_files", "TakeInfo", "toml_text", "chain_table",
           "show_toml", "take_show_toml", "NameError_"]

#: secrets never written to a show file
_SECRETS = {("http", "token"), ("mqtt", "password")}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class NameError_(CommandError):
    """A user-given file name that is not a plain name (a folder, ``..``, a hidden file)."""


def utc_stamp(when: datetime | None = None) -> str:
    """``20240131T201502.123Z``: sortable, no colons (a file name on every system)."""
    t = when or datetime.now(UTC)
    return t.strftime("%Y%m%dT%H%M%S.") + f"{t.microsecond // 1000:03d}Z"


def file_stem(pid: str) -> str:
    """A performer id as a file-name part: letters, digits, ``.``, ``_``, ``-`` kept, anything else ``_``; never
    empty, never starting with a dot (so never ``..``), at most 64 characters."""
    out = re.sub(r"[^A-Za-z0-9._-]", "_", pid)[:64].lstrip(".")
    return out or "_"


def show_name(name: str | None, stamp: str) -> str:
    """The file a ``save`` writes: ``name`` (a plain name: no ``/``, no ``..``, not hidden; ``.toml`` added)
    or ``show_<UTC>.toml``. Raises :class:`NameError_` for anything that would leave the show folder."""
    if name is None or name == "":
        return f"show_{stamp}.toml"
    base = name[:-5] if name.endswith(".toml") else name
    if not _NAME.match(base) or ".." in base:
        raise NameError_(f"show name {name[:64]!r} is not a plain file name: 1 to 64 letters, digits, '.', '_' "
                         "or '-', starting with a letter or digit (no folders, no '..')")
    return base + ".toml"


def take_files(pid: str, stamp: str) -> dict[str, str]:
    """The file names of one performer's part of a take."""
    s = file_stem(pid)
    return {"raw": f"{s}_raw_{stamp}.bvh", "styled": f"{s}_styled_{stamp}.bvh", "times": f"{s}_raw_{stamp}.times",
            "show": f"{s}_{stamp}.show.toml", "take": f"{s}_{stamp}.take.json"}


@dataclass
class TakeInfo:
    """A take's sidecar (``*.take.json``)."""

    performer: str
    started_utc: str
    fps: float
    unit_m: float
    show: str  # the show file's name, beside the sidecar
    raw: str
    styled: str
    times: str
    preset: str | None = None
    convention: str = "bvh"  # the live skeleton's handedness ("unity": VMC), which the rig reads
    up_axis: int = 1
    joints: list[str] | None = None  # the live joint order (a BVH lists joints depth first)
    neutral: list[float] | None = None  # the data row the pipeline started calibrated to (live layout)
    curves: int = 0  # blend-shape columns at the end of a live data row (a BVH holds none)
    bypass: bool = False  # bypassed at the first frame
    changes: list[dict[str, Any]] = field(default_factory=list)
    frames: dict[str, int] = field(default_factory=lambda: {"raw": 0, "styled": 0})
    complete: bool | None = None  # None: still recording (or the service died before closing it)
    reason: str = ""
    dropped: int = 0  # frames that could not be queued for the writer

    def to_json(self) -> str:
        return json.dumps(self.__dict__, indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, text: str) -> TakeInfo:
        """The sidecar in ``text``; raises :class:`ValueError` naming the first field that is missing or
        of the wrong type (a hand-edited or damaged file is a one-line error, never a traceback later)."""
        raw = json.loads(text)
        if not isinstance(raw, dict):
            raise ValueError("a take sidecar is a JSON object")
        for name, (kinds, required) in _SIDECAR_FIELDS.items():
            if name not in raw:
                if required:
                    raise ValueError(f"{name} is missing")
                continue
            v = raw[name]
            if not isinstance(v, kinds) or (isinstance(v, bool) and bool not in kinds):
                raise ValueError(f"{name} = {str(v)[:40]!r} has the wrong type")
        if not (isinstance(raw["fps"], int | float) and 1.0 <= raw["fps"] <= 1000.0):
            raise ValueError(f"fps = {raw['fps']!r} is not a frame rate of 1 to 1000")
        if not (isinstance(raw["unit_m"], int | float) and raw["unit_m"] > 0 and math.isfinite(raw["unit_m"])):
            raise ValueError(f"unit_m = {raw['unit_m']!r} is not a positive length")
        if raw.get("up_axis", 1) not in (0, 1, 2) or raw.get("curves", 0) < 0:
            raise ValueError("up_axis must be 0, 1 or 2 and curves a count")
        if raw.get("joints") is not None and not all(isinstance(x, str) for x in raw["joints"]):
            raise ValueError("joints must be a list of names")
        if raw.get("neutral") is not None and not all(isinstance(x, int | float) and not isinstance(x, bool)
                                                      for x in raw["neutral"]):
            raise ValueError("neutral must be a list of numbers")
        for c in raw.get("changes", []):
            if not (isinstance(c, dict) and isinstance(c.get("frame"), int) and not isinstance(c["frame"], bool)
                    and isinstance(c.get("params", {}), dict)
                    and isinstance(c.get("recalibrate", 0), int) and isinstance(c.get("bypass", False), bool)):
                raise ValueError(f"changes: {str(c)[:60]!r} is not a change (frame, params, bypass, recalibrate)")
        known = {k: v for k, v in raw.items() if k in cls.__dataclass_fields__}
        return cls(**known)


_NUM = (int, float)
#: every sidecar field: the JSON types it may have, and whether it must be there
_SIDECAR_FIELDS: dict[str, tuple[tuple[type, ...], bool]] = {
    "performer": ((str,), True), "started_utc": ((str,), True), "fps": (_NUM, True), "unit_m": (_NUM, True),
    "show": ((str,), True), "raw": ((str,), True), "styled": ((str,), True), "times": ((str,), True),
    "preset": ((str, type(None)), False), "convention": ((str,), False), "up_axis": ((int,), False),
    "joints": ((list, type(None)), False), "neutral": ((list, type(None)), False), "curves": ((int,), False),
    "bypass": ((bool,), False), "changes": ((list,), False), "frames": ((dict,), False),
    "complete": ((bool, type(None)), False), "reason": ((str,), False), "dropped": ((int,), False),
}


# -- TOML ------------------------------------------------------------------------------------------------------
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE.match(k) else json.dumps(k)


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string (\uXXXX escapes included)
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(str(k))} = {_value(x)}" for k, x in v.items() if x is not None) + " }"
    if isinstance(v, Sequence):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if hasattr(v, "item"):  # a numpy scalar
        return _value(v.item())
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def toml_text(doc: Mapping[str, Any], comments: Sequence[str] = ()) -> str:
    """A document of top-level keys and (nested) tables as TOML; ``None`` values are left out."""
    out = [f"# {c}" for c in comments]

    def table(path: list[str], t: Mapping[str, Any]) -> None:
        scalars = [(k, v) for k, v in t.items() if v is not None and not isinstance(v, Mapping)]
        subs = [(k, v) for k, v in t.items() if isinstance(v, Mapping) and _is_table(v)]
        inline = [(k, v) for k, v in t.items() if isinstance(v, Mapping) and not _is_table(v)]
        if path and (scalars or inline or not subs):
            out.append("")
            out.append("[" + ".".join(_key(p) for p in path) + "]")
        for k, v in scalars + inline:
            out.append(f"{_key(str(k))} = {_value(v)}")
        for k, v in subs:
            table([*path, str(k)], v)

    table([], doc)
    return "\n".join(out) + "\n"


def _is_table(v: Mapping[str, Any]) -> bool:
    """Write as a [table] (filters, performers, service tables), or inline (a joint weights table)?"""
    return isinstance(v, _Table)


class _Table(dict[str, Any]):
    """A mapping written as a ``[table]`` rather than inline."""


def chain_table(live: LiveParams) -> _Table:
    """A chain with its live changes, every parameter spelt out: a config's top level (or a performer's)."""
    chain = live.chain
    out = _Table(chain=list(chain.order), ramp_ms=chain.ramp_ms, fps=chain.fps, lookahead_ms=chain.lookahead_ms)
    current = live.current()
    for name in sorted(current):
        out[name] = _Table({k: _plain(v) for k, v in current[name].items()})
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, list):
        return [_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


def _service_tables(raw: Mapping[str, Any]) -> dict[str, _Table]:
    from .service_config import SECTIONS

    out: dict[str, _Table] = {}
    for name in SECTIONS:
        t = raw.get(name)
        if isinstance(t, Mapping):
            kept = {k: _plain(v) for k, v in t.items() if (name, k) not in _SECRETS and v is not None}
            if kept:
                out[name] = _Table(kept)
    return out


def show_toml(hub: Hub, saved_utc: str) -> str:
    """The look now as a config file: ``run --config`` on it brings it back (module docstring)."""
    glob = LiveParams(hub.global_chain or hub.config.chain, hub.global_live.changes)
    doc: dict[str, Any] = {}
    if hub.global_preset:
        doc["preset"] = hub.global_preset
    top = chain_table(glob)
    doc.update(top)
    per = _Table()
    people: dict[str, LiveParams] = {pid: hub.pending[pid] for pid in hub.pending}
    people.update({pid: p.live for pid, p in hub.performers.items()})
    for pid in sorted(people):
        t = chain_table(people[pid])
        if t != top or pid in hub.config.performers:
            per[pid] = t
    if per:
        doc["performers"] = per
    service = _service_tables(hub.config.raw)
    bypassed = sorted(pid for pid, p in hub.performers.items() if p.bypass)
    if hub.global_bypass and all(p.bypass for p in hub.performers.values()):
        bypassed = ["*"]
    bypassed += sorted(hub.bypass_next - set(bypassed))
    service["show"] = _Table({**service.get("show", {}), "bypass": bypassed})
    doc.update(service)
    return toml_text(doc, [f"stream-filter show file, saved {saved_utc}", "load it with: stream-filter run --config "
                           "THIS.toml (check it with: stream-filter check-config THIS.toml)"])


def take_show_toml(live: LiveParams, preset: str | None, started_utc: str) -> str:
    """The chain a take started from, as a config file (the live changes it started with are the sidecar's
    frame-0 change, because a fresh pipeline ramps into them, live and offline alike)."""
    doc: dict[str, Any] = {}
    top = chain_table(LiveParams(live.chain))
    doc.update(top)
    return toml_text(doc, [f"stream-filter take settings, take started {started_utc}" +
                           (f" (preset {preset})" if preset else ""),
                           "replay: stream-filter apply RAW.bvh -o OUT.bvh --take THIS_TAKE.take.json"])
