"""A recorded take read back for ``apply --take``: its sidecar, exact input rows and capture times, each
read as a bounded regular file and checked against the others and against the raw BVH.

A take's parts must agree before it is replayed, or the replay is not the take: the raw BVH, the
``.times`` file and the ``.rows`` file hold the same number of frames, the one the sidecar gives; the
sidecar's joints are the BVH's, its neutral pose a row of the live layout with unit rotations; the raw
BVH's values are the ones the rows give (a raw file edited by hand, or another take's, is refused: replay
it without ``--take``). A take the repair marked unusable is refused with the repair's reason. Every
refusal is one line (:class:`~stream_filter.errors.InputError`).

Files are read only when they are regular files (never a device: ``"show": "/dev/zero"`` would be read
forever) and at most a bounded size; the sidecar names only files in its own folder
(:meth:`~stream_filter.take.TakeInfo.from_json`).
"""

from __future__ import annotations

import math
import os
import stat
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from stream_filter.errors import InputError
from stream_filter.pose import FrameBlock, Layout, Skeleton
from stream_filter.regular_file import NotRegularFile, read_regular
from stream_filter.take import MAX_NUMBER, MAX_SIDECAR_BYTES, TakeInfo

from .bvh import BvhClip, channel_motion, reorder

__all__ = ["RecordedTake", "read_sidecar", "load_take", "check_regular", "MAX_SHOW_BYTES"]
#: the largest show file (config) a take may name: a config is a few kB
MAX_SHOW_BYTES = 16 << 20
#: how far the raw BVH may be from what the rows give (its values are written round-trip, so on the
#: machine that recorded it they agree exactly; another machine's trigonometry may differ in the last bits)
MATCH_TOLERANCE = 1e-6


@dataclass(frozen=True)
class RecordedTake:
    """What :func:`load_take` read: the sidecar, the live skeleton the take ran on, and the raw frames
    exactly as the pipeline got them (``None`` for a take from before rows were kept: the raw BVH's)."""

    info: TakeInfo
    skeleton: Skeleton | None
    frames: FrameBlock | None
    times: NDArray[np.float64] | None


def _shown(path: Path) -> str:
    text = repr(str(path))
    return text if len(text) <= 120 else f"{text[:100]}... ({len(text)} characters)"


def check_regular(path: Path, limit: int, what: str) -> int:
    """The size of ``path`` if it is a regular file of at most ``limit`` bytes; :class:`InputError` otherwise."""
    try:
        st = os.stat(path)
    except OSError as e:
        raise InputError(f"cannot read {what} {_shown(path)}: {e.strerror or e}") from None
    except ValueError:
        raise InputError(f"cannot read {what} {_shown(path)}: not a valid file name") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{what} {_shown(path)} is not a regular file")
    if st.st_size > limit:
        raise InputError(f"{what} {_shown(path)} is {st.st_size} bytes, more than the {limit} it may be")
    return st.st_size


def _read(path: Path, limit: int, what: str) -> bytes:
    check_regular(path, limit, what)
    try:
        return read_regular(path, limit)  # checked again on what was opened: a file swapped in meanwhile
    except OSError as e:
        raise InputError(f"cannot read {what} {_shown(path)}: {e.strerror or e}") from None
    except NotRegularFile as e:
        raise InputError(f"cannot read {what} {_shown(path)}: {e}") from None


def read_sidecar(path: Path) -> TakeInfo:
    """The sidecar at ``path`` (a regular file of at most :data:`MAX_SIDECAR_BYTES`), checked."""
    data = _read(path, MAX_SIDECAR_BYTES, "the take")
    try:
        return TakeInfo.from_json(data.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{_shown(path)} is not a take sidecar: {e}") from None


def load_take(side: Path, info: TakeInfo, clip: BvhClip) -> RecordedTake:
    """Read the parts of the take ``info`` (the sidecar at ``side``) whose raw BVH is ``clip``, and check
    that they agree (module docstring)."""
    if not info.usable:
        raise InputError(f"the take {_shown(side)} is unusable: {info.reason or 'no reason given'}")
    folder = side.parent
    names = clip.skeleton.names
    joints = tuple(info.joints) if info.joints is not None else names
    if sorted(joints) != sorted(names):
        lacking = [j for j in joints if j not in names] or [j for j in names if j not in joints]
        raise InputError(f"the take's joints do not match the raw BVH's: {lacking[0][:60]!r} is in one and not "
                         "the other (another take's raw file?)")
    n = clip.n_frames
    counts = {"the raw BVH": n}
    if info.frames.get("raw", n) != n:
        counts["the sidecar"] = info.frames["raw"]
    times = None
    times_path = folder / info.times
    if info.rows is not None or os.path.lexists(times_path):
        text = _read(times_path, MAX_SIDECAR_BYTES + 64 * n, "the take's times")
        try:
            times = np.array(text.decode("ascii").split(), dtype=np.float64)
        except (ValueError, UnicodeDecodeError):
            raise InputError(f"{_shown(times_path)} holds a value that is not a time") from None
        if not np.isfinite(times).all() or (len(times) and np.abs(times).max() > 1e15):
            raise InputError(f"{_shown(times_path)} holds a time that is not finite")
        counts["the .times file"] = len(times)
    sk = _live_skeleton(clip.skeleton, info, joints)
    frames = None
    if info.rows is not None:
        rows_path = folder / info.rows
        width = Layout(sk).width
        if info.row_width != width:
            raise InputError(f"the take's rows are {info.row_width} values wide, its skeleton's {width}: "
                             "the sidecar does not describe this take")
        size = check_regular(rows_path, 1 << 62, "the take's rows")  # read only once the counts agree
        counts["the .rows file"] = size // (8 * width) if size % (8 * width) == 0 else -1
        if len(set(counts.values())) == 1:
            data = np.fromfile(rows_path, dtype="<f8").astype(np.float64).reshape(n, width)
            if not np.isfinite(data).all() or np.abs(data).max(initial=0.0) > MAX_NUMBER:
                raise InputError(f"{_shown(rows_path)} holds a value that is not finite or beyond {MAX_NUMBER:g}")
            meta = np.zeros((n, 1))
            assert times is not None
            meta[:, 0] = times
            frames = FrameBlock(Layout(sk), meta, data)
    if len(set(counts.values())) != 1:
        said = ", ".join(f"{k} {'a part row' if v < 0 else v}" for k, v in counts.items())
        raise InputError(f"the take's parts disagree ({said} frames): it was cut off while being written; the "
                         "service repairs it when it next starts")
    if info.neutral is not None:
        _check_neutral(info, sk)
    if frames is not None:
        _check_matches(clip, frames, side)
    return RecordedTake(info, sk if frames is not None else None, frames, times)


def _live_skeleton(file_sk: Skeleton, info: TakeInfo, joints: tuple[str, ...]) -> Skeleton:
    """The skeleton the take ran on live: the file's, its joints in the live order, with the take's blend
    shapes, convention and up axis."""
    sk, _ = reorder(file_sk, None, joints)
    return replace(sk, curve_names=tuple(info.curve_names or ()), convention=info.convention, up_axis=info.up_axis)


def _check_neutral(info: TakeInfo, sk: Skeleton) -> None:
    assert info.neutral is not None
    lay = Layout(replace(sk, curve_names=tuple(info.curve_names or ())))
    row = np.asarray(info.neutral, dtype=np.float64)
    if info.rows is None:  # a take from before rows were kept: the BVH's layout, the curves left out
        lay = Layout(replace(sk, curve_names=()))
        row = row[: len(row) - info.curves] if info.curves else row
    if len(row) != lay.width:
        raise InputError(f"the take's neutral pose has {len(row)} values, its skeleton {lay.width}")
    norms = np.linalg.norm(lay.rot_view(row[None])[0], axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-3)
    if len(bad):
        j = int(bad[0])
        raise InputError(f"the take's neutral pose: the rotation of {sk.names[j]!r} is not a unit quaternion "
                         f"(its norm is {float(norms[j]):.6g})")


def _check_matches(clip: BvhClip, frames: FrameBlock, side: Path) -> None:
    """The raw BVH holds what the rows give (written round-trip from them), or it is not this take's."""
    _, filed = reorder(frames.layout.skeleton, frames, clip.skeleton.names)
    assert filed is not None
    data = filed.data[:, : clip.frames.layout.width]
    motion = channel_motion(clip, FrameBlock(clip.frames.layout, filed.meta, np.ascontiguousarray(data)))
    diff = np.abs(motion - clip.motion)
    worst = float(diff.max(initial=0.0))
    if not worst <= MATCH_TOLERANCE or math.isnan(worst):
        i = int(np.argmax(diff.max(axis=1)))
        raise InputError(f"the raw BVH is not the one the take {_shown(side)} recorded (frame {i} differs from its "
                         f"rows by {worst:.3g}): edited, or another take's? Replay it without --take")
