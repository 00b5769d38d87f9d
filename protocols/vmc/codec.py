"""VMC (Virtual Motion Capture protocol, protocol.vmc.info, V3.1) over OSC — pure codec, no sockets.

Theory of operation
-------------------
**Decoding.** A datagram becomes a :class:`Datagram`: its VMC content as a short list of *ops* in order
— runs of bone poses (names plus one ``(k, 7)`` float array), the root pose, blend values,
``Blend/Apply``, ``/VMC/Ext/T``, ``OK``, ``Set/Period``, ``Set/Req``, and pass-through messages (raw bytes,
for anything the filters do not own: camera, devices, ``/VMC/Thru/*``, MIDI, keys…). The general path
decodes with :mod:`protocols.osc.codec`. Senders repeat one byte layout frame after frame (same addresses,
type tags, bone names, sizes; only floats and the bundle timetag change), so :class:`VmcDecoder` keeps a
:class:`LayoutCache`: a template of the datagram's fixed bytes and the word offsets of its floats. A
datagram that matches the template (one masked compare) has all its floats read with one numpy
``frombuffer``/``take``; any mismatch falls back to the general decoder (and learns the new layout).

**Assembly.** VMC has no end-of-bones marker (PROTOCOLS.md §1): :class:`FrameAssembler` keeps a
latest-state table per performer and closes a frame on ``Blend/Apply``, on a second ``/VMC/Ext/T``, on
a repeated bone, or after a short quiet timeout. Bones that were not sent hold their last value — so a
value that is not a pose (NaN, infinity, a quaternion far from unit length) is never kept: the frame that
carries it is dropped (``invalid``) and the bad entries are taken out of the table, so the frames after
it are clean whether or not they resend that bone. Time is the arrival time handed in by the adapter,
refined by ``/VMC/Ext/T`` deltas when the sender has them. A ``T`` that is no clock (NaN, infinite, beyond
:data:`~stream_filter.epoch.MAX_SENDER_TIME_S`) is rejected as malformed and the frame is timed by
arrival; a ``T`` that does not advance marks a late or duplicate frame, which is dropped and counted; a
``T`` that jumps back by more than a second, or any frame after a silence of ``gap_s``, starts a new epoch
(:mod:`stream_filter.epoch`): the sender restarted, so the bones and blend shapes it did not send in that
frame are forgotten and the frame is marked ``restart`` for the performer to start over. Blend-shape
names are bounded (``max_curves``); names beyond it are ignored and counted.

**Encoding.** :class:`VmcEncoder` writes a frame as datagrams of chunked bundles (≤ 1,200 bytes by
default; one bundle or unbundled messages on request) whose pose arguments are all float32 — EVMC4U
drops a message with any other numeric type — with one relative ``/VMC/Ext/T`` per frame, a periodic
``/VMC/Ext/OK``, and ``/VMC/Ext/Blend/Apply`` closing every frame. The byte layout is a template too:
per frame, one numpy assignment writes every float into a preallocated buffer.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from protocols.osc import codec as osc
from stream_filter.epoch import RESTART_BACK_S, Order, Verdict, plausible_time
from stream_filter.errors import DecodeError
from stream_filter.humanoid import HUMAN_BONES, humanoid_skeleton
from stream_filter.pose import Frame, Layout, Skeleton

__all__ = [
    "ROOT", "BONE", "BLEND_VAL", "BLEND_APPLY", "OK", "TIME", "SET_PERIOD", "SET_REQ",
    "Op", "Datagram", "VmcDecoder", "LayoutCache", "FrameAssembler", "AssembledFrame", "VmcEncoder",
    "EncoderOptions", "vmc_skeleton", "ROOT_AUX", "canonical_bone",
]

F64 = NDArray[np.float64]

ROOT: Final = "/VMC/Ext/Root/Pos"
BONE: Final = "/VMC/Ext/Bone/Pos"
BLEND_VAL: Final = "/VMC/Ext/Blend/Val"
BLEND_APPLY: Final = "/VMC/Ext/Blend/Apply"
OK: Final = "/VMC/Ext/OK"
TIME: Final = "/VMC/Ext/T"
SET_PERIOD: Final = "/VMC/Ext/Set/Period"
SET_REQ: Final = "/VMC/Ext/Set/Req"

#: aux columns carried with each frame for the VMC root transform: pos 3, rot 4, scale 3, offset 3, flag
ROOT_AUX: Final = 14

# op kinds
BONES, ROOT_POSE, BLENDS, APPLY, T, STATUS, PERIOD, REQUEST, PASS = range(9)


class Op:
    """One VMC item of a datagram. ``values``: BONES ``(k, 7)`` px py pz qx qy qz qw; ROOT ``(7,)`` or
    ``(13,)``; BLENDS ``(m,)``. ``args``: OK / Set/Period arguments, the T value. ``raw``: the message
    bytes (PASS, STATUS), forwarded unchanged. A plain slotted class: the fast path makes a few per
    datagram."""

    __slots__ = ("args", "kind", "names", "raw", "values")

    def __init__(self, kind: int, names: tuple[str, ...] = (), values: F64 | None = None,
                 args: tuple[Any, ...] = (), raw: bytes = b"") -> None:
        self.kind = kind
        self.names = names
        self.values = values
        self.args = args
        self.raw = raw


class Datagram:
    """A datagram's VMC content. ``fast``: decoded by the layout cache. ``rejected`` lists messages
    dropped for wrong argument types (offset, reason): the rest of the datagram still counts, as a
    strict receiver would do."""

    __slots__ = ("fast", "ops", "rejected")

    def __init__(self, ops: tuple[Op, ...], fast: bool = False, rejected: tuple[tuple[int, str], ...] = ()) -> None:
        self.ops = ops
        self.fast = fast
        self.rejected = rejected


def canonical_bone(name: str) -> str | None:
    """A HumanBodyBones name for a bone name as senders spell it, or ``None`` for unknown bones.

    Accepts Unity's names as they are, VRM 1.0's lowerCamelCase, and VRM 1.0's thumb names
    (Metacarpal/Proximal/Distal for Unity's Proximal/Intermediate/Distal)."""
    if name in _BONE_INDEX:
        return name
    key = name[:1].upper() + name[1:]
    for old, new in (("ThumbMetacarpal", "ThumbProximal"), ("ThumbProximal", "ThumbIntermediate")):
        if key.endswith(old) and "Thumb" in key and not name[:1].isupper():
            key = key[: -len(old)] + new
            break
    return key if key in _BONE_INDEX else None


_BONE_INDEX: Final = {n: i for i, n in enumerate(HUMAN_BONES)}


def vmc_skeleton(curves: Sequence[str] = ()) -> Skeleton:
    """The performer skeleton of a VMC stream: the 55 HumanBodyBones with local positions (VMC sends
    them) and the blend shapes seen so far. Joint 0 (Hips) carries the moving root translation; the VMC
    root transform travels as pass-through ``aux`` values."""
    return humanoid_skeleton(tuple(curves), has_positions=True)


# --- decoding ---------------------------------------------------------------------------------------------
def _ops_from_messages(msgs: Iterable[osc.Message], data: bytes, rejected: list[tuple[int, str]]) -> list[Op]:
    ops: list[Op] = []
    run_names: list[str] = []
    run_vals: list[tuple[float, ...]] = []
    blend_names: list[str] = []
    blend_vals: list[float] = []

    def flush() -> None:
        if run_names:
            ops.append(Op(BONES, tuple(run_names), np.array(run_vals, dtype=np.float64).reshape(-1, 7)))
            run_names.clear()
            run_vals.clear()
        if blend_names:
            ops.append(Op(BLENDS, tuple(blend_names), np.array(blend_vals, dtype=np.float64)))
            blend_names.clear()
            blend_vals.clear()

    for m in msgs:
        a = m.address
        reason = _check(m)
        if reason is not None:
            rejected.append((m.start, reason))
            continue
        if a == BONE:
            if blend_names:
                flush()
            run_names.append(m.args[0])
            run_vals.append(m.args[1:])
        elif a == BLEND_VAL:
            if run_names:
                flush()
            blend_names.append(m.args[0])
            blend_vals.append(m.args[1])
        else:
            flush()
            if a == ROOT:
                ops.append(Op(ROOT_POSE, (m.args[0],), np.array(m.args[1:], dtype=np.float64)))
            elif a == BLEND_APPLY:
                ops.append(Op(APPLY))
            elif a == TIME:
                ops.append(Op(T, args=(m.args[0],)))
            elif a == OK:
                ops.append(Op(STATUS, args=m.args, raw=data[m.start : m.end]))
            elif a == SET_PERIOD:
                ops.append(Op(PERIOD, args=m.args))
            elif a == SET_REQ:
                ops.append(Op(REQUEST))
            else:
                ops.append(Op(PASS, (a,), raw=data[m.start : m.end]))
    flush()
    return ops


#: the argument types each VMC address takes (PROTOCOLS.md §1); pose values must be float32
_SIGNATURES: Final = {
    BONE: ("sfffffff",),
    ROOT: ("sfffffff", "sfffffffffffff"),
    BLEND_VAL: ("sf",),
    TIME: ("f",),
    SET_PERIOD: ("iiiiii",),
    BLEND_APPLY: ("",),
    SET_REQ: ("",),
}


def _check(m: osc.Message) -> str | None:
    allowed = _SIGNATURES.get(m.address)
    if allowed is not None and m.tags not in allowed:
        return f"{m.address} needs ," + " or ,".join(allowed) + f", got ,{m.tags}"
    if m.address == OK and (not m.tags or set(m.tags) != {"i"}):
        return f"{OK} needs int arguments, got ,{m.tags}"
    return None


def decode_general(data: bytes, packet: osc.Packet | None = None) -> Datagram:
    """The ops of any datagram (``packet``: ``data`` already decoded as OSC, when the caller has it)."""
    if packet is None:
        packet = osc.decode(data)
    rejected: list[tuple[int, str]] = list(packet.skipped)
    ops = _ops_from_messages(osc.iter_messages(packet.root), data, rejected)
    return Datagram(tuple(ops), rejected=tuple(rejected))


_PlanItem = tuple[int, tuple[str, ...], int, int, tuple[int, int], "Op | None"]


@dataclass
class LayoutCache:
    """The fixed bytes of one recurring datagram layout and where its float32 words are.

    ``static`` holds the datagram with every float word (and the bundle timetags) zeroed; ``mask`` is 0xFF
    on fixed bytes and 0 elsewhere, so ``(datagram & mask) == static`` checks the layout in one pass. The
    float words come out with one gather over a big-endian float32 view, and ``shape`` rebuilds the ops
    around them. Matching copies the datagram into preallocated words first: cheaper than wrapping each
    new ``bytes`` in an array, and the float view over those words is made once.
    """

    size: int
    mask: NDArray[np.uint32]
    static: bytes
    words: NDArray[np.intp]
    shape: tuple[tuple[int, tuple[str, ...], int, Op | None], ...]  # kind, names, n floats, constant op
    hits: int = 0
    _raw: NDArray[np.uint32] = field(init=False, repr=False)  # the datagram being matched, as words
    _raw_bytes: memoryview = field(init=False, repr=False)
    _raw_f4: NDArray[Any] = field(init=False, repr=False)  # the same words as native floats, once swapped
    _scratch: NDArray[np.uint32] = field(init=False, repr=False)
    _plan: tuple[_PlanItem, ...] = field(init=False, repr=False)

    @classmethod
    def learn(cls, data: bytes, datagram: Datagram, packet: osc.Packet | None = None) -> LayoutCache | None:
        """Build the template of ``data`` (already decoded as ``datagram``, and as OSC ``packet`` when the
        caller has it: a general decode is most of what a datagram costs, so it is done once), or ``None``
        when its layout is not one the fast path handles (anything but a flat sequence of pose messages in
        bundles)."""
        if packet is None:
            packet = osc.decode(data)
        msgs = list(osc.iter_messages(packet.root))
        if datagram.rejected or packet.skipped or any(
                m.address not in (BONE, ROOT, BLEND_VAL, BLEND_APPLY, TIME, OK) for m in msgs):
            return None
        mask = np.full(len(data), 0xFF, dtype=np.uint8)
        words: list[int] = []
        for m in msgs:
            # float arguments sit after the address, the type tags and (for named ones) the name
            at = m.start
            at = (data.index(b"\x00", at) + 4) & ~3
            at = (data.index(b"\x00", at) + 4) & ~3
            if m.tags.startswith("s"):
                at = (data.index(b"\x00", at) + 4) & ~3
            n_f = m.tags.count("f")
            if m.address == OK:
                continue  # ints: part of the fixed bytes (status changes are rare and relearned)
            words.extend(range(at // 4, at // 4 + n_f))
            mask[at : at + 4 * n_f] = 0
        for b in _bundle_starts(packet.root):
            mask[b + 8 : b + 16] = 0  # timetags vary
        shape = []
        for op in datagram.ops:
            n = 1 if op.kind == T else (0 if op.values is None else op.values.size)
            const = op if op.kind in (APPLY, STATUS) else None  # no floats: the same op every time
            shape.append((op.kind, op.names, n, const))
        mask32 = mask.view(np.uint32)
        static = (np.frombuffer(data, dtype=np.uint32) & mask32).tobytes()
        return cls(len(data), mask32, static, np.asarray(words, dtype=np.intp), tuple(shape))

    def match(self, data: bytes) -> Datagram | None:
        """The datagram's ops when ``data`` has this layout, else ``None``."""
        if len(data) != self.size:
            return None
        # copy into preallocated words (cheaper than wrapping the bytes in a new array), then check
        self._raw_bytes[:] = data
        np.bitwise_and(self._raw, self.mask, out=self._scratch)
        if self._scratch.tobytes() != self.static:
            return None
        # the words to native byte order in place (one pass), then every float at once: native float32 values
        # (the assembler widens them), so that nothing downstream converts from big-endian element by element
        self._raw.byteswap(inplace=True)
        floats = self._raw_f4[self.words]
        self.hits += 1
        ops = []
        for kind, names, a, b, rows, const in self._plan:
            if const is not None:
                ops.append(const)
            elif kind == BONES:
                ops.append(Op(BONES, names, floats[a:b].reshape(rows)))
            elif kind == T:
                ops.append(Op(T, args=(float(floats[a]),)))
            else:
                ops.append(Op(kind, names, floats[a:b]))
        return Datagram(tuple(ops), True)

    def __post_init__(self) -> None:
        self._raw = np.zeros(self.size // 4, dtype=np.uint32)
        self._raw_bytes = self._raw.data.cast("B")
        self._raw_f4 = self._raw.view(np.float32)
        self._scratch = np.empty_like(self._raw)
        # where each op's floats sit in the gathered run: (kind, names, first, end, bone shape, constant)
        plan: list[_PlanItem] = []
        at = 0
        for kind, names, n, const in self.shape:
            if const is not None:
                plan.append((kind, names, 0, 0, (0, 7), const))
                continue
            plan.append((kind, names, at, at + n, (n // 7, 7), None))
            at += n
        self._plan = tuple(plan)


def _bundle_starts(el: osc.Message | osc.Bundle) -> list[int]:
    if isinstance(el, osc.Message):
        return []
    out = [el.start]
    for e in el.elements:
        out += _bundle_starts(e)
    return out


class VmcDecoder:
    """Decode datagrams from one source, with a small cache of recurring layouts, found by datagram
    length (chunked senders repeat a few layouts in turn; each has its own length almost always)."""

    def __init__(self, cache_size: int = 16) -> None:
        self._by_size: dict[int, list[LayoutCache]] = {}
        self._count = 0
        self._cache_size = cache_size
        self.fast_hits = 0
        self.general = 0

    def decode(self, data: bytes) -> Datagram:
        """Raises :class:`DecodeError` for malformed datagrams."""
        for layout in self._by_size.get(len(data), ()):
            got = layout.match(data)
            if got is not None:
                self.fast_hits += 1
                return got
        packet = osc.decode(data)
        out = decode_general(data, packet)
        self.general += 1
        try:
            learned = LayoutCache.learn(data, out, packet)
        except (ValueError, DecodeError):  # pragma: no cover - decode_general already validated it
            learned = None
        if learned is not None:
            if self._count >= self._cache_size:
                self._by_size.clear()  # a sender that keeps changing layout: start over
                self._count = 0
            same = self._by_size.setdefault(len(data), [])
            same.insert(0, learned)
            self._count += 1
        return out


# --- assembly ---------------------------------------------------------------------------------------------
def _mask(bits: int, n: int) -> NDArray[np.bool_]:
    """The first ``n`` bits of an int as a boolean mask (mask[i]: bit i)."""
    raw = np.frombuffer(bits.to_bytes((n + 7) // 8, "little"), dtype=np.uint8)
    return np.unpackbits(raw, count=n, bitorder="little").astype(bool)


def _bits(mask: NDArray[np.bool_]) -> int:
    """A boolean mask as the bits of an int (bit i: mask[i])."""
    bits = 0
    for i in np.flatnonzero(mask).tolist():
        bits |= 1 << i
    return bits


@dataclass(frozen=True, eq=False)
class AssembledFrame:
    """A closed frame: packed pose plus what the encoder needs to write it back out."""

    frame: Frame
    sent: NDArray[np.bool_]  # which bones the sender has sent so far (shared by frames while it is the same: read only)
    sender_time: float | None
    new_layout: bool  # the set of blend shapes changed: the performer's pipeline must be rebuilt
    restart: bool = False  # a new epoch: the sender restarted (or came back after a silence)


#: a run of bone names resolved: table rows, positions in the run kept (None: all), index of Hips in the
#: run or -1, no row repeated, and the rows as a slice when they are consecutive
_BoneRun = tuple[NDArray[np.intp], NDArray[np.intp] | None, int, bool, "NDArray[np.intp] | slice"]


class FrameAssembler:
    """Latest-state table of one VMC performer; closes frames (see the module docstring).

    The state is kept as the packed row of the frame being built, so closing a frame is one copy."""

    def __init__(self, timeout_s: float = 0.05, gap_s: float = 1.0, max_curves: int = 128) -> None:
        self.timeout_s = timeout_s
        self.gap_s = gap_s
        self.max_curves = max_curves
        self._curve_touched = np.zeros(0, dtype=bool)  # blend shapes sent in the frame being built
        self.curve_names: list[str] = []
        self._curve_index: dict[str, int] = {}
        sk = vmc_skeleton()
        self.wire_names: list[str] = list(sk.names)
        j = sk.n_joints
        self.sent = np.zeros(j, dtype=bool)
        self._meta = np.zeros(1 + ROOT_AUX)
        self._meta[7] = 1.0  # identity root rotation
        self._layout: Layout = Layout(sk, ROOT_AUX)
        self._set_layout(self._layout, None)
        self._open = False
        self._frame_t: float | None = None
        self._last_arrival = 0.0
        self._t0: tuple[float, float] | None = None  # (arrival, sender T) of the first timed frame
        self._last_out_time: float | None = None
        self._order = Order(RESTART_BACK_S, gap_s)  # the sender's T
        self._restarting = False  # the frame being built begins a new epoch (what was held is forgotten)
        self._last_close = -float("inf")  # arrival of the last frame closed (the epoch gap without T)
        self._layout_changed = False
        self._applies = False  # the sender ends its frames with Blend/Apply
        self._name_cache: dict[tuple[str, ...], _BoneRun] = {}
        #: per bone run: where each of its (k, 7) values goes in the row, and its bones as bits; valid for one
        #: layout (cleared when it changes)
        self._flat_cache: dict[tuple[str, ...], tuple[NDArray[np.intp], int]] = {}
        self._tbits = 0  # the bones touched in the frame being built, as bits (bit i: table row i)
        self._sent_bits = 0  # the bones in ``sent``, as bits
        self._sent_out: NDArray[np.bool_] | None = None  # the copy of ``sent`` handed out while it is unchanged
        self._curve_cache: dict[tuple[str, ...], NDArray[np.intp]] = {}
        self.late = 0
        #: bumped with every count below that is bad input (late, invalid, bad_time, dropped_curves): one
        #: comparison per datagram tells the source whether there is anything to count
        self.events = 0
        self.unknown_bones = 0
        self.invalid = 0  # frames dropped for values that are not a pose (their entries left the table)
        self.bad_time = 0  # /VMC/Ext/T values that are no clock (ignored: the frame is timed by arrival)
        self.dropped_curves = 0  # blend-shape values whose name came past max_curves
        self.restarts = 0
        self.status: tuple[Any, ...] = ()
        self.status_raw = b""

    def _set_layout(self, layout: Layout, old: F64 | None) -> None:
        row = layout.identity_row()
        if old is not None:
            n = min(len(old), layout.curves.start)  # bones keep their state; curves are re-laid
            row[:n] = old[:n]
            prev: Layout = self._layout
            row[layout.curves.start : layout.curves.start + len(self.curve_names) - 1] = old[prev.curves]
        else:
            row[0:3] = 0.0
            assert layout.pos is not None
            pos = row[layout.pos].reshape(layout.n_joints, 3)
            pos[0] = 0.0
        self._layout = layout
        self._row = row
        if hasattr(self, "_flat_cache"):
            self._flat_cache.clear()
        self._rot = row[layout.rot].reshape(layout.n_joints, 4)
        assert layout.pos is not None
        self._pos = row[layout.pos].reshape(layout.n_joints, 3)
        self._curves = row[layout.curves]
        touched = np.zeros(layout.n_curves, dtype=bool)
        keep = min(len(self._curve_touched), layout.n_curves)
        touched[:keep] = self._curve_touched[:keep]
        self._curve_touched = touched

    @property
    def layout(self) -> Layout:
        return self._layout

    @property
    def is_open(self) -> bool:
        """A frame is being built (:meth:`poll` may close it)."""
        return self._open

    @property
    def rot(self) -> F64:
        return self._rot

    def _indices(self, names: tuple[str, ...]) -> _BoneRun:
        """Where a run of bone names goes in the table (cached per distinct run; a sender repeats a few)."""
        got = self._name_cache.get(names)
        if got is None:
            if len(self._name_cache) >= 256:  # a sender that keeps renaming bones: bounded memory
                self._name_cache.clear()
            idx, keep = [], []
            for k, n in enumerate(names):
                c = canonical_bone(n)
                if c is None:
                    self.unknown_bones += 1
                    continue
                i = _BONE_INDEX[c]
                self.wire_names[i] = n
                idx.append(i)
                keep.append(k)
            hips = idx.index(0) if 0 in idx else -1
            at = np.asarray(idx, dtype=np.intp)
            # consecutive table rows (what an ordered sender gives) are written through a slice
            dest: NDArray[np.intp] | slice = at
            if len(idx) and idx == list(range(idx[0], idx[0] + len(idx))):
                dest = slice(idx[0], idx[0] + len(idx))
            got = (at, None if len(keep) == len(names) else np.asarray(keep, dtype=np.intp),
                   hips, len(set(idx)) == len(idx), dest)
            self._name_cache[names] = got
        return got

    def _flat(self, names: tuple[str, ...], run: _BoneRun) -> tuple[NDArray[np.intp], int]:
        """A run of bones as one scatter: for each of its ``(k, 7)`` values (the run's bones the table knows,
        in order) the row position it is written to, and the run's bones as bits."""
        got = self._flat_cache.get(names)
        if got is None:
            at = run[0]
            lay = self._layout
            assert lay.pos is not None
            ix = np.arange(lay.width)
            dst = np.concatenate([ix[lay.pos].reshape(-1, 3)[at], ix[lay.rot].reshape(-1, 4)[at]], axis=1)
            bits = 0
            for i in at.tolist():
                bits |= 1 << i
            got = (dst.astype(np.intp), bits)
            if len(self._flat_cache) >= 256:
                self._flat_cache.clear()
            self._flat_cache[names] = got
        return got

    def _touched_mask(self) -> NDArray[np.bool_]:
        """The bones touched in the frame being built, as a mask (from the bits; only off the hot path)."""
        return _mask(self._tbits, len(self.sent))

    def _curve_indices(self, names: tuple[str, ...]) -> NDArray[np.intp]:
        """Where a run of blend-shape names goes (cached per run, like the bones; a new name re-lays the
        table, which keeps the cached runs valid: existing curves keep their index)."""
        got = self._curve_cache.get(names)
        if got is not None:
            return got
        if len(self._curve_cache) >= 256:
            self._curve_cache.clear()
        out = []
        for n in names:
            i = self._curve_index.get(n)
            if i is None:
                if len(self.curve_names) >= self.max_curves:
                    out.append(-1)  # past the bound: this name's values are dropped
                    continue
                i = len(self.curve_names)
                self.curve_names.append(n)
                self._curve_index[n] = i
                old = self._row
                self._set_layout(Layout(vmc_skeleton(self.curve_names), ROOT_AUX), old)
                self._layout_changed = True
            out.append(i)
        got = self._curve_cache[names] = np.asarray(out, dtype=np.intp)
        return got

    def feed(self, dgram: Datagram, now: float) -> list[AssembledFrame]:
        """Apply one datagram received at ``now`` (seconds); return the frames it closed."""
        out: list[AssembledFrame] = []
        if not self._open and self._last_out_time is not None and now - self._last_arrival > self.gap_s:
            self._begin_epoch()  # back after a silence: what is held is the old epoch's
        self._last_arrival = now
        for op in dgram.ops:
            k = op.kind
            if k == BONES:
                assert op.values is not None
                run = self._indices(op.names)
                idx, keep, hips, unique, _ = run
                if not len(idx):
                    continue
                dst, bits = self._flat(op.names, run)
                vals = op.values if keep is None else op.values[keep]
                if not unique or self._tbits & bits:
                    # a repeated bone starts the next frame: apply the run one bone at a time
                    for i, v in zip(idx.tolist(), vals, strict=True):
                        if self._tbits >> i & 1:
                            self._close(out, now)
                        self._set_bones(np.array([i]), v[None], 0 if i == 0 else -1)
                else:
                    # the usual case: every value of the run lands in the row with one scatter
                    self._row[dst] = vals
                    if hips >= 0:
                        self._row[0:3] = vals[hips, 0:3]  # Hips' local position is the moving root translation
                    self._tbits |= bits
                    self._open = True
            elif k == BLENDS:
                assert op.values is not None
                ci = self._curve_indices(op.names)
                if ci.size and ci.min() < 0:
                    ok = ci >= 0
                    self.dropped_curves += int(len(ci) - np.count_nonzero(ok))
                    self.events += 1
                    self._curves[ci[ok]] = op.values[ok]
                    self._curve_touched[ci[ok]] = True
                else:
                    self._curves[ci] = op.values
                    self._curve_touched[ci] = True
                self._open = True
            elif k == ROOT_POSE:
                assert op.values is not None
                n = len(op.values)
                self._meta[1 : 1 + n] = op.values
                self._meta[14] = 1.0 if n == 13 else 0.0
                self._open = True
            elif k == T:
                t_val = float(op.args[0])
                if not plausible_time(t_val):
                    self.bad_time += 1  # no clock: ignored, the frame is timed by arrival
                    self.events += 1
                    continue
                if self._frame_t is not None and self._open:
                    self._close(out, now)
                if not self._restarting and self._order.peek(t_val, now) is Verdict.RESTART:
                    self._begin_epoch()  # the sender restarted: forget the old epoch before this frame lands
                self._frame_t = t_val
            elif k == APPLY:
                self._applies = True
                self._close(out, now)
            elif k == STATUS:
                self.status, self.status_raw = op.args, op.raw
        return out

    def _set_bones(self, idx: NDArray[np.intp] | slice, vals: F64, hips: int) -> None:
        self._pos[idx] = vals[:, 0:3]
        self._rot[idx] = vals[:, 3:7]
        if hips >= 0:
            self._row[0:3] = vals[hips, 0:3]  # Hips' local position is the moving root translation
        if isinstance(idx, slice):
            self._tbits |= ((1 << idx.stop) - 1) ^ ((1 << idx.start) - 1)
        else:
            for i in np.asarray(idx).tolist():
                self._tbits |= 1 << i
        self._open = True

    def poll(self, now: float) -> list[AssembledFrame]:
        """Close an open frame after ``timeout_s`` without new data — for senders with no end marker.
        Once a sender has shown it ends frames (``Blend/Apply``), a late chunk is waited for instead of
        splitting its frame in two (a host stall between a frame's datagrams is not the end of it)."""
        out: list[AssembledFrame] = []
        limit = self.timeout_s * (20.0 if self._applies else 1.0)
        if self._open and now - self._last_arrival >= limit:
            self._close(out, now)
        return out

    def _frame_time(self, now: float) -> tuple[float | None, bool]:
        """Capture time (arrival, refined by the sender's T deltas; ``None`` marks a late frame) and whether
        this frame starts a new epoch."""
        st = self._frame_t
        restart = False
        if st is None:
            t = now
            restart = self._last_out_time is not None and now - self._last_close > self.gap_s
        else:
            verdict = self._order.check(st, now)
            if verdict is Verdict.LATE:
                return None, False
            if verdict is Verdict.RESTART:
                restart = True
                self._t0 = None
            if self._t0 is None:
                self._t0 = (now, st)
            t = self._t0[0] + (st - self._t0[1])
            # keep the sender clock from drifting away from arrival by more than a second
            if abs(t - now) > 1.0:
                self._t0 = (now, st)
                t = now
        if restart:
            self._last_out_time = None
        if self._last_out_time is not None and t <= self._last_out_time:
            t = self._last_out_time + 1e-6
        self._last_out_time = t
        self._last_close = now
        return t, restart

    def _begin_epoch(self) -> None:
        self._forget_untouched()
        self._restarting = True

    def _forget_untouched(self) -> None:
        """A new epoch: what the sender did not send in this frame is the old epoch's — forget it (bones back
        to the rest pose and unsent, blend shapes not sent in this frame leave the table)."""
        lay = self._layout
        rest = lay.identity_row()
        touched = self._touched_mask()
        stale = ~touched
        self._rot[stale] = rest[lay.rot].reshape(lay.n_joints, 4)[stale]
        assert lay.pos is not None
        self._pos[stale] = rest[lay.pos].reshape(lay.n_joints, 3)[stale]
        if not touched[0]:
            self._row[0:3] = 0.0
        self.sent[:] = False
        self._sent_bits = 0
        self._sent_out = None
        on = self._curve_touched
        if len(self.curve_names) and not on.all():
            keep = [n for n, k in zip(self.curve_names, on.tolist(), strict=True) if k]
            values = self._curves[on].copy()
            bones = self._row[: lay.curves.start].copy()
            self.curve_names = keep
            self._curve_index = {n: i for i, n in enumerate(keep)}
            self._curve_cache.clear()
            self._curve_touched = np.ones(len(keep), dtype=bool)
            self._set_layout(Layout(vmc_skeleton(keep), ROOT_AUX), None)
            self._row[: lay.curves.start] = bones  # the joints' part of the layout is the same
            self._curves[:] = values
            self._layout_changed = True

    def _scrub(self) -> bool:
        """Is the table a pose? If not, take out every entry that is not (NaN, infinity, a non-unit
        quaternion) and say so: a held value that is not a pose must never outlive its frame."""
        row = self._row
        meta = self._meta
        if math.isfinite(float(row.sum())) and math.isfinite(float(meta.sum())):
            norms = np.vecdot(self._rot, self._rot)
            if norms.min() >= 0.9025 and norms.max() <= 1.1025:
                return True
        lay = self._layout
        rest = lay.identity_row()
        bad = ~np.isfinite(self._rot).all(axis=1) | ~np.isfinite(self._pos).all(axis=1)
        with np.errstate(over="ignore", invalid="ignore"):  # huge finite values: their norm is inf, so bad
            norms = np.where(bad, 1.0, np.vecdot(np.nan_to_num(self._rot), np.nan_to_num(self._rot)))
        bad |= (norms < 0.9025) | (norms > 1.1025)
        self._rot[bad] = rest[lay.rot].reshape(lay.n_joints, 4)[bad]
        assert lay.pos is not None
        self._pos[bad] = rest[lay.pos].reshape(lay.n_joints, 3)[bad]
        if bad.any():
            self.sent[bad] = False
            self._sent_bits = _bits(self.sent)
            self._sent_out = None
        if not np.isfinite(row[0:3]).all() or bad[0]:
            row[0:3] = 0.0
        self._curves[~np.isfinite(self._curves)] = 0.0
        if not np.isfinite(meta[1:]).all():
            meta[1:] = 0.0
            meta[7] = 1.0
        return False

    def _close(self, out: list[AssembledFrame], now: float) -> None:
        if not self._open:
            self._frame_t = None
            return
        sender_t = self._frame_t
        t, restart = self._frame_time(now)
        self._open = False
        restart = restart or self._restarting
        if restart:
            self.restarts += 1
            if not self._restarting:
                self._forget_untouched()
            self._restarting = False
        if self._tbits & ~self._sent_bits:
            self.sent |= self._touched_mask()
            self._sent_bits |= self._tbits
            self._sent_out = None
        self._tbits = 0
        self._curve_touched[:] = False
        self._frame_t = None
        if t is None:
            self.late += 1
            self.events += 1
            return
        self._meta[0] = t
        frame = Frame(self._layout, self._meta.copy(), self._row.copy())
        if not self._scrub():
            self.invalid += 1  # the frame still goes out as it came: the performer drops and counts it
            self.events += 1
        if self._sent_out is None:  # one copy while the set of bones sent stays the same: never written to
            self._sent_out = self.sent.copy()
        out.append(AssembledFrame(frame, self._sent_out, sender_t, self._layout_changed, restart))
        self._layout_changed = False


# --- encoding ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EncoderOptions:
    """``bundling``: ``"chunked"`` (bundles of at most ``max_datagram`` bytes), ``"single"`` (one bundle
    per frame, however large) or ``"unbundled"`` (one message per datagram). ``ok_every`` frames an
    ``/VMC/Ext/OK`` goes out (0: never)."""

    bundling: str = "chunked"
    max_datagram: int = 1200
    ok_every: int = 60
    send_root: bool = True


_S = osc.encode_string


def _pose_message(address: str, name: str, n_floats: int) -> tuple[bytes, int]:
    head = _S(address) + _S("," + "s" + "f" * n_floats) + _S(name)
    return head + b"\x00" * (4 * n_floats), len(head)


@dataclass
class _Template:
    datagrams: list[tuple[int, int]]  # (start, end) in buf
    buf: bytearray
    words: NDArray[np.intp]  # float32 word index in buf for each value
    time_word: int


class VmcEncoder:
    """Frames to datagrams (see the module docstring). Stateless across frames but for the template
    cache and the OK cadence; ``Set/Period`` divisors are applied by :meth:`encode`'s flags."""

    def __init__(self, options: EncoderOptions | None = None) -> None:
        self.options = options or EncoderOptions()
        if self.options.bundling not in ("chunked", "single", "unbundled"):
            raise ValueError("bundling is chunked, single or unbundled")
        # templates by layout key: a stream alternates between a few (frames with and without the periodic
        # OK, Set/Period divisors), and each is built once
        self._templates: dict[tuple[Any, ...], _Template] = {}
        self._names: tuple[tuple[str, ...], bytes, tuple[str, ...]] | None = None  # (all names, sent, picked)
        self._frames = 0

    def _build(self, names: Sequence[str], curve_names: Sequence[str], root: bool,
               root_len: int, ok: bool, status: tuple[int, ...]) -> _Template:
        msgs: list[tuple[bytes, int, int]] = []  # bytes, offset of first float, float count
        if ok:
            msgs.append((osc.encode_message(OK, list(status), "i" * len(status)), -1, 0))
        if root:
            b, off = _pose_message(ROOT, "root", root_len)
            msgs.append((b, off, root_len))
        for n in names:
            b, off = _pose_message(BONE, n, 7)
            msgs.append((b, off, 7))
        for c in curve_names:
            b, off = _pose_message(BLEND_VAL, c, 1)
            msgs.append((b, off, 1))
        t_msg = _S(TIME) + _S(",f")
        msgs.append((t_msg + b"\x00" * 4, len(t_msg), 1))
        msgs.append((osc.encode_message(BLEND_APPLY), -1, 0))
        # group into datagrams
        groups: list[list[int]] = []
        mode = self.options.bundling
        if mode == "unbundled":
            groups = [[i] for i in range(len(msgs))]
        elif mode == "single":
            groups = [list(range(len(msgs)))]
        else:
            cur: list[int] = []
            size = 16
            for i, (b, _, _) in enumerate(msgs):
                if cur and size + 4 + len(b) > self.options.max_datagram:
                    groups.append(cur)
                    cur, size = [], 16
                cur.append(i)
                size += 4 + len(b)
            groups.append(cur)
        buf = bytearray()
        datagrams: list[tuple[int, int]] = []
        float_offsets: list[int] = []
        for g in groups:
            start = len(buf)
            if mode != "unbundled":
                buf += osc.BUNDLE_TAG + (osc.IMMEDIATELY).to_bytes(8, "big")
            for i in g:
                b, off, nf = msgs[i]
                if mode != "unbundled":
                    buf += len(b).to_bytes(4, "big", signed=True)
                at = len(buf)
                buf += b
                if nf:
                    float_offsets.extend(range((at + off) // 4, (at + off) // 4 + nf))
            datagrams.append((start, len(buf)))
        words = np.asarray(float_offsets, dtype=np.intp)
        return _Template(datagrams, buf, words[:-1], int(words[-1]))

    def _picked_names(self, names: tuple[str, ...], sent: NDArray[np.bool_]) -> tuple[str, ...]:
        """The wire names of the bones in ``sent``, remembered while the names and the mask stay the same."""
        mask = sent.tobytes()
        last = self._names
        if last is not None and last[1] == mask and last[0] == names:
            return last[2]
        picked = tuple(names[i] for i in np.flatnonzero(sent).tolist())
        self._names = (names, mask, picked)
        return picked

    def encode(self, frame: Frame, sent: NDArray[np.bool_], wire_names: Sequence[str], sender_t: float,
               *, curve_names: Sequence[str] | None = None, status: tuple[int, ...] = (1, 3, 0, 1),
               bones: bool = True, blends: bool = True, root: bool = True, force_ok: bool = False,
               ) -> list[memoryview]:
        """Datagrams for one frame. ``sent`` picks the bones to write (those the source sent);
        ``wire_names`` are their names as the source spelt them. Views into an internal buffer: send them
        before the next call."""
        lay = frame.layout
        sk = lay.skeleton
        curve_names = tuple(sk.curve_names if curve_names is None else curve_names) if blends else ()
        root_on = root and self.options.send_root
        root_len = 13 if frame.meta[-1] == 1.0 and lay.aux_size >= ROOT_AUX else 7
        every = self.options.ok_every
        ok = force_ok or (every > 0 and self._frames % every == 0)
        self._frames += 1
        if bones:
            every_bone = bool(sent.all())
            idx = np.flatnonzero(sent)
            names = self._picked_names(tuple(wire_names), sent)
        else:
            every_bone = False
            idx = np.zeros(0, dtype=np.intp)
            names = ()
        key = (names, curve_names, root_on, root_len, ok, status if ok else ())
        tpl = self._templates.get(key)
        if tpl is None:
            if len(self._templates) >= 8:
                self._templates.clear()
            tpl = self._templates[key] = self._build(names, curve_names, root_on, root_len, ok, status)
        values: list[F64] = []
        if root_on:
            if lay.aux_size >= ROOT_AUX:
                values.append(frame.meta[1 : 1 + root_len])
            else:
                values.append(np.array([0, 0, 0, 0, 0, 0, 1.0]))
        if len(idx):
            pose = np.empty((len(idx), 7))
            pos = frame.pos if frame.pos is not None else sk.offsets
            sel = slice(None) if every_bone else idx  # every bone (the usual case): no gather
            pose[:, 0:3] = pos[sel]
            if idx[0] == 0:
                pose[0, 0:3] = frame.root  # Hips: the root translation
            pose[:, 3:7] = frame.rot[sel]
            values.append(pose.ravel())
        if curve_names:
            values.append(frame.curves if len(frame.curves) == len(curve_names) else np.zeros(len(curve_names)))
        view = np.frombuffer(tpl.buf, dtype=">f4")
        if len(tpl.words):
            view[tpl.words] = np.concatenate(values) if len(values) > 1 else values[0]
        view[tpl.time_word] = sender_t
        mv = memoryview(tpl.buf)
        return [mv[a:b] for a, b in tpl.datagrams]
