"""Takes and show files, the pure part: names, the take's sidecar, and live settings as TOML. No I/O.

A *take* is one folder under ``[record] dir``: ``<UTC>_<performer>`` (``-2``, ``-3``... added when that
folder exists: two ids that sanitise alike, armed in the same millisecond) holding, per performer,
``<performer>_raw_<UTC>.bvh`` (the input, Euler angles written round-trip), ``<performer>_styled_<UTC>.bvh``
(what went out), ``<performer>_raw_<UTC>.rows`` (the input rows exactly as they entered the pipeline, see
below), ``<performer>_raw_<UTC>.times`` (each raw frame's capture time, one a line: the smoothing filter
reads time), ``<performer>_<UTC>.show.toml`` (the settings the take started with, loadable by ``run
--config`` and ``apply --config``) and ``<performer>_<UTC>.take.json`` (the sidecar below). The writer lives
in :mod:`stream_filter.app.take_writer`; replaying a take offline is :mod:`stream_filter.offline.recorded`.

Why a ``.rows`` file beside the raw BVH: a BVH holds Euler angles, and Euler angles cannot hold the
quaternion that arrived. VMC sends float32 quaternions whose norm is 1 only to about 4e-8; the angles
computed from one give back a unit quaternion that differs from it by up to 6e-8, and the filters turn
that into differences of 1e-5 degrees in the styled file, so the replay was not bit for bit. The rows
file is the data rows as the pipeline got them (root position, rotations, positions, blend shapes; the
sidecar's ``joints`` order), little-endian float64, ``row_width`` values a row, copied, not formatted:
exact for every source (VMC's float32, WebSocket JSON's float64, MQTT binary) and nearly free to write.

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
           "show_toml", "take_show_toml", "NameError_", "CONVENTIONS", "sidecar_convention", "MAX_NUMBER",
           "plain_file_name", "MAX_SIDECAR_BYTES"]

#: secrets never written to a show file
_SECRETS = {("http", "token"), ("mqtt", "password")}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
#: the conventions a take's sidecar may name, and what the rig makes of them (``stream_filter.rig``:
#: ``left_handed = convention == "unity"``; every other convention a live skeleton may say is right-handed)
CONVENTIONS = {"unity": "left-handed, Y up (VMC, Unity)", "bvh": "right-handed (BVH and every other source)"}
#: the largest magnitude of a number in a sidecar (the neutral pose, the frame rate's unit): as a BVH's
#: (:data:`stream_filter.offline.bvh.MAX_VALUE`), so nothing downstream overflows
MAX_NUMBER = 1e9
#: the largest sidecar read back (a change every frame of an hour-long take is a few MB)
MAX_SIDECAR_BYTES = 64 << 20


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
            "rows": f"{s}_raw_{stamp}.rows", "show": f"{s}_{stamp}.show.toml", "take": f"{s}_{stamp}.take.json"}


def sidecar_convention(convention: str) -> str:
    """The convention a take's sidecar records for a live skeleton's: what the rig makes of it
    (:data:`CONVENTIONS`), so the replay handles the take as live did."""
    return "unity" if convention == "unity" else "bvh"


def plain_file_name(name: str) -> bool:
    """Is ``name`` a file in the sidecar's own folder: no folder part, not ``.`` or ``..``, no NUL, at most
    255 bytes? (A sidecar naming ``../../x.bvh`` would have the repair or the replay reach outside.)"""
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\x00" in name:
        return False
    try:
        return len(name.encode("utf-8")) <= 255
    except UnicodeEncodeError:
        return False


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
    rows: str | None = None  # the exact input rows (module docstring); None: a take from before they were kept
    row_width: int = 0  # values a row in ``rows`` (the live layout's width)
    preset: str | None = None
    convention: str = "bvh"  # the live skeleton's handedness ("unity": VMC), which the rig reads
    up_axis: int = 1
    joints: list[str] | None = None  # the live joint order (a BVH lists joints depth first)
    neutral: list[float] | None = None  # the data row the pipeline started calibrated to (live layout)
    curves: int = 0  # blend-shape columns at the end of a live data row (a BVH holds none)
    curve_names: list[str] | None = None  # their names (weight patterns match them)
    bypass: bool = False  # bypassed at the first frame
    changes: list[dict[str, Any]] = field(default_factory=list)
    frames: dict[str, int] = field(default_factory=lambda: {"raw": 0, "styled": 0})
    complete: bool | None = None  # None: still recording (or the service died before closing it)
    reason: str = ""
    dropped: int = 0  # frames that could not be queued for the writer
    precision: int | None = None  # decimals of the styled file (``apply --take`` writes as many)
    usable: bool = True  # False: the repair found nothing to replay (``reason`` says why)

    def to_json(self) -> str:
        return json.dumps(self.__dict__, indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, text: str) -> TakeInfo:
        """The sidecar in ``text``; raises :class:`ValueError` naming the first field that is missing, of the
        wrong type or out of range (a hand-edited or damaged file is a one-line error, never a traceback or
        a file of NaN later): numbers finite and at most :data:`MAX_NUMBER`, file names plain names in the
        sidecar's folder, the convention one of :data:`CONVENTIONS`."""
        try:
            raw = json.loads(text, parse_constant=_no_constant)
        except RecursionError:
            raise ValueError("the JSON is nested too deep for a take sidecar") from None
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
        if not (isinstance(raw["unit_m"], int | float) and 0 < raw["unit_m"] <= MAX_NUMBER):
            raise ValueError(f"unit_m = {raw['unit_m']!r} is not a positive length")
        for name in ("show", "raw", "styled", "times", "rows"):
            if raw.get(name) is not None and not plain_file_name(raw[name]):
                raise ValueError(f"{name} = {raw[name][:60]!r} is not a file name in the sidecar's own folder")
        if raw.get("convention", "bvh") not in CONVENTIONS:
            raise ValueError(f"convention = {str(raw['convention'])[:40]!r} is not one of " + ", ".join(CONVENTIONS))
        if raw.get("up_axis", 1) not in (0, 1, 2):
            raise ValueError("up_axis must be 0, 1 or 2")
        for name in ("curves", "dropped", "row_width"):
            if raw.get(name, 0) < 0:
                raise ValueError(f"{name} must be a count")
        if raw.get("precision") is not None and not 0 <= raw["precision"] <= 17:
            raise ValueError("precision must be 0 to 17 decimals")
        for name in ("joints", "curve_names"):
            names = raw.get(name)
            if names is not None and (not all(isinstance(x, str) for x in names) or len(set(names)) != len(names)):
                raise ValueError(f"{name} must be a list of distinct names")
        if raw.get("curve_names") is not None and len(raw["curve_names"]) != raw.get("curves", 0):
            raise ValueError("curve_names must name every one of the curves")
        neutral = raw.get("neutral")
        if neutral is not None and not all(isinstance(x, int | float) and not isinstance(x, bool)
                                           and abs(x) <= MAX_NUMBER for x in neutral):
            raise ValueError(f"neutral must be a list of numbers of at most {MAX_NUMBER:g}")
        frames = raw.get("frames", {})
        if not all(isinstance(frames.get(k, 0), int) and not isinstance(frames.get(k, 0), bool)
                   and frames.get(k, 0) >= 0 for k in ("raw", "styled")):
            raise ValueError("frames must hold the raw and styled frame counts")
        for c in raw.get("changes", []):
            if not (isinstance(c, dict) and _count(c.get("frame")) and isinstance(c.get("params", {}), dict)
                    and _count(c.get("recalibrate", 0)) and isinstance(c.get("bypass", False), bool)):
                raise ValueError(f"changes: {str(c)[:60]!r} is not a change (frame, params, bypass, recalibrate)")
        known = {k: v for k, v in raw.items() if k in cls.__dataclass_fields__}
        return cls(**known)


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number a take sidecar holds")


def _count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


_NUM = (int, float)
#: every sidecar field: the JSON types it may have, and whether it must be there
_SIDECAR_FIELDS: dict[str, tuple[tuple[type, ...], bool]] = {
    "performer": ((str,), True), "started_utc": ((str,), True), "fps": (_NUM, True), "unit_m": (_NUM, True),
    "show": ((str,), True), "raw": ((str,), True), "styled": ((str,), True), "times": ((str,), True),
    "rows": ((str, type(None)), False), "row_width": ((int,), False),
    "preset": ((str, type(None)), False), "convention": ((str,), False), "up_axis": ((int,), False),
    "joints": ((list, type(None)), False), "neutral": ((list, type(None)), False), "curves": ((int,), False),
    "curve_names": ((list, type(None)), False),
    "bypass": ((bool,), False), "changes": ((list,), False), "frames": ((dict,), False),
    "complete": ((bool, type(None)), False), "reason": ((str,), False), "dropped": ((int,), False),
    "precision": ((int, type(None)), False), "usable": ((bool,), False),
}


# -- TOML ------------------------------------------------------------------------------------------------------
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE.match(k) else _string(k)


def _string(s: str) -> str:
    """``s`` as a TOML basic string (TOML 1.0, "String"): ``"`` and ``\\`` escaped, control characters as
    ``\\uXXXX``, everything else as itself (the file is UTF-8). Not ``json.dumps``: it writes a character
    outside the Basic Multilingual Plane (an emoji) as a surrogate pair, ``\\ud83c\\udfad``, which TOML
    forbids (an escape must be a Unicode scalar value). Raises :class:`ValueError` for a lone surrogate,
    which no UTF-8 file can hold."""
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError(f"{s[:40]!r} holds a lone surrogate, which a TOML file cannot hold") from None
    return '"' + _TOML_ESCAPE.sub(_escape, s) + '"'


_TOML_ESCAPE = re.compile(r'["\\\x00-\x1f\x7f]')
_SHORT = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _escape(m: re.Match[str]) -> str:
    c = m.group(0)
    return _SHORT.get(c) or f"\\u{ord(c):04X}"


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
        return _string(v)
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
    # configured performers not here yet keep their tables too (or a show saved before they came loses them)
    people: dict[str, LiveParams] = {pid: LiveParams(chain) for pid, chain in hub.config.performers.items()}
    people.update({pid: hub.pending[pid] for pid in hub.pending})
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
