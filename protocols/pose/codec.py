"""The WebSocket pose schema, version 1 — pure codec (documented in ``docs/WEBSOCKET.md``, JSON Schema
in ``docs/schema/ws-v1.schema.json``).

A stream starts with a ``hello`` carrying the skeleton, then ``frame`` messages. Frames come as JSON or
in a compact binary form (little-endian float32; about a third of the JSON size)::

    offset  size  field
    0       2     magic b"SF"
    2       1     version (1)
    3       1     kind (1 = frame)
    4       1     flags: bit 0 local positions present, bit 1 curves present
    5       3     reserved (0)
    8       4     seq (uint32)
    12      8     capture time t (float64, seconds)
    20      2     joint count J (uint16)
    22      2     curve count C (uint16)
    24      1     performer id length N (uint8), then N bytes UTF-8, then zero padding to a multiple of 4
    ...           root xyz (3 float32), rotations xyzw (4·J float32), [positions 3·J float32], [curves C float32]

Decoders raise only :class:`~stream_filter.errors.DecodeError`. The two forms are held to the same rules,
so a frame is valid or not whatever its form, and whatever a decoder accepts an encoder can write:

* the performer id is 1 to :data:`~stream_filter.pose.MAX_PERFORMER_ID_BYTES` (128) *bytes* of UTF-8
  (not characters: ``"é" * 128`` is 256 bytes) — in a hello, a JSON frame and a binary frame; the
  encoders refuse a longer id with :class:`ValueError`;
* ``seq`` is an unsigned 32-bit integer (the binary field's width);
* ``t`` is a finite number of seconds: a frame without a usable time cannot be placed, so it is
  malformed. Non-finite pose *values* are not the codec's business: the pipeline drops and counts them.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import orjson
from numpy.typing import NDArray

from stream_filter.errors import DecodeError, FrameError
from stream_filter.pose import MAX_PERFORMER_ID_BYTES, Frame, FrameBlock, Layout, Skeleton, performer_id_ok

__all__ = [
    "VERSION",
    "Hello",
    "FrameMessage",
    "encode_hello",
    "encode_frame_json",
    "encode_frame_binary",
    "encode_frame",
    "FORMATS",
    "decode_message",
    "frame_from_message",
    "skeleton_from_hello",
]

VERSION: Final = 1
MAGIC: Final = b"SF"
_HEAD = struct.Struct("<2sBBB3xIdHHB")
MAX_JOINTS: Final = 1024
MAX_CURVES: Final = 1024
MAX_SEQ: Final = 2**32 - 1  # the binary frame's uint32
_BAD_PID: Final = f"performer must be a non-empty string of at most {MAX_PERFORMER_ID_BYTES} bytes of UTF-8"
DECIMALS: Final = 6  # JSON frames: 6 decimals is ~1e-6 rad, far below capture noise
#: past this magnitude a float64 has no decimals left to round, and np.round's scaling by 10**DECIMALS would
#: overflow values beyond ~1.8e302 to inf (which JSON can only write as null)
_ROUND_LIMIT: Final = 1e15


@dataclass(frozen=True)
class Hello:
    performer: str
    skeleton: Skeleton
    fps: float | None


@dataclass(frozen=True)
class FrameMessage:
    performer: str
    seq: int
    t: float
    root: NDArray[np.float64]
    rot: NDArray[np.float64]
    pos: NDArray[np.float64] | None
    curves: NDArray[np.float64] | None


def _round(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """``a`` to :data:`DECIMALS` decimals for JSON, leaving values too large to have decimals (and NaN or
    inf, which JSON writes as null) as they are, so a finite value stays finite on the wire."""
    if np.abs(a).max(initial=0.0) < _ROUND_LIMIT:  # the usual case: one check, one rounding
        return np.round(a, DECIMALS)
    big = ~(np.abs(a) < _ROUND_LIMIT)
    out = a.copy()
    out[big] = 0.0  # rounded harmlessly, then put back
    out = np.round(out, DECIMALS)
    out[big] = a[big]
    return out


def _check_pid(performer: str) -> None:
    if not performer_id_ok(performer):
        shown = performer[:40] + ("..." if len(performer) > 40 else "") if isinstance(performer, str) else performer
        raise ValueError(f"{_BAD_PID} (got {shown!r})")


def encode_hello(performer: str, skeleton: Skeleton, fps: float | None, lookahead_ms: float | None = None,
                 extra: dict[str, Any] | None = None) -> bytes:
    _check_pid(performer)
    body: dict[str, Any] = {
        "v": VERSION,
        "type": "hello",
        "performer": performer,
        "fps": fps,
        "skeleton": {
            "joints": list(skeleton.names),
            "parents": list(skeleton.parents),
            "offsets": _round(skeleton.offsets).tolist(),
            "curves": list(skeleton.curve_names),
            "positions": skeleton.has_positions,
            "convention": skeleton.convention,
            "unit_m": skeleton.unit_m,
        },
    }
    if lookahead_ms is not None:
        body["lookahead_ms"] = round(lookahead_ms, 3)
    if extra:
        body.update(extra)
    return orjson.dumps(body)


def encode_frame_json(performer: str, seq: int, frame: Frame) -> bytes:
    _check_pid(performer)
    body: dict[str, Any] = {
        "v": VERSION,
        "type": "frame",
        "performer": performer,
        "seq": seq,
        "t": frame.time,
    }
    lay = frame.layout
    row = _round(frame.data)  # the packed row once, then views of it (one rounding, not four)
    body["root"] = row[lay.root]
    body["rot"] = row[lay.rot].reshape(lay.n_joints, 4)
    if lay.pos is not None:
        body["pos"] = row[lay.pos].reshape(lay.n_joints, 3)
    if lay.n_curves:
        body["curves"] = row[lay.curves]
    return orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY)


def encode_frame_binary(performer: str, seq: int, frame: Frame) -> bytes:
    _check_pid(performer)
    pid = performer.encode("utf-8")
    lay = frame.layout
    flags = (1 if lay.pos is not None else 0) | (2 if lay.n_curves else 0)
    head = _HEAD.pack(MAGIC, VERSION, 1, flags, seq & 0xFFFFFFFF, frame.time, lay.n_joints, lay.n_curves, len(pid))
    pad = b"\x00" * (-(len(head) + len(pid)) % 4)
    return head + pid + pad + frame.data.astype("<f4").tobytes()


FORMATS: Final = ("json", "binary")


def encode_frame(fmt: str, performer: str, seq: int, frame: Frame) -> bytes:
    """A frame in ``fmt``: ``"json"`` (text) or ``"binary"``."""
    return encode_frame_binary(performer, seq, frame) if fmt == "binary" else encode_frame_json(performer, seq, frame)


def _decode_binary(data: bytes) -> FrameMessage:
    if len(data) < _HEAD.size:
        raise DecodeError("binary frame shorter than its header", len(data))
    magic, version, kind, flags, seq, t, j, c, n = _HEAD.unpack_from(data)
    if magic != MAGIC:
        raise DecodeError("binary frame does not start with b'SF'", 0)
    if version != VERSION or kind != 1:
        raise DecodeError(f"binary version {version} kind {kind} not supported (version 1, kind 1)", 2)
    if not math.isfinite(t):  # as the JSON form: a frame without a usable time is malformed
        raise DecodeError("t must be a finite number of seconds", 12)
    if not 1 <= n <= MAX_PERFORMER_ID_BYTES:
        raise DecodeError(f"{_BAD_PID}, got {n} bytes", 24)
    at = _HEAD.size + n
    if at > len(data):
        raise DecodeError("performer id runs past the end", _HEAD.size)
    try:
        pid = data[_HEAD.size : at].decode("utf-8")
    except UnicodeDecodeError:
        raise DecodeError("performer id is not UTF-8", _HEAD.size) from None
    at += -at % 4
    width = 3 + 4 * j + (3 * j if flags & 1 else 0) + (c if flags & 2 else 0)
    if len(data) - at != 4 * width:
        raise DecodeError(f"binary frame body is {len(data) - at} bytes, expected {4 * width}", at)
    vals = np.frombuffer(data, dtype="<f4", offset=at).astype(np.float64)
    rot = vals[3 : 3 + 4 * j].reshape(j, 4)
    pos = vals[3 + 4 * j : 3 + 7 * j].reshape(j, 3) if flags & 1 else None
    curves = vals[width - c :] if flags & 2 else None
    return FrameMessage(pid, seq, t, vals[0:3], rot, pos, curves)


def _array(obj: Any, shape: tuple[int, ...], what: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(obj, dtype=np.float64)
    except (TypeError, ValueError):
        raise DecodeError(f"{what} must be numbers", 0) from None
    if arr.shape != shape:
        raise DecodeError(f"{what} has shape {arr.shape}, expected {shape}", 0)
    return arr


def decode_message(data: bytes | str, joints: int | None = None, curves: int | None = None) -> Hello | FrameMessage:
    """A ``hello`` or a ``frame`` (JSON text or binary). ``joints``/``curves`` check a JSON frame's shape
    against the stream's hello."""
    if isinstance(data, bytes) and data[:2] == MAGIC:
        return _decode_binary(data)
    try:
        msg = orjson.loads(data)
    except orjson.JSONDecodeError as e:
        raise DecodeError(f"not JSON: {e}", 0) from None
    if not isinstance(msg, dict):
        raise DecodeError("a message is a JSON object", 0)
    if msg.get("v") != VERSION:
        raise DecodeError(f"unsupported schema version {msg.get('v')!r} (this service speaks v1)", 0)
    kind = msg.get("type")
    pid = msg.get("performer")
    if not performer_id_ok(pid):
        raise DecodeError(_BAD_PID, 0)
    assert isinstance(pid, str)
    if kind == "hello":
        return _hello(msg, pid)
    if kind == "frame":
        seq, t = msg.get("seq"), msg.get("t")
        if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq <= MAX_SEQ:
            raise DecodeError(f"seq must be an integer in [0, {MAX_SEQ}]", 0)
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
            raise DecodeError("t must be a finite number of seconds", 0)
        rot_raw = msg.get("rot")
        j = joints if joints is not None else (len(rot_raw) if isinstance(rot_raw, list) else -1)
        rot = _array(rot_raw, (j, 4), "rot")
        root = _array(msg.get("root", [0.0, 0.0, 0.0]), (3,), "root")
        pos = _array(msg["pos"], (j, 3), "pos") if "pos" in msg else None
        cur = None
        if "curves" in msg:
            c = curves if curves is not None else (len(msg["curves"]) if isinstance(msg["curves"], list) else -1)
            cur = _array(msg["curves"], (c,), "curves")
        return FrameMessage(pid, seq, float(t), root, rot, pos, cur)
    raise DecodeError(f"unknown message type {kind!r} (hello or frame)", 0)


def _hello(msg: dict[str, Any], pid: str) -> Hello:
    sk = msg.get("skeleton")
    if not isinstance(sk, dict):
        raise DecodeError("hello needs a skeleton object", 0)
    names = sk.get("joints")
    parents = sk.get("parents")
    if (not isinstance(names, list) or not names or len(names) > MAX_JOINTS
            or not all(isinstance(n, str) for n in names)):
        raise DecodeError(f"skeleton.joints must be 1..{MAX_JOINTS} names", 0)
    if not isinstance(parents, list) or len(parents) != len(names) or not all(
            isinstance(p, int) and not isinstance(p, bool) for p in parents):
        raise DecodeError("skeleton.parents must be one integer per joint", 0)
    offsets = _array(sk.get("offsets", [[0.0, 0.0, 0.0]] * len(names)), (len(names), 3), "skeleton.offsets")
    if not np.isfinite(offsets).all():  # a rest pose is no pose value: it must be usable (null reads as NaN)
        raise DecodeError("skeleton.offsets must be finite numbers", 0)
    curves = sk.get("curves", [])
    if not isinstance(curves, list) or len(curves) > MAX_CURVES or not all(isinstance(c, str) for c in curves):
        raise DecodeError(f"skeleton.curves must be at most {MAX_CURVES} names", 0)
    fps = msg.get("fps")
    if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 1 <= fps <= 1000):
        raise DecodeError("fps must be a number in [1, 1000] or null", 0)
    # the rest of the skeleton exactly as the schema types it, so a hello re-encodes to one that decodes
    positions, unit_m, convention = sk.get("positions", False), sk.get("unit_m", 1.0), sk.get("convention", "unity")
    if not isinstance(positions, bool):
        raise DecodeError("skeleton.positions must be true or false", 0)
    if isinstance(unit_m, bool) or not isinstance(unit_m, (int, float)) or not 0 < unit_m < math.inf:
        raise DecodeError("skeleton.unit_m must be a positive number of metres per unit", 0)
    if not isinstance(convention, str):
        raise DecodeError("skeleton.convention must be a string", 0)
    try:
        skeleton = Skeleton(tuple(names), tuple(parents), offsets, tuple(curves), positions, float(unit_m), 1,
                            convention)
    except (FrameError, TypeError, ValueError) as e:
        raise DecodeError(f"bad skeleton: {e}", 0) from None
    return Hello(pid, skeleton, None if fps is None else float(fps))


def skeleton_from_hello(hello: Hello) -> Skeleton:
    return hello.skeleton


def frame_from_message(msg: FrameMessage, layout: Layout) -> Frame:
    """A packed frame for ``layout`` (from the stream's hello). Raises :class:`DecodeError` on a
    shape mismatch."""
    j, c = layout.n_joints, layout.n_curves
    if msg.rot.shape != (j, 4):
        raise DecodeError(f"frame has {len(msg.rot)} joints, the hello said {j}", 0)
    if c and (msg.curves is None or len(msg.curves) != c):
        raise DecodeError(f"frame needs {c} curves", 0)
    if layout.pos is not None and msg.pos is None:
        pos = None
    else:
        pos = msg.pos
    block = FrameBlock.from_arrays(layout, [msg.t], msg.root, msg.rot, pos, msg.curves if c else None)
    return block.frame(0)
