"""The pose schema v1 codec (protocols/pose/codec.py), without sockets: the rules both forms share
(performer id in bytes, seq, a finite time), and that whatever a decoder accepts an encoder can write."""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from protocols.mqtt.codec import Topics, valid_level
from protocols.pose.codec import (
    FrameMessage,
    Hello,
    decode_message,
    encode_frame_binary,
    encode_frame_json,
    encode_hello,
    frame_from_message,
)
from stream_filter.errors import DecodeError
from stream_filter.pose import MAX_PERFORMER_ID_BYTES, Frame, Layout, Skeleton, performer_id_ok

SKELETON = Skeleton(("Hips", "Spine"), (-1, 0), np.array([[0.0, 1.0, 0.0], [0.0, 0.1, 0.0]]))
LAYOUT = Layout(SKELETON)


def _frame(t: float = 1.5) -> Frame:
    return Frame.from_arrays(LAYOUT, t, [0.1, 0.9, 0.0], [[0.0, 0.0, 0.0, 1.0], [0.0, 0.6, 0.0, 0.8]])


def _hello_json(pid: str) -> bytes:
    """A hello written by hand (json, not our encoder)."""
    return json.dumps({"v": 1, "type": "hello", "performer": pid, "fps": 60,
                       "skeleton": {"joints": ["Hips", "Spine"], "parents": [-1, 0]}}).encode()


def _binary(pid_bytes: bytes, t: float = 1.5, seq: int = 3) -> bytes:
    """A binary frame for the two-joint skeleton written from the table in docs/WEBSOCKET.md."""
    head = struct.pack("<2sBBB3xIdHHB", b"SF", 1, 1, 0, seq, t, 2, 0, len(pid_bytes)) + pid_bytes
    head += b"\x00" * (-len(head) % 4)
    return head + struct.pack("<11f", 0.1, 0.9, 0.0, 0, 0, 0, 1, 0, 0.6, 0, 0.8)


# -- issue 9, defect 2: the performer id limit is 128 bytes, everywhere --------------------------------------
def test_128_characters_of_two_byte_utf8_are_refused_by_every_decoder_and_encoder() -> None:
    """"é" * 128 is 128 characters but 256 bytes: the JSON decoder took it, the binary encoder could
    not write it, and an MQTT sink raised."""
    long_pid = "é" * 128
    assert len(long_pid.encode()) == 256
    assert not performer_id_ok(long_pid)
    with pytest.raises(DecodeError, match="128 bytes of UTF-8"):
        decode_message(_hello_json(long_pid))
    frame_json = json.dumps({"v": 1, "type": "frame", "performer": long_pid, "seq": 1, "t": 0.5,
                             "rot": [[0, 0, 0, 1], [0, 0, 0, 1]]})
    with pytest.raises(DecodeError, match="128 bytes of UTF-8"):
        decode_message(frame_json)
    # a binary frame cannot carry 256 bytes; 100 "é" are 200, which its length byte can say
    with pytest.raises(DecodeError, match="128 bytes of UTF-8"):
        decode_message(_binary(("é" * 100).encode()))
    assert not valid_level(long_pid)  # the MQTT sink skips a performer whose id is no valid topic level
    assert Topics().parse(Topics().raw(long_pid)) is None
    for encode in (lambda p: encode_frame_binary(p, 1, _frame()), lambda p: encode_frame_json(p, 1, _frame()),
                   lambda p: encode_hello(p, SKELETON, 60.0)):
        with pytest.raises(ValueError, match="128 bytes"):
            encode(long_pid)


@pytest.mark.parametrize("pid", ["é" * 64, "a" * 128, "🎭" * 32, "x"])
def test_ids_of_at_most_128_bytes_go_everywhere(pid: str) -> None:
    assert len(pid.encode()) <= MAX_PERFORMER_ID_BYTES
    assert valid_level(pid) and Topics().parse(Topics().raw(pid)) == (pid, "raw")
    hello = decode_message(_hello_json(pid))
    assert isinstance(hello, Hello) and hello.performer == pid
    for data in (encode_frame_binary(pid, 7, _frame()), encode_frame_json(pid, 7, _frame()), _binary(pid.encode())):
        msg = decode_message(data)
        assert isinstance(msg, FrameMessage) and msg.performer == pid


@pytest.mark.parametrize("n", [0, 129, 255])
def test_binary_id_lengths_outside_1_to_128_are_malformed(n: int) -> None:
    with pytest.raises(DecodeError, match="performer"):
        decode_message(_binary(b"a" * n))


def test_a_lone_surrogate_is_no_performer_id() -> None:
    assert not performer_id_ok("a\ud800") and not valid_level("a\ud800")
    with pytest.raises(ValueError, match="128 bytes"):
        encode_frame_binary("a\ud800", 1, _frame())


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=140))
@example("é" * 128)  # the review's case: 128 characters the old JSON decoder took, 256 bytes no frame holds
@example("é" * 64)
def test_any_id_a_decoder_accepts_every_encoder_writes_and_every_decoder_reads_back(pid: str) -> None:
    try:
        hello = decode_message(json.dumps({"v": 1, "type": "hello", "performer": pid,
                                           "skeleton": {"joints": ["Hips", "Spine"], "parents": [-1, 0]}}))
    except DecodeError:
        assert not performer_id_ok(pid)
        return
    assert isinstance(hello, Hello) and hello.performer == pid
    again = decode_message(encode_hello(pid, hello.skeleton, None))
    assert isinstance(again, Hello) and again.performer == pid
    for data in (encode_frame_binary(pid, 1, _frame()), encode_frame_json(pid, 1, _frame())):
        msg = decode_message(data)
        assert isinstance(msg, FrameMessage) and msg.performer == pid
    if "/" not in pid and "+" not in pid and "#" not in pid and "\x00" not in pid and pid != "nodes":
        assert valid_level(pid)


# -- issue 9, defect 3: a binary frame's time must be finite, as in JSON --------------------------------------
@pytest.mark.parametrize("t", [math.nan, math.inf, -math.inf])
def test_a_binary_frame_with_a_non_finite_time_is_malformed_like_a_json_one(t: float) -> None:
    with pytest.raises(DecodeError, match="t must be a finite number"):
        decode_message(_binary(b"alice", t=t))
    frame = encode_frame_binary("alice", 1, _frame(1.0))
    patched = frame[:12] + struct.pack("<d", t) + frame[20:]  # the time field, per docs/WEBSOCKET.md
    with pytest.raises(DecodeError, match="t must be a finite number"):
        decode_message(patched)
    # the JSON form says the same thing (orjson cannot write NaN: the text is by hand)
    text = '{"v": 1, "type": "frame", "performer": "alice", "seq": 1, "t": %s, "rot": [[0,0,0,1],[0,0,0,1]]}'
    with pytest.raises(DecodeError):
        decode_message(text % ("NaN" if math.isnan(t) else ("1e999" if t > 0 else "-1e999")))


def test_non_finite_pose_values_are_left_to_the_pipeline() -> None:
    data = _binary(b"alice")
    data = data[: len(data) - 4] + struct.pack("<f", math.nan)
    msg = decode_message(data)
    assert isinstance(msg, FrameMessage) and math.isnan(msg.rot[1, 3])
    assert math.isnan(frame_from_message(msg, LAYOUT).rot[1, 3])


def test_seq_is_a_uint32_in_both_forms() -> None:
    text = '{"v": 1, "type": "frame", "performer": "alice", "seq": %d, "t": 1, "rot": [[0,0,0,1],[0,0,0,1]]}'
    msg = decode_message(text % (2**32 - 1))
    assert isinstance(msg, FrameMessage) and msg.seq == 2**32 - 1
    assert decode_message(encode_frame_binary("alice", msg.seq, _frame())).seq == 2**32 - 1  # type: ignore[union-attr]
    with pytest.raises(DecodeError, match="seq"):
        decode_message(text % 2**32)


# -- found by tests/test_fuzz.py ------------------------------------------------------------------------------
def test_a_huge_finite_value_stays_finite_through_json() -> None:
    """np.round(x, 6) scales by 1e6 first, so 1.8e302 overflowed to inf and went out as null (NaN)."""
    f = _frame()
    f.data[5] = 1.797693134862316e302
    back = decode_message(encode_frame_json("alice", 1, f))
    assert isinstance(back, FrameMessage) and back.rot[0, 2] == 1.797693134862316e302
    sk = Skeleton(("Hips",), (-1,), np.array([[0.0, 1.7e308, 0.1234567]]))
    hello = decode_message(encode_hello("alice", sk, None))
    assert isinstance(hello, Hello) and hello.skeleton.offsets.tolist() == [[0.0, 1.7e308, 0.123457]]


@pytest.mark.parametrize(("key", "value"), [
    ("unit_m", "nan"), ("unit_m", "1.5"), ("unit_m", 0), ("unit_m", True), ("positions", None), ("positions", "yes"),
    ("convention", None), ("convention", 3), ("offsets", [[0, None, 0], [0, 0, 0]])])
def test_hello_fields_must_have_the_schemas_types(key: str, value: object) -> None:
    """Each was taken (``float("nan")``, ``bool(None)``, ``str(None)``, null as NaN) and then written back
    as a hello no decoder takes, or as a different one."""
    obj = json.loads(_hello_json("alice"))
    obj["skeleton"][key] = value
    with pytest.raises(DecodeError, match=f"skeleton.{key}"):
        decode_message(json.dumps(obj))


@pytest.mark.parametrize("depth", [30, 1000, 5000])
def test_deeply_nested_json_is_a_decode_error(depth: int) -> None:
    """orjson stops at 1024 levels and numpy at 64 dimensions, each with an error the decoder maps; no
    recursion of ours is involved (a guard, not a regression test)."""
    text = '{"v": 1, "type": "frame", "performer": "a", "seq": 1, "t": 1, "rot": ' + "[" * depth + "]" * depth + "}"
    with pytest.raises(DecodeError):
        decode_message(text)
