"""OSC 1.0 — a complete, pure decoder and encoder (no sockets, no clock).

Spec: "The Open Sound Control 1.0 Specification" (opensoundcontrol.stanford.edu). Everything is
big-endian and 4-byte aligned. An OSC packet is a message or a bundle:

* message: address pattern (OSC-string starting ``/``), type tag string (OSC-string starting ``,``),
  then the arguments the tags describe;
* bundle: ``#bundle\\0``, an 8-byte NTP timetag, then elements, each an int32 size (a multiple of 4)
  followed by a message or a bundle — bundles nest.

Type tags: required ``i f s b``; optional ``h t d S c r m T F N I`` and ``[ ]`` for arrays. An OSC-string
is the bytes followed by 1–4 NULs up to a multiple of 4.

:func:`decode` raises :class:`~stream_filter.errors.DecodeError` (with the byte offset and the reason)
for anything malformed, and nothing else — a fuzz test holds it to that. A message with a type tag this
spec does not define cannot be measured, so it is rejected too; inside a bundle only that element is
dropped (its size is known) and reported in :attr:`Packet.skipped`.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

from stream_filter.errors import DecodeError

__all__ = [
    "Message",
    "Bundle",
    "Packet",
    "TimeTag",
    "Blob",
    "Symbol",
    "Char",
    "RGBA",
    "Midi",
    "Infinitum",
    "IMMEDIATELY",
    "decode",
    "iter_messages",
    "encode_message",
    "encode_bundle",
    "encode_string",
    "MAX_DEPTH",
]

BUNDLE_TAG: Final = b"#bundle\x00"
IMMEDIATELY: Final = 1
#: nesting limit for bundles: deep nesting is legal but a hostile packet could recurse without bound
MAX_DEPTH: Final = 16

_I32 = struct.Struct(">i")
_U32 = struct.Struct(">I")
_F32 = struct.Struct(">f")
_I64 = struct.Struct(">q")
_U64 = struct.Struct(">Q")
_F64 = struct.Struct(">d")


class TimeTag(int):
    """An NTP timetag argument (``t``): 32.32 fixed point seconds since 1900; 1 means "immediately"."""


class Blob(bytes):
    """A blob argument (``b``)."""


class Symbol(str):
    """An alternate string (``S``)."""


class Char(str):
    """An ASCII character (``c``)."""


@dataclass(frozen=True)
class RGBA:
    """A 32-bit RGBA colour (``r``)."""

    r: int
    g: int
    b: int
    a: int


@dataclass(frozen=True)
class Midi:
    """A 4-byte MIDI message (``m``): port id, status, data1, data2."""

    port: int
    status: int
    data1: int
    data2: int


class _InfinitumType:
    _instance: _InfinitumType | None = None

    def __new__(cls) -> _InfinitumType:
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "Infinitum"


Infinitum: Final = _InfinitumType()


@dataclass(frozen=True)
class Message:
    """A decoded message. ``start``/``end`` locate its bytes in the datagram, so a relay can forward a
    message it does not understand unchanged."""

    address: str
    tags: str  # without the leading comma
    args: tuple[Any, ...]
    start: int = 0
    end: int = 0


@dataclass(frozen=True)
class Bundle:
    timetag: int
    elements: tuple[Message | Bundle, ...]
    start: int = 0
    end: int = 0


@dataclass(frozen=True)
class Packet:
    """The result of :func:`decode`: the top-level element and the bundle elements that were dropped
    for an unknown type tag (offset, reason)."""

    root: Message | Bundle
    skipped: tuple[tuple[int, str], ...] = field(default=())


def _string(data: bytes, at: int, end: int, what: str) -> tuple[str, int]:
    nul = data.find(b"\x00", at, end)
    if nul < 0:
        raise DecodeError(f"{what} is not NUL-terminated", at)
    stop = (nul + 4) & ~3  # 1–4 NULs up to the next multiple of 4
    if stop > end:
        raise DecodeError(f"{what} padding runs past the end", nul)
    if data[nul:stop].strip(b"\x00"):
        raise DecodeError(f"{what} padding is not NUL", nul)
    try:
        return data[at:nul].decode("utf-8"), stop
    except UnicodeDecodeError:
        raise DecodeError(f"{what} is not valid UTF-8", at) from None


def _need(end: int, at: int, n: int, what: str) -> None:
    if at + n > end:
        raise DecodeError(f"{what} needs {n} bytes, {max(end - at, 0)} left", at)


def _args(data: bytes, tags: str, at: int, end: int) -> tuple[tuple[Any, ...], int]:
    out: list[Any] = []
    stack: list[list[Any]] = []
    cur = out
    for tag in tags:
        if tag == "f":
            _need(end, at, 4, "float32")
            cur.append(_F32.unpack_from(data, at)[0])
            at += 4
        elif tag == "i":
            _need(end, at, 4, "int32")
            cur.append(_I32.unpack_from(data, at)[0])
            at += 4
        elif tag in "sS":
            s, at = _string(data, at, end, "string argument")
            cur.append(Symbol(s) if tag == "S" else s)
        elif tag == "b":
            _need(end, at, 4, "blob size")
            size = _I32.unpack_from(data, at)[0]
            if size < 0:
                raise DecodeError("negative blob size", at)
            stop = at + 4 + ((size + 3) & ~3)
            if stop > end:
                raise DecodeError(f"blob of {size} bytes runs past the end", at)
            cur.append(Blob(data[at + 4 : at + 4 + size]))
            at = stop
        elif tag == "d":
            _need(end, at, 8, "float64")
            cur.append(_F64.unpack_from(data, at)[0])
            at += 8
        elif tag == "h":
            _need(end, at, 8, "int64")
            cur.append(_I64.unpack_from(data, at)[0])
            at += 8
        elif tag == "t":
            _need(end, at, 8, "timetag")
            cur.append(TimeTag(_U64.unpack_from(data, at)[0]))
            at += 8
        elif tag == "c":
            _need(end, at, 4, "char")
            cur.append(Char(chr(_U32.unpack_from(data, at)[0] & 0x10FFFF)))
            at += 4
        elif tag == "r":
            _need(end, at, 4, "RGBA colour")
            cur.append(RGBA(*data[at : at + 4]))
            at += 4
        elif tag == "m":
            _need(end, at, 4, "MIDI message")
            cur.append(Midi(*data[at : at + 4]))
            at += 4
        elif tag == "T":
            cur.append(True)
        elif tag == "F":
            cur.append(False)
        elif tag == "N":
            cur.append(None)
        elif tag == "I":
            cur.append(Infinitum)
        elif tag == "[":
            inner: list[Any] = []
            cur.append(inner)
            stack.append(cur)
            cur = inner
        elif tag == "]":
            if not stack:
                raise DecodeError("']' without '[' in the type tags", at)
            cur = stack.pop()
        else:
            raise DecodeError(f"unknown type tag {tag!r}", at)
    if stack:
        raise DecodeError("'[' without ']' in the type tags", at)
    return tuple(_freeze(a) for a in out), at


def _freeze(a: Any) -> Any:
    return tuple(_freeze(x) for x in a) if isinstance(a, list) else a


def _message(data: bytes, at: int, end: int) -> Message:
    start = at
    if at >= end or data[at] != 0x2F:  # '/'
        raise DecodeError("address does not start with '/'", at)
    address, at = _string(data, at, end, "address")
    if at >= end:
        raise DecodeError("missing type tag string", at)
    if data[at] != 0x2C:  # ','
        raise DecodeError("type tag string does not start with ','", at)
    tags, at = _string(data, at, end, "type tags")
    args, at = _args(data, tags[1:], at, end)
    if at != end:
        raise DecodeError(f"{end - at} bytes after the last argument", at)
    return Message(address, tags[1:], args, start, end)


def _bundle(data: bytes, at: int, end: int, depth: int, skipped: list[tuple[int, str]]) -> Bundle:
    start = at
    if depth > MAX_DEPTH:
        raise DecodeError(f"bundles nested deeper than {MAX_DEPTH}", at)
    _need(end, at, 16, "bundle header")
    timetag = _U64.unpack_from(data, at + 8)[0]
    at += 16
    elements: list[Message | Bundle] = []
    while at < end:
        _need(end, at, 4, "bundle element size")
        size = _I32.unpack_from(data, at)[0]
        if size <= 0 or size % 4:
            raise DecodeError(f"bundle element size {size} is not a positive multiple of 4", at)
        if at + 4 + size > end:
            raise DecodeError(f"bundle element of {size} bytes runs past the end", at)
        el_start, el_end = at + 4, at + 4 + size
        if data[el_start : el_start + 8] == BUNDLE_TAG:
            elements.append(_bundle(data, el_start, el_end, depth + 1, skipped))
        else:
            try:
                elements.append(_message(data, el_start, el_end))
            except DecodeError as e:
                if not e.reason.startswith("unknown type tag"):
                    raise
                skipped.append((e.offset, e.reason))
        at = el_end
    return Bundle(timetag, tuple(elements), start, end)


def decode(data: bytes) -> Packet:
    """Decode one OSC packet (a UDP datagram). Raises only :class:`DecodeError`."""
    if len(data) == 0:
        raise DecodeError("empty packet", 0)
    if len(data) % 4:
        raise DecodeError(f"packet length {len(data)} is not a multiple of 4", len(data))
    skipped: list[tuple[int, str]] = []
    if data[:8] == BUNDLE_TAG:
        return Packet(_bundle(data, 0, len(data), 0, skipped), tuple(skipped))
    return Packet(_message(data, 0, len(data)))


def iter_messages(element: Message | Bundle) -> Iterator[Message]:
    """Messages depth-first, in order."""
    if isinstance(element, Message):
        yield element
        return
    for el in element.elements:
        yield from iter_messages(el)


# --- encoding -------------------------------------------------------------------------------------------
def encode_string(s: str) -> bytes:
    b = s.encode("utf-8")
    if b"\x00" in b:
        raise ValueError("OSC strings cannot contain NUL")
    return b + b"\x00" * (4 - len(b) % 4)


def _tag_and_bytes(a: Any) -> tuple[str, bytes]:
    if a is True:
        return "T", b""
    if a is False:
        return "F", b""
    if a is None:
        return "N", b""
    if a is Infinitum:
        return "I", b""
    if isinstance(a, TimeTag):
        return "t", _U64.pack(int(a))
    if isinstance(a, int):
        if -(2**31) <= a < 2**31:
            return "i", _I32.pack(a)
        return "h", _I64.pack(a)
    if isinstance(a, float):
        return "f", _F32.pack(a)
    if isinstance(a, Char):
        return "c", _U32.pack(ord(a))
    if isinstance(a, Symbol):
        return "S", encode_string(a)
    if isinstance(a, str):
        return "s", encode_string(a)
    if isinstance(a, (bytes, bytearray)):
        return "b", _I32.pack(len(a)) + bytes(a) + b"\x00" * (-len(a) % 4)
    if isinstance(a, RGBA):
        return "r", bytes((a.r, a.g, a.b, a.a))
    if isinstance(a, Midi):
        return "m", bytes((a.port, a.status, a.data1, a.data2))
    if isinstance(a, (list, tuple)):
        tags, body = "[", b""
        for x in a:
            t, b = _tag_and_bytes(x)
            tags += t
            body += b
        return tags + "]", body
    raise TypeError(f"cannot encode {type(a).__name__} as an OSC argument")


def encode_message(address: str, args: Sequence[Any] = (), tags: str | None = None) -> bytes:
    """Encode a message. Python ``float`` becomes ``f`` (float32) and ``int`` becomes ``i`` unless
    ``tags`` (without the comma) says otherwise (``d`` for a float64, ``h`` for an int64)."""
    if not address.startswith("/"):
        raise ValueError("an OSC address starts with '/'")
    if tags is None:
        parts = [_tag_and_bytes(a) for a in args]
        tag_str = "".join(t for t, _ in parts)
        body = b"".join(b for _, b in parts)
    else:
        tag_str, body = tags, b""
        flat = list(args)
        for t in tags:
            if t in "[]TFNI":
                continue
            a = flat.pop(0)
            if t == "f":
                body += _F32.pack(float(a))
            elif t == "d":
                body += _F64.pack(float(a))
            elif t == "i":
                body += _I32.pack(int(a))
            elif t == "h":
                body += _I64.pack(int(a))
            else:
                body += _tag_and_bytes(a)[1]
    return encode_string(address) + encode_string("," + tag_str) + body


def encode_bundle(elements: Sequence[bytes], timetag: int = IMMEDIATELY) -> bytes:
    """A bundle of already-encoded messages or bundles."""
    out = [BUNDLE_TAG, _U64.pack(timetag)]
    for el in elements:
        out.append(_I32.pack(len(el)))
        out.append(el)
    return b"".join(out)
