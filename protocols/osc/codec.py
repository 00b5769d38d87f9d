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

Limits. OSC 1.0 sets no bound on nesting, but a hostile datagram can nest as deep as its bytes allow (a
64 KiB datagram holds 65,000 ``[`` tags), and anything that walks such a value recursively would end in
a ``RecursionError``. So nesting is bounded, and going past a bound is a :class:`DecodeError` like any
other malformation:

* :data:`MAX_DEPTH` (16): bundles inside bundles;
* :data:`MAX_ARRAY_DEPTH` (16): arrays (``[`` … ``]``) inside arrays of one message.

No sender we know of uses either beyond two levels (VMC uses no arrays at all). Nothing here recurses
on a message's arguments: arrays are built with an explicit stack, and :func:`iter_messages` and the
encoder walk iteratively too, so the bounds are policy, not a guard against the interpreter's stack.
The encoder refuses values it could not decode (arrays nested deeper than :data:`MAX_ARRAY_DEPTH`,
bundles deeper than :data:`MAX_DEPTH`) with :class:`ValueError`, so whatever it writes decodes again.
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
    "encode_packet",
    "MAX_DEPTH",
    "MAX_ARRAY_DEPTH",
]

BUNDLE_TAG: Final = b"#bundle\x00"
IMMEDIATELY: Final = 1
#: nesting limit for bundles: deep nesting is legal but a hostile packet could recurse without bound
MAX_DEPTH: Final = 16
#: nesting limit for arrays (``[``) within one message's type tags — legal in OSC 1.0 to any depth, but a
#: 4 KiB datagram of ``[[[[...`` must not cost more than it is worth (see the module docstring)
MAX_ARRAY_DEPTH: Final = 16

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
            # OSC 1.0: "[" indicates the beginning of an array; the tags up to the matching "]" are its
            # elements. An explicit stack, bounded by MAX_ARRAY_DEPTH, instead of recursion.
            if len(stack) >= MAX_ARRAY_DEPTH:
                raise DecodeError(f"arrays nested deeper than {MAX_ARRAY_DEPTH}", at)
            stack.append(cur)
            cur = []
        elif tag == "]":
            if not stack:
                raise DecodeError("']' without '[' in the type tags", at)
            done = tuple(cur)  # an array is frozen when it closes, so no second (recursive) pass is needed
            cur = stack.pop()
            cur.append(done)
        else:
            raise DecodeError(f"unknown type tag {tag!r}", at)
    if stack:
        raise DecodeError("'[' without ']' in the type tags", at)
    return tuple(out), at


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
    """Messages depth-first, in order (walked with an explicit stack: a bundle built by hand may nest
    deeper than :func:`decode` allows)."""
    stack: list[Iterator[Message | Bundle]] = [iter((element,))]
    while stack:
        el = next(stack[-1], None)
        if el is None:
            stack.pop()
        elif isinstance(el, Message):
            yield el
        else:
            stack.append(iter(el.elements))


# --- encoding -------------------------------------------------------------------------------------------
def encode_string(s: str) -> bytes:
    b = s.encode("utf-8")
    if b"\x00" in b:
        raise ValueError("OSC strings cannot contain NUL")
    return b + b"\x00" * (4 - len(b) % 4)


_END: Final = object()  # an exhausted iterator's marker
_NO_BYTES: Final = {"T": True, "F": False, "N": None, "I": Infinitum}  # the tags that carry no bytes


def _scalar(a: Any) -> tuple[str, bytes]:
    """Tag and bytes of one non-array argument, its tag inferred from its Python type."""
    if a is True:
        return "T", b""
    if a is False:
        return "F", b""
    if a is None:
        return "N", b""
    if a is Infinitum:
        return "I", b""
    if isinstance(a, TimeTag):
        return "t", _pack(_U64, int(a), "timetag")
    if isinstance(a, int):
        if -(2**31) <= a < 2**31:
            return "i", _I32.pack(a)
        return "h", _pack(_I64, a, "int64")
    if isinstance(a, float):
        return "f", _pack(_F32, a, "float32")
    if isinstance(a, Char):
        if len(a) != 1:
            raise ValueError(f"an OSC char is one character, not {len(a)}")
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
    raise TypeError(f"cannot encode {type(a).__name__} as an OSC argument")


def _pack(fmt: struct.Struct, value: Any, what: str) -> bytes:
    try:
        return fmt.pack(value)
    except (struct.error, OverflowError):
        raise ValueError(f"{value!r} does not fit an OSC {what}") from None


def _typed(tag: str, a: Any) -> bytes:
    """Bytes of one argument for an explicit tag."""
    if tag == "f":
        return _pack(_F32, float(a), "float32")
    if tag == "d":
        return _pack(_F64, float(a), "float64")
    if tag == "i":
        return _pack(_I32, int(a), "int32")
    if tag == "h":
        return _pack(_I64, int(a), "int64")
    if tag == "t":
        return _pack(_U64, int(a), "timetag")
    if tag in "sS":
        if not isinstance(a, str):
            raise TypeError(f"type tag {tag!r} needs a str, got {type(a).__name__}")
        return encode_string(a)
    if tag == "c":
        return _scalar(Char(a))[1]
    want: dict[str, type | tuple[type, ...]] = {"b": (bytes, bytearray), "r": RGBA, "m": Midi}
    if tag in want:
        if not isinstance(a, want[tag]):
            raise TypeError(f"type tag {tag!r} needs {want[tag]}, got {type(a).__name__}")
        return _scalar(a)[1]
    raise ValueError(f"unknown type tag {tag!r}")


def _infer(args: Sequence[Any]) -> tuple[str, bytes]:
    """Type tags and bytes for ``args``, tags inferred; lists and tuples are arrays (walked with an
    explicit stack, and refused past :data:`MAX_ARRAY_DEPTH`, which the decoder would reject)."""
    tags: list[str] = []
    body: list[bytes] = []
    stack: list[Iterator[Any]] = [iter(args)]
    while stack:
        a = next(stack[-1], _END)
        if a is _END:
            stack.pop()
            if stack:
                tags.append("]")
        elif isinstance(a, (list, tuple)):
            if len(stack) > MAX_ARRAY_DEPTH:
                raise ValueError(f"arrays nested deeper than {MAX_ARRAY_DEPTH} cannot be decoded")
            tags.append("[")
            stack.append(iter(a))
        else:
            t, b = _scalar(a)
            tags.append(t)
            body.append(b)
    return "".join(tags), b"".join(body)


def _explicit(tags: str, args: Sequence[Any]) -> bytes:
    """Bytes for ``args`` under explicit ``tags``.

    ``T F N I`` carry no bytes: their argument may be left out (or given as ``True``, ``False``, ``None``,
    ``Infinitum``, which is consumed), so both a hand-written ``("Ti", [5])`` and a decoded message's own
    ``(m.tags, m.args)`` encode. An array's elements may come as one nested list or tuple (as
    :func:`decode` returns them) or flat among the other arguments."""
    body: list[bytes] = []
    # per open array: the sequence being read, the read position, and whether the array came nested
    stack: list[tuple[Sequence[Any], int, bool]] = []
    seq, pos, nested = args, 0, False
    for t in tags:
        if t in _NO_BYTES:
            if pos < len(seq) and seq[pos] is _NO_BYTES[t]:
                pos += 1
        elif t == "[":
            if len(stack) >= MAX_ARRAY_DEPTH:
                raise ValueError(f"arrays nested deeper than {MAX_ARRAY_DEPTH} cannot be decoded")
            if pos < len(seq) and isinstance(seq[pos], (list, tuple)):
                stack.append((seq, pos + 1, nested))
                seq, pos, nested = seq[pos], 0, True
            else:
                stack.append((seq, pos, False))
        elif t == "]":
            if not stack:
                raise ValueError("']' without '[' in the type tags")
            if nested and pos != len(seq):
                raise ValueError(f"{len(seq) - pos} array elements left over for the type tags")
            if nested:
                seq, pos, nested = stack.pop()
            else:
                _, _, nested = stack.pop()
        else:
            if pos >= len(seq):
                raise ValueError(f"type tags {tags!r} need more arguments than were given")
            body.append(_typed(t, seq[pos]))
            pos += 1
    if stack:
        raise ValueError("'[' without ']' in the type tags")
    if pos != len(seq):
        raise ValueError(f"{len(seq) - pos} arguments left over for the type tags {tags!r}")
    return b"".join(body)


def encode_message(address: str, args: Sequence[Any] = (), tags: str | None = None) -> bytes:
    """Encode a message. Python ``float`` becomes ``f`` (float32) and ``int`` becomes ``i`` (``h`` past
    int32) unless ``tags`` (without the comma) says otherwise (``d`` for a float64, ``h`` for an int64;
    see :func:`_explicit` for how arguments line up with explicit tags). Raises :class:`ValueError` or
    :class:`TypeError` for what cannot be encoded."""
    if not address.startswith("/"):
        raise ValueError("an OSC address starts with '/'")
    if tags is None:
        tag_str, body = _infer(args)
    else:
        tag_str, body = tags, _explicit(tags, args)
    return encode_string(address) + encode_string("," + tag_str) + body


def encode_packet(root: Message | Bundle) -> bytes:
    """The inverse of :func:`decode`: a message with its own tags, or a bundle with its timetag and
    elements (elements :func:`decode` skipped are not in ``root`` and so are not written). Bundles deeper
    than :data:`MAX_DEPTH` are refused with :class:`ValueError`: the decoder would reject them."""
    if isinstance(root, Message):
        return encode_message(root.address, root.args, root.tags)

    def bundle(b: Bundle, depth: int) -> bytes:  # recursion bounded by MAX_DEPTH
        if depth > MAX_DEPTH:
            raise ValueError(f"bundles nested deeper than {MAX_DEPTH} cannot be decoded")
        return encode_bundle([encode_message(el.address, el.args, el.tags) if isinstance(el, Message)
                              else bundle(el, depth + 1) for el in b.elements], b.timetag)

    return bundle(root, 0)


def encode_bundle(elements: Sequence[bytes], timetag: int = IMMEDIATELY) -> bytes:
    """A bundle of already-encoded messages or bundles."""
    out = [BUNDLE_TAG, _U64.pack(timetag)]
    for el in elements:
        out.append(_I32.pack(len(el)))
        out.append(el)
    return b"".join(out)
