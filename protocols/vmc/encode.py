"""VMC encoding: frames to datagrams.

Theory of operation
-------------------
:class:`VmcEncoder` writes a frame as datagrams of chunked bundles (≤ 1,200 bytes by default; one bundle or
unbundled messages on request) whose pose arguments are all float32 — EVMC4U drops a message with any other
numeric type — with one relative ``/VMC/Ext/T`` per frame, a periodic ``/VMC/Ext/OK``, and
``/VMC/Ext/Blend/Apply`` closing every frame. The byte layout is a template: per frame, one numpy
assignment writes every float into a preallocated buffer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocols.osc import codec as osc
from stream_filter.pose import Frame

from .wire import BLEND_APPLY, BLEND_VAL, BONE, F64, OK, ROOT, ROOT_AUX, TIME

__all__ = ["EncoderOptions", "VmcEncoder"]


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
