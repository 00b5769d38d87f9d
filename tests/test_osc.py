"""The OSC codec against python-osc (an independent implementation), plus a fuzz test of the decoder."""

from __future__ import annotations

import contextlib
import math
import re
import struct
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.osc_packet import OscPacket

from protocols.osc import codec as osc
from protocols.vmc.codec import VmcDecoder
from stream_filter.errors import DecodeError

F32 = st.floats(width=32, allow_nan=False)
ADDRESS = st.from_regex(r"/[A-Za-z0-9_]{1,12}(/[A-Za-z0-9_]{1,12}){0,3}", fullmatch=True)
TEXT = st.text(st.characters(min_codepoint=1, max_codepoint=0x2FFF, exclude_categories=("Cs",)), max_size=20)

# (python-osc builder type, value) pairs for every type both implementations understand
SCALAR = st.one_of(
    st.tuples(st.just("i"), st.integers(-(2**31), 2**31 - 1)),
    st.tuples(st.just("h"), st.integers(-(2**63), 2**63 - 1)),
    st.tuples(st.just("f"), F32),
    st.tuples(st.just("d"), st.floats(allow_nan=False)),
    st.tuples(st.just("s"), TEXT),
    st.tuples(st.just("b"), st.binary(min_size=1, max_size=40)),  # python-osc cannot build an empty blob
    st.tuples(st.just("r"), st.integers(0, 2**32 - 1)),
    st.tuples(st.just("m"), st.tuples(*[st.integers(0, 255)] * 4)),
    st.tuples(st.just("T"), st.just(True)),
    st.tuples(st.just("F"), st.just(False)),
    st.tuples(st.just("N"), st.just(None)),
)
ARG = st.one_of(SCALAR, st.lists(SCALAR, max_size=4).map(lambda xs: ("[", xs)))


def _build(address: str, args: list[tuple[str, Any]]) -> bytes:
    b = OscMessageBuilder(address)

    for k, v in args:
        if k == "[":  # python-osc takes an array as a list of values with a list of types
            b.add_arg([x for _, x in v], [t for t, _ in v])
        else:
            b.add_arg(v, k)
    return b.build().dgram


def _normal(v: Any) -> Any:
    """Ours in python-osc's terms."""
    if isinstance(v, osc.RGBA):
        return (v.r << 24) | (v.g << 16) | (v.b << 8) | v.a
    if isinstance(v, osc.Midi):
        return (v.port, v.status, v.data1, v.data2)
    if isinstance(v, tuple):
        return [_normal(x) for x in v]
    if isinstance(v, bytes):
        return bytes(v)
    return v


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, list) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return (bool(a == b) and type(a) is type(b)) or (isinstance(a, int) and isinstance(b, int) and a == b)


def _python_osc_messages(data: bytes) -> list[Any]:
    return [m.message for m in OscPacket(data).messages]


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ADDRESS, st.lists(ARG, max_size=8))
def test_decoder_agrees_with_python_osc_on_messages(address: str, args: list[tuple[str, Any]]) -> None:
    data = _build(address, args)
    ours = osc.decode(data).root
    theirs = _python_osc_messages(data)[0]
    assert isinstance(ours, osc.Message)
    assert ours.address == theirs.address
    assert _same([_normal(a) for a in ours.args], list(theirs.params))
    assert (ours.start, ours.end) == (0, len(data))


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.recursive(
    st.lists(st.tuples(ADDRESS, st.lists(SCALAR, max_size=5)), min_size=1, max_size=4),
    lambda inner: st.lists(inner, min_size=1, max_size=3),
    max_leaves=6,
), st.sampled_from([IMMEDIATELY, 1.7e9, 1_800_000_000.25]))
def test_decoder_agrees_with_python_osc_on_nested_bundles(tree: Any, timetag: float) -> None:
    def build(node: Any) -> bytes:
        b = OscBundleBuilder(timetag)
        for item in node:
            if isinstance(item, tuple):
                m = OscMessageBuilder(item[0])
                for k, v in item[1]:
                    m.add_arg(v, k)
                b.add_content(m.build())
            else:
                b.add_content(OscBundle(build(item)))
        return b.build().dgram

    data = build(tree)
    ours = list(osc.iter_messages(osc.decode(data).root))
    theirs = _python_osc_messages(data)
    assert [m.address for m in ours] == [m.address for m in theirs]
    for a, b in zip(ours, theirs, strict=True):
        assert _same([_normal(x) for x in a.args], list(b.params))
        # every message's span is the exact bytes of that message
        assert osc.decode(data[a.start : a.end]).root.address == a.address  # type: ignore[union-attr]


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ADDRESS, st.lists(SCALAR, max_size=8))
def test_python_osc_parses_our_encoder_to_the_same_values(address: str, args: list[tuple[str, Any]]) -> None:
    ours_args: list[Any] = []
    tags = ""
    for k, v in args:
        tags += k
        if k == "r":
            ours_args.append(osc.RGBA((v >> 24) & 255, (v >> 16) & 255, (v >> 8) & 255, v & 255))
        elif k == "m":
            ours_args.append(osc.Midi(*v))
        elif k not in "TFN":
            ours_args.append(v)
    data = osc.encode_message(address, ours_args, tags) if tags else osc.encode_message(address)
    theirs = _python_osc_messages(data)[0]
    expected = [v for _, v in args]
    assert theirs.address == address
    assert _same(list(theirs.params), [(struct.unpack(">f", struct.pack(">f", v))[0] if k == "f" else v)
                                       for (k, _), v in zip(args, expected, strict=True)])


def test_types_python_osc_does_not_know() -> None:
    data = (osc.encode_string("/x") + osc.encode_string(",SctI") + osc.encode_string("sym")
            + struct.pack(">I", ord("A")) + struct.pack(">Q", 1))
    m = osc.decode(data).root
    assert isinstance(m, osc.Message)
    assert m.args == ("sym", "A", 1, osc.Infinitum)
    assert isinstance(m.args[0], osc.Symbol) and isinstance(m.args[2], osc.TimeTag)
    assert osc.decode(osc.encode_message("/x", [osc.Symbol("a"), osc.Char("z"), osc.TimeTag(7)])).root.args == (
        "a", "z", 7)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "empty"),
        (b"/ab", "multiple of 4"),
        (b"abc\x00", "start with '/'"),
        (b"/abc", "NUL-terminated"),
        (b"/ab\x00", "missing type tag"),
        (b"/ab\x00i\x00\x00\x00", "does not start with ','"),
        (b"/ab\x00,i\x00\x00", "int32 needs 4 bytes"),
        (b"/ab\x00,q\x00\x00", "unknown type tag"),
        (b"/ab\x00,[\x00\x00", "'[' without ']'"),
        (b"/ab\x00,]\x00\x00", "']' without '['"),
        (b"/ab\x00,b\x00\x00\x00\x00\x00\x10", "runs past the end"),
        (b"/ab\x00,b\x00\x00\xff\xff\xff\xff", "negative blob"),
        (b"/ab\x00,\x00\x00\x00\x00\x00\x00\x00", "bytes after the last argument"),
        (b"/a\x00x,\x00\x00\x00", "padding is not NUL"),
        (b"#bundle\x00" + b"\x00" * 8 + b"\x00\x00\x00\x06" + b"/ab\x00,\x00\x00\x00", "multiple of 4"),
        (b"#bundle\x00" + b"\x00" * 8 + b"\x00\x00\x01\x00", "runs past the end"),
        (b"#bundle\x00\x00\x00\x00\x00", "bundle header"),
        (b"/\xff\xfe\x00,\x00\x00\x00", "UTF-8"),
    ],
)
def test_malformed_packets_raise_decode_error_with_offset_and_reason(data: bytes, reason: str) -> None:
    with pytest.raises(DecodeError, match=re.escape(reason)) as info:
        osc.decode(data)
    assert 0 <= info.value.offset <= len(data)


def test_unknown_tag_inside_a_bundle_drops_only_that_element() -> None:
    good = osc.encode_message("/ok", [1])
    bad = osc.encode_string("/bad") + osc.encode_string(",q")
    p = osc.decode(osc.encode_bundle([good, bad, good]))
    assert [m.address for m in osc.iter_messages(p.root)] == ["/ok", "/ok"]
    assert len(p.skipped) == 1 and "unknown type tag" in p.skipped[0][1]


def test_nesting_is_bounded() -> None:
    data = osc.encode_message("/x")
    for _ in range(osc.MAX_DEPTH + 2):
        data = osc.encode_bundle([data])
    with pytest.raises(DecodeError, match="nested deeper"):
        osc.decode(data)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200), st.data())
def test_fuzz_decoder_raises_only_decode_error(noise: bytes, data: st.DataObject) -> None:
    """Random bytes, and valid packets with random bytes flipped, cut or appended: the decoder either
    decodes or raises DecodeError — never anything else."""
    base = osc.encode_bundle([osc.encode_message("/VMC/Ext/Bone/Pos", ["Hips", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0]),
                              osc.encode_bundle([osc.encode_message("/a", ["s", 1, 2.5, b"blob"])])])
    candidates = [noise, base[: data.draw(st.integers(0, len(base)))], base + noise]
    mutated = bytearray(base)
    for _ in range(data.draw(st.integers(1, 6))):
        mutated[data.draw(st.integers(0, len(mutated) - 1))] = data.draw(st.integers(0, 255))
    candidates.append(bytes(mutated))
    for c in candidates:
        with contextlib.suppress(DecodeError):
            osc.decode(c)


# -- issue 9, defect 1: array nesting -------------------------------------------------------------------------
def _nested_arrays(depth: int) -> bytes:
    """One message whose type tags open ``depth`` arrays around one int32 (built by hand: the point is
    bytes an encoder of ours would refuse)."""
    return osc.encode_string("/VMC/Ext/Bone/Pos") + osc.encode_string("," + "[" * depth + "i" + "]" * depth) + \
        struct.pack(">i", 7)


def test_a_4kb_datagram_of_deeply_nested_arrays_is_a_decode_error_not_a_recursion_error() -> None:
    data = _nested_arrays(2000)
    assert len(data) <= 4096
    with pytest.raises(DecodeError, match=f"arrays nested deeper than {osc.MAX_ARRAY_DEPTH}"):
        osc.decode(data)
    # the same inside a bundle: the element's bytes are fine, its type tags are not
    with pytest.raises(DecodeError, match="arrays nested deeper"):
        osc.decode(osc.encode_bundle([osc.encode_message("/ok", [1]), data]))
    # and through the VMC port's decoder, which is what the datagram reached in the review
    with pytest.raises(DecodeError, match="arrays nested deeper"):
        VmcDecoder().decode(data)


def test_array_nesting_up_to_the_limit_decodes_and_re_encodes() -> None:
    m = osc.decode(_nested_arrays(osc.MAX_ARRAY_DEPTH)).root
    assert isinstance(m, osc.Message)
    value: object = m.args[0]
    for _ in range(osc.MAX_ARRAY_DEPTH):
        assert isinstance(value, tuple) and len(value) == 1
        value = value[0]
    assert value == 7
    assert osc.encode_packet(m) == _nested_arrays(osc.MAX_ARRAY_DEPTH)
    assert osc.encode_message(m.address, m.args) == _nested_arrays(osc.MAX_ARRAY_DEPTH)  # tags inferred
    with pytest.raises(DecodeError, match="nested deeper"):
        osc.decode(_nested_arrays(osc.MAX_ARRAY_DEPTH + 1))


def test_the_encoder_refuses_what_the_decoder_would_reject_without_recursing() -> None:
    deep: list[object] = [1]
    for _ in range(5000):  # far past the interpreter's recursion limit
        deep = [deep]
    with pytest.raises(ValueError, match="nested deeper"):
        osc.encode_message("/x", deep)
    with pytest.raises(ValueError, match="nested deeper"):
        osc.encode_message("/x", [], "[" * 5000 + "]" * 5000)
    bundle: osc.Message | osc.Bundle = osc.Message("/x", "", ())
    for _ in range(osc.MAX_DEPTH + 1):  # the top bundle is depth 0: MAX_DEPTH + 1 levels decode
        bundle = osc.Bundle(osc.IMMEDIATELY, (bundle,))
    assert [m.address for m in osc.iter_messages(osc.decode(osc.encode_packet(bundle)).root)] == ["/x"]
    bundle = osc.Bundle(osc.IMMEDIATELY, (bundle,))
    with pytest.raises(ValueError, match="bundles nested deeper"):
        osc.encode_packet(bundle)
    for _ in range(5000):
        bundle = osc.Bundle(osc.IMMEDIATELY, (bundle,))
    assert [m.address for m in osc.iter_messages(bundle)] == ["/x"]  # iterative walk


def test_explicit_tags_take_arrays_nested_or_flat_and_tfni_with_or_without_their_value() -> None:
    """Every form lines up with the same bytes, which python-osc (independent) reads back."""
    nested = osc.encode_message("/a", [(1.5, (2,)), "s", True, None], "[f[i]]sTN")
    flat = osc.encode_message("/a", [1.5, 2, "s"], "[f[i]]sTN")
    inferred = osc.encode_message("/a", [(1.5, (2,)), "s", True, None])
    assert nested == flat == inferred
    assert list(OscPacket(nested).messages[0].message.params) == [[1.5, [2]], "s", True, None]
    with pytest.raises(ValueError, match="left over"):
        osc.encode_message("/a", [(1.5, 2.5)], "[f]")
    with pytest.raises(ValueError, match="more arguments"):
        osc.encode_message("/a", [1], "ii")
