"""VMC codec: encoder output as strict receivers and python-osc see it; fast path vs general decoder;
frame assembly rules."""

from __future__ import annotations

import numpy as np
import pytest
from pythonosc.osc_packet import OscPacket

from protocols.osc import codec as osc
from protocols.vmc.codec import (
    BLEND_APPLY,
    BONE,
    OK,
    ROOT,
    ROOT_AUX,
    TIME,
    EncoderOptions,
    FrameAssembler,
    VmcDecoder,
    VmcEncoder,
    canonical_bone,
    decode_general,
    vmc_skeleton,
)
from stream_filter.humanoid import HUMAN_BONES
from stream_filter.pose import FrameBlock, Layout
from stream_filter.synthetic import SyntheticPerformer

NAMES = list(HUMAN_BONES)


def _frames(n: int = 5, curves: tuple[str, ...] = ("Blink", "A")) -> list:  # type: ignore[type-arg]
    perf = SyntheticPerformer(fps=60.0)
    src = perf.frames(0, n)
    lay = Layout(vmc_skeleton(curves), ROOT_AUX)
    out = []
    for i in range(n):
        b = FrameBlock.empty(lay, 1)
        b.meta[0, 0] = i / 60.0
        b.meta[0, 1:8] = [0.1, 0.0, -0.2, 0.0, 0.0, 0.0, 1.0]
        b.data[0, 0:3] = src.root[i]
        b.data[0, lay.rot] = src.rot[i].ravel()
        b.data[0, lay.pos] = lay.skeleton.offsets.ravel()
        if curves:
            b.data[0, lay.curves] = np.resize(src.curves[i], len(curves))
        out.append(b.frame(0))
    return out


def _messages(datagrams: list) -> list:  # type: ignore[type-arg]
    out = []
    for d in datagrams:
        out += [m.message for m in OscPacket(bytes(d)).messages]
    return out


@pytest.mark.parametrize("bundling", ["chunked", "single", "unbundled"])
def test_encoded_frame_as_a_strict_receiver_sees_it(bundling: str) -> None:
    """Every pose argument is float32 (EVMC4U drops anything else), one T per frame, Blend/Apply last,
    the datagram size limit kept, and python-osc reads back the same values."""
    enc = VmcEncoder(EncoderOptions(bundling=bundling, max_datagram=1200, ok_every=2))
    frames = _frames(4)
    for i, f in enumerate(frames):
        dgs = enc.encode(f, np.ones(55, bool), NAMES, f.time)
        if bundling == "chunked":
            assert all(len(d) <= 1200 for d in dgs) and len(dgs) >= 4
        if bundling == "single":
            assert len(dgs) == 1
        msgs = _messages(dgs)
        addrs = [m.address for m in msgs]
        assert addrs[-1] == BLEND_APPLY
        assert addrs.count(TIME) == 1
        assert (OK in addrs) == (i % 2 == 0)
        for m in msgs:
            if m.address in (BONE, ROOT, "/VMC/Ext/Blend/Val", TIME):
                assert all(isinstance(p, float) for p in m.params[1 if m.address != TIME else 0 :])
        bones = {m.params[0]: m.params[1:] for m in msgs if m.address == BONE}
        assert list(bones) == NAMES
        for j, name in enumerate(NAMES):
            want = np.concatenate([f.pos[j] if j else f.root, f.rot[j]]).astype(np.float32)
            assert np.array_equal(np.array(bones[name], dtype=np.float32), want)
        t = next(m.params[0] for m in msgs if m.address == TIME)
        assert t == np.float32(f.time)


def test_type_tags_on_the_wire_are_float32() -> None:
    dgs = VmcEncoder().encode(_frames(1)[0], np.ones(55, bool), NAMES, 0.0)
    for d in dgs:
        for m in osc.iter_messages(osc.decode(bytes(d)).root):
            if m.address == BONE or m.address == ROOT:
                assert m.tags == "sfffffff"
            elif m.address == TIME:
                assert m.tags == "f"


def test_only_sent_bones_are_written_with_the_senders_spelling() -> None:
    sent = np.zeros(55, bool)
    sent[[0, 5, 20]] = True
    names = list(NAMES)
    names[5] = "head"  # a VRM 1.0 spelling comes back as it came in
    msgs = _messages(VmcEncoder().encode(_frames(1)[0], sent, names, 0.0))
    assert [m.params[0] for m in msgs if m.address == BONE] == ["Hips", "head", NAMES[20]]


def test_fast_path_equals_general_decoder_and_falls_back_on_layout_change() -> None:
    frames = _frames(6)
    enc = VmcEncoder(EncoderOptions(ok_every=0))
    dec = VmcDecoder()
    for i, f in enumerate(frames):
        for d in enc.encode(f, np.ones(55, bool), NAMES, f.time):
            data = bytes(d)
            got = dec.decode(data)
            ref = decode_general(data)
            assert got.fast == (i > 0)
            assert [op.kind for op in got.ops] == [op.kind for op in ref.ops]
            for a, b in zip(got.ops, ref.ops, strict=True):
                assert a.names == b.names and a.args == b.args
                if a.values is not None:
                    assert np.array_equal(a.values, b.values)
    hits = dec.fast_hits
    # a new blend shape changes the layout: general decoding, then the new layout is learnt
    other = _frames(2, curves=("Blink", "A", "Joy"))
    for f in other:
        for d in VmcEncoder(EncoderOptions(ok_every=0)).encode(f, np.ones(55, bool), NAMES, f.time):
            got = dec.decode(bytes(d))
            assert [op.kind for op in got.ops] == [op.kind for op in decode_general(bytes(d)).ops]
    assert dec.fast_hits > hits and dec.general > 5


def test_fast_path_values_do_not_change_when_the_next_datagram_is_matched() -> None:
    """The layout cache reads each datagram through one preallocated buffer: what it returned for the
    previous datagram must be a copy, not a view of that buffer."""
    a, b = _frames(2)
    enc = VmcEncoder(EncoderOptions(ok_every=0, bundling="single"))
    dec = VmcDecoder()
    dec.decode(bytes(enc.encode(a, np.ones(55, bool), NAMES, 0.0)[0]))  # learn the layout
    first = dec.decode(bytes(enc.encode(a, np.ones(55, bool), NAMES, 0.0)[0]))
    kept = [op.values.copy() for op in first.ops if op.values is not None]
    second = dec.decode(bytes(enc.encode(b, np.ones(55, bool), NAMES, 1 / 60)[0]))
    assert first.fast and second.fast
    assert all(np.array_equal(k, op.values) for k, op in zip(kept, [o for o in first.ops if o.values is not None],
                                                                strict=True))
    assert not np.array_equal(kept[1], [o for o in second.ops if o.values is not None][1])


def test_encoder_output_is_the_same_whichever_templates_it_has_cached() -> None:
    """Frames with the periodic OK and frames without alternate; each layout's template is built once
    and reused, and every frame's bytes equal those of a fresh encoder in the same state."""
    frames = _frames(5)
    sent = np.ones(55, bool)
    enc = VmcEncoder(EncoderOptions(ok_every=2))
    for i, f in enumerate(frames * 3):
        got = b"".join(bytes(d) for d in enc.encode(f, sent, NAMES, 0.1 * i))
        fresh = VmcEncoder(EncoderOptions(ok_every=2))
        fresh._frames = i % 2  # the same place in the OK cadence
        assert got == b"".join(bytes(d) for d in fresh.encode(f, sent, NAMES, 0.1 * i))
        assert (OK.encode() in got) == (i % 2 == 0)
    assert len(enc._templates) == 2
    # a picked subset of bones is a new layout; the names follow the mask
    sent[[3, 4]] = False
    msgs = _messages(enc.encode(frames[0], sent, NAMES, 2.0))
    assert [m.params[0] for m in msgs if m.address == BONE] == [n for k, n in enumerate(NAMES) if k not in (3, 4)]


def test_assembler_name_cache_is_bounded_under_ever_new_bone_names() -> None:
    dec = VmcDecoder()
    asm = FrameAssembler()
    for i in range(600):
        asm.feed(dec.decode(osc.encode_bundle([_bone("Hips"), _bone(f"Bogus{i}"), osc.encode_message(BLEND_APPLY)])),
                 i * 0.01)
    assert len(asm._name_cache) <= 256
    assert asm.unknown_bones == 600


def test_fast_path_rejects_a_changed_name_of_the_same_length() -> None:
    enc = VmcEncoder(EncoderOptions(ok_every=0, bundling="single"))
    f = _frames(1)[0]
    data = bytes(enc.encode(f, np.ones(55, bool), NAMES, 0.0)[0])
    dec = VmcDecoder()
    dec.decode(data)
    changed = data.replace(b"LeftFoot", b"LeftFooT")
    got = dec.decode(changed)
    assert not got.fast
    assert "LeftFooT" in [n for op in got.ops for n in op.names]


def test_wrong_argument_types_drop_that_message_only() -> None:
    good = osc.encode_message(BONE, ["Head", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    ints = osc.encode_message(BONE, ["Neck", 0, 0, 0, 0, 0, 0, 1])  # ints: a strict receiver drops it
    doubles = osc.encode_message(BONE, ["Chest", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], "sfffffdd")
    dg = VmcDecoder().decode(osc.encode_bundle([good, ints, doubles]))
    assert [n for op in dg.ops for n in op.names] == ["Head"]
    assert len(dg.rejected) == 2 and "sfffffff" in dg.rejected[0][1]


def _bone(name: str, angle: float = 0.0) -> bytes:
    return osc.encode_message(BONE, [name, 0.0, 1.0, 0.0, 0.0, float(np.sin(angle / 2)), 0.0,
                                     float(np.cos(angle / 2))])


def test_assembly_closes_on_apply_t_repeated_bone_and_timeout() -> None:
    dec = VmcDecoder()
    apply = osc.encode_message(BLEND_APPLY)
    # Blend/Apply
    asm = FrameAssembler(timeout_s=0.05)
    assert asm.feed(dec.decode(osc.encode_bundle([_bone("Hips"), _bone("Head")])), 0.0) == []
    out = asm.feed(dec.decode(apply), 0.001)
    assert len(out) == 1 and out[0].sent[0] and out[0].sent[5] and not out[0].sent[1]
    # a second /VMC/Ext/T closes the frame the first one opened
    asm = FrameAssembler()
    t = lambda x: osc.encode_message(TIME, [x])  # noqa: E731
    assert asm.feed(dec.decode(osc.encode_bundle([t(1.0), _bone("Hips")])), 0.0) == []
    out = asm.feed(dec.decode(osc.encode_bundle([t(1.1), _bone("Hips", 0.3)])), 0.01)
    assert len(out) == 1 and out[0].sender_time == 1.0
    # a repeated bone
    asm = FrameAssembler()
    out = asm.feed(dec.decode(osc.encode_bundle([_bone("Hips"), _bone("Spine"), _bone("Hips", 0.2)])), 0.0)
    assert len(out) == 1
    # the quiet timeout (senders with no end marker)
    asm = FrameAssembler(timeout_s=0.05)
    asm.feed(dec.decode(_bone("Hips")), 1.0)
    assert asm.poll(1.01) == [] and len(asm.poll(1.06)) == 1


def test_missing_bones_hold_their_last_value_and_unknown_names_are_ignored() -> None:
    dec = VmcDecoder()
    apply = osc.encode_message(BLEND_APPLY)
    asm = FrameAssembler()
    asm.feed(dec.decode(osc.encode_bundle([_bone("Hips", 0.5), _bone("Head", 0.2), apply])), 0.0)
    out = asm.feed(dec.decode(osc.encode_bundle([_bone("Hips", 0.7), _bone("LastBone"), apply])), 0.02)
    f = out[0].frame
    head = f.rot[HUMAN_BONES.index("Head")]
    assert np.allclose(head, [0, np.sin(0.1), 0, np.cos(0.1)], atol=1e-7)  # held from the first frame
    assert asm.unknown_bones == 1


def test_late_and_duplicate_frames_are_dropped() -> None:
    dec = VmcDecoder()
    asm = FrameAssembler()

    def frame(t: float) -> bytes:
        return osc.encode_bundle([osc.encode_message(TIME, [t]), _bone("Hips"), osc.encode_message(BLEND_APPLY)])

    got = [len(asm.feed(dec.decode(frame(t)), i * 0.01)) for i, t in enumerate([1.0, 1.1, 1.1, 1.05, 1.2])]
    assert got == [1, 1, 0, 0, 1]
    assert asm.late == 2


def test_time_follows_the_senders_clock_and_stays_monotonic() -> None:
    dec = VmcDecoder()
    asm = FrameAssembler()
    times = []
    for i in range(5):
        data = osc.encode_bundle([osc.encode_message(TIME, [10.0 + i / 60]), _bone("Hips"),
                                  osc.encode_message(BLEND_APPLY)])
        # arrival jitters by up to 8 ms, the sender's clock does not
        for af in asm.feed(dec.decode(data), 100.0 + i / 60 + (0.008 if i % 2 else 0.0)):
            times.append(af.frame.time)
    assert np.allclose(np.diff(times), 1 / 60, atol=1e-6)


def test_vrm1_names_map_to_unity_names() -> None:
    assert canonical_bone("leftUpperArm") == "LeftUpperArm"
    assert canonical_bone("leftThumbMetacarpal") == "LeftThumbProximal"
    assert canonical_bone("leftThumbProximal") == "LeftThumbIntermediate"
    assert canonical_bone("LeftThumbProximal") == "LeftThumbProximal"
    assert canonical_bone("LastBone") is None
