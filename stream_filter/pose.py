"""The pose model: a skeleton, and frames packed as one row of float64 per frame.

A performer has a :class:`Skeleton` (joint names, parents, rest offsets, curve names) and a stream of
poses. Every quantity of a pose lives in one packed row so that buffering, copying and time-warping a
frame are single numpy operations, and every filter sees all joints at once:

``data`` row (what filters may change)::

    root (3) | rot (J*4, xyzw local rotations) | pos (J*3, local positions, optional) | curves (C)

``meta`` row (carried along unchanged, delayed with the frame)::

    time (1, capture time in seconds) | aux (A, pass-through values a protocol wants kept per frame)

A :class:`FrameBlock` holds ``n`` such rows (``data`` is ``(n, D)``); its properties are views shaped per
quantity: ``rot`` is ``(n, J, 4)``, ``root`` ``(n, 3)``, ``curves`` ``(n, C)``. A :class:`Frame` is one row.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import FrameError

__all__ = ["Skeleton", "Layout", "FrameBlock", "Frame", "MAX_PERFORMER_ID_BYTES", "performer_id_ok"]

F64 = NDArray[np.float64]

#: The longest performer id, in bytes of UTF-8 — bytes, not characters, because every wire that carries
#: an id measures bytes: the binary pose frame's one-byte length field (at most 255), MQTT topic levels.
#: One limit for every decoder (WebSocket/MQTT JSON and binary frames, MQTT topic levels) and every
#: encoder, so that whatever one side accepts the other can write.
MAX_PERFORMER_ID_BYTES: Final = 128


def performer_id_ok(pid: object) -> bool:
    """Is ``pid`` a usable performer id: a non-empty ``str`` of at most :data:`MAX_PERFORMER_ID_BYTES`
    bytes of UTF-8? (A string with a lone surrogate has no UTF-8 form, so it is not.)"""
    if not isinstance(pid, str) or not pid or len(pid) > MAX_PERFORMER_ID_BYTES:  # a char is >= 1 byte
        return False
    try:
        return len(pid.encode("utf-8")) <= MAX_PERFORMER_ID_BYTES
    except UnicodeEncodeError:
        return False


@dataclass(frozen=True, eq=False)
class Skeleton:
    """Joint hierarchy of one performer.

    ``parents[i]`` is the index of joint ``i``'s parent (``-1`` for the root) and always less than ``i``,
    so a forward pass in index order visits parents first. ``offsets`` are rest-pose local translations
    ``(J, 3)`` in the source's units. ``unit_m`` converts those units to metres (1.0 for VMC, 0.056444 for
    CMU BVH). ``up_axis`` is the vertical axis index (1: Y up).
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: F64
    curve_names: tuple[str, ...] = ()
    has_positions: bool = False
    unit_m: float = 1.0
    up_axis: int = 1
    convention: str = "unity"

    def __post_init__(self) -> None:
        n = len(self.names)
        if n == 0:
            raise FrameError("a skeleton needs at least one joint")
        if len(set(self.names)) != n:
            dup = sorted({x for x in self.names if self.names.count(x) > 1})
            raise FrameError(f"duplicate joint names: {dup}")
        if len(self.parents) != n:
            raise FrameError(f"{n} names but {len(self.parents)} parents")
        for i, p in enumerate(self.parents):
            if not (-1 <= p < i):
                raise FrameError(f"joint {self.names[i]!r}: parent index {p} must be -1 or an earlier joint")
        offsets = np.asarray(self.offsets, dtype=np.float64).reshape(n, 3)
        object.__setattr__(self, "offsets", offsets)
        offsets.setflags(write=False)
        if len(set(self.curve_names)) != len(self.curve_names):
            raise FrameError("duplicate curve names")

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @cached_property
    def index(self) -> dict[str, int]:
        return {name: i for i, name in enumerate(self.names)}

    @cached_property
    def parent_array(self) -> NDArray[np.intp]:
        return np.asarray(self.parents, dtype=np.intp)

    @cached_property
    def depth(self) -> NDArray[np.intp]:
        """Hierarchy depth counting only real bones: a zero-length joint (CMU's ``LHipJoint``) adds no level."""
        d = np.zeros(self.n_joints, dtype=np.intp)
        lengths = np.linalg.norm(self.offsets, axis=1)
        for i, p in enumerate(self.parents):
            if p >= 0:
                d[i] = d[p] + (1 if lengths[i] > 0 else 0)
        return d

    @cached_property
    def levels(self) -> tuple[NDArray[np.intp], ...]:
        """Joints grouped by raw hierarchy depth (for level-parallel forward kinematics)."""
        raw = np.zeros(self.n_joints, dtype=np.intp)
        for i, p in enumerate(self.parents):
            if p >= 0:
                raw[i] = raw[p] + 1
        return tuple(np.flatnonzero(raw == k) for k in range(int(raw.max()) + 1))

    @cached_property
    def rest_positions(self) -> F64:
        """World positions ``(J, 3)`` of the rest pose (identity rotations, rest offsets, root at the
        origin): forward kinematics with nothing turned, a sum along each chain. Read-only."""
        world = np.zeros((self.n_joints, 3))
        for i, p in enumerate(self.parents):  # once per skeleton
            world[i] = self.offsets[i] + (world[p] if p >= 0 else 0.0)
        world.setflags(write=False)
        return world

    @cached_property
    def height(self) -> float:
        """A characteristic body length in skeleton units (root to farthest joint along the rest pose)."""
        world = self.rest_positions
        extent = float(np.ptp(world[:, self.up_axis])) if self.n_joints > 1 else 0.0
        return extent if extent > 0 else 1.0

    def with_curves(self, curve_names: Sequence[str]) -> Skeleton:
        return Skeleton(
            self.names, self.parents, self.offsets, tuple(curve_names), self.has_positions,
            self.unit_m, self.up_axis, self.convention,
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "joints": list(self.names),
            "parents": list(self.parents),
            "offsets": self.offsets.tolist(),
            "curves": list(self.curve_names),
            "has_positions": self.has_positions,
            "unit_m": self.unit_m,
            "up_axis": self.up_axis,
            "convention": self.convention,
        }


@dataclass(frozen=True, eq=False)
class Layout:
    """Column layout of packed frames for one skeleton (plus ``aux`` pass-through columns)."""

    skeleton: Skeleton
    aux_size: int = 0
    root: slice = field(init=False)
    rot: slice = field(init=False)
    pos: slice | None = field(init=False)
    curves: slice = field(init=False)
    width: int = field(init=False)
    n_joints: int = field(init=False)
    n_curves: int = field(init=False)
    meta_width: int = field(init=False)

    def __post_init__(self) -> None:
        j = self.skeleton.n_joints
        c = len(self.skeleton.curve_names)
        object.__setattr__(self, "n_joints", j)
        object.__setattr__(self, "n_curves", c)
        object.__setattr__(self, "meta_width", 1 + self.aux_size)
        at = 3
        object.__setattr__(self, "root", slice(0, 3))
        object.__setattr__(self, "rot", slice(at, at + 4 * j))
        at += 4 * j
        if self.skeleton.has_positions:
            object.__setattr__(self, "pos", slice(at, at + 3 * j))
            at += 3 * j
        else:
            object.__setattr__(self, "pos", None)
        object.__setattr__(self, "curves", slice(at, at + c))
        at += c
        object.__setattr__(self, "width", at)

    @cached_property
    def linear(self) -> NDArray[np.intp]:
        """Columns that interpolate linearly (everything but rotations)."""
        cols = list(range(0, 3))
        if self.pos is not None:
            cols += list(range(self.pos.start, self.pos.stop))
        cols += list(range(self.curves.start, self.curves.stop))
        return np.asarray(cols, dtype=np.intp)

    def identity_row(self) -> F64:
        """Rest pose: zero root translation, identity rotations, rest offsets, zero curves."""
        row = np.zeros(self.width)
        self.rot_view(row[None])[0, :, 3] = 1.0
        if self.pos is not None:
            row[self.pos] = self.skeleton.offsets.ravel()
        return row

    def rot_view(self, data: F64) -> F64:
        return data[:, self.rot].reshape(len(data), self.n_joints, 4)

    def pos_view(self, data: F64) -> F64 | None:
        if self.pos is None:
            return None
        return data[:, self.pos].reshape(len(data), self.n_joints, 3)


class FrameBlock:
    """``n`` consecutive frames of one performer, packed (see the module docstring)."""

    __slots__ = ("data", "layout", "meta")

    def __init__(self, layout: Layout, meta: F64, data: F64) -> None:
        self.layout = layout
        self.meta = meta
        self.data = data

    # construction -------------------------------------------------------------------------------------
    @classmethod
    def empty(cls, layout: Layout, n: int) -> FrameBlock:
        return cls(layout, np.zeros((n, layout.meta_width)), np.zeros((n, layout.width)))

    @classmethod
    def from_arrays(
        cls,
        layout: Layout,
        time: ArrayLike,
        root: ArrayLike,
        rot: ArrayLike,
        pos: ArrayLike | None = None,
        curves: ArrayLike | None = None,
        aux: ArrayLike | None = None,
    ) -> FrameBlock:
        t = np.atleast_1d(np.asarray(time, dtype=np.float64))
        n = len(t)
        block = cls.empty(layout, n)
        block.meta[:, 0] = t
        block.data[:, layout.root] = np.asarray(root, dtype=np.float64).reshape(n, 3)
        block.data[:, layout.rot] = np.asarray(rot, dtype=np.float64).reshape(n, -1)
        if layout.pos is not None:
            if pos is None:
                block.data[:, layout.pos] = layout.skeleton.offsets.ravel()
            else:
                block.data[:, layout.pos] = np.asarray(pos, dtype=np.float64).reshape(n, -1)
        if layout.n_curves:
            if curves is None:
                raise FrameError("skeleton has curves but none were given")
            block.data[:, layout.curves] = np.asarray(curves, dtype=np.float64).reshape(n, -1)
        if layout.aux_size and aux is not None:
            block.meta[:, 1:] = np.asarray(aux, dtype=np.float64).reshape(n, -1)
        return block

    @classmethod
    def concat(cls, layout: Layout, blocks: Iterable[FrameBlock]) -> FrameBlock:
        blocks = [b for b in blocks if len(b)]
        if not blocks:
            return cls.empty(layout, 0)
        if len(blocks) == 1:
            return blocks[0]
        return cls(
            layout,
            np.concatenate([b.meta for b in blocks]),
            np.concatenate([b.data for b in blocks]),
        )

    # views ---------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.data)

    @property
    def time(self) -> F64:
        return self.meta[:, 0]

    @property
    def aux(self) -> F64:
        return self.meta[:, 1:]

    @property
    def root(self) -> F64:
        return self.data[:, self.layout.root]

    @property
    def rot(self) -> F64:
        return self.layout.rot_view(self.data)

    @property
    def pos(self) -> F64 | None:
        return self.layout.pos_view(self.data)

    @property
    def curves(self) -> F64:
        return self.data[:, self.layout.curves]

    def __getitem__(self, index: slice) -> FrameBlock:
        return FrameBlock(self.layout, self.meta[index], self.data[index])

    def frame(self, i: int) -> Frame:
        return Frame(self.layout, self.meta[i], self.data[i])

    def frames(self) -> list[Frame]:
        return [Frame(self.layout, self.meta[i], self.data[i]) for i in range(len(self.data))]

    def copy(self) -> FrameBlock:
        return FrameBlock(self.layout, self.meta.copy(), self.data.copy())


class Frame:
    """One pose: views into a packed row. ``rot`` is ``(J, 4)``, ``root`` ``(3,)``, ``curves`` ``(C,)``."""

    __slots__ = ("data", "layout", "meta")

    def __init__(self, layout: Layout, meta: F64, data: F64) -> None:
        self.layout = layout
        self.meta = meta
        self.data = data

    @classmethod
    def from_arrays(
        cls,
        layout: Layout,
        time: float,
        root: ArrayLike,
        rot: ArrayLike,
        pos: ArrayLike | None = None,
        curves: ArrayLike | None = None,
        aux: ArrayLike | None = None,
    ) -> Frame:
        return FrameBlock.from_arrays(layout, [time], root, rot, pos, curves, aux).frame(0)

    @property
    def time(self) -> float:
        return float(self.meta[0])

    @property
    def aux(self) -> F64:
        return self.meta[1:]

    @property
    def root(self) -> F64:
        return self.data[self.layout.root]

    @property
    def rot(self) -> F64:
        return self.data[self.layout.rot].reshape(self.layout.n_joints, 4)

    @property
    def pos(self) -> F64 | None:
        if self.layout.pos is None:
            return None
        return self.data[self.layout.pos].reshape(self.layout.n_joints, 3)

    @property
    def curves(self) -> F64:
        return self.data[self.layout.curves]

    def as_block(self) -> FrameBlock:
        return FrameBlock(self.layout, self.meta[None], self.data[None])
