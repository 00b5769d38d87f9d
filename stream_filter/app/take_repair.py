"""Repair of takes left open: the service and its writer both died during a take (SIGKILL, a power cut),
so the sidecar still says ``complete: null`` and the files end wherever the last write stopped.

The recorder repairs every such take when the service starts (not at the next ``record``), in a thread;
a take started by this run of the service is never touched (its stamp is later than the start's).
Repairing one take (:func:`repair_take`) makes it consistent or marks it unusable, with the reason:

* the raw BVH, the ``.times`` file and the ``.rows`` file are cut to the frames all three hold whole (a
  partial last line or row goes), the styled file to at most that many, and each BVH's ``Frames:`` count
  is set to what is left;
* a file without its whole header (a take killed in its first moments) cannot be rebuilt: the take is
  marked ``usable: false`` with the reason, and ``apply --take`` refuses it;
* the sidecar gets ``complete: false``, the frame counts, and a reason: the one already there (the writer
  writes the real one, a full disk say, when it happens) or "the service stopped during the take".

Only regular files inside the take's own folder are opened, never through a link (``O_NOFOLLOW``) and
never one with a second name (a hard link: the writer's files have one), the folder itself a real folder
directly under ``[record] dir``: a sidecar naming ``../../x.bvh`` (refused by :meth:`TakeInfo.from_json`
already) or a link planted in the folder cannot have the repair cut a file elsewhere. A sidecar that does
not parse names nothing the repair may trust: it is logged and left alone (``apply --take`` refuses it).
"""

from __future__ import annotations

import contextlib
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stream_filter.logs import get_logger
from stream_filter.regular_file import read_regular
from stream_filter.take import MAX_SIDECAR_BYTES, TakeInfo

__all__ = ["repair_takes", "repair_take", "Repaired", "DEFAULT_REASON"]
#: where a BVH's header must end (1,024 joints take about 150 kB)
_HEADER_MAX = 4 << 20
log = get_logger("recorder")
_CHUNK = 8 << 20
DEFAULT_REASON = "the service stopped during the take (repaired when the recorder next started)"


@dataclass(frozen=True)
class Repaired:
    """What the repair did to one take."""

    sidecar: Path
    raw: int  # frames left in the raw parts
    styled: int
    usable: bool
    reason: str


def _open_regular(path: Path, flags: int) -> int:
    """A descriptor on ``path`` if it is a regular file reached without a link, and with no other name (a
    hard link); raises :class:`OSError`."""
    fd = os.open(path, flags | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise OSError(f"{path} is not a regular file")
        if st.st_nlink != 1:  # a hard link: the same file is outside the folder too (the writer's have one)
            raise OSError(f"{path} has another name (a hard link) outside the take")
    except BaseException:
        os.close(fd)
        raise
    return fd


def _line_ends(fd: int, start: int) -> np.ndarray:
    """Byte offsets just past each ``\\n`` from ``start`` on (read in chunks: memory bounded by the lines)."""
    out = []
    at = start
    while True:
        chunk = os.pread(fd, _CHUNK, at)
        if not chunk:
            break
        out.append(np.flatnonzero(np.frombuffer(chunk, np.uint8) == 10) + at + 1)
        at += len(chunk)
    return np.concatenate(out) if out else np.zeros(0, dtype=np.intp)


@dataclass
class _Part:
    fd: int
    body: int  # where the rows start
    ends: np.ndarray  # offsets past each whole row
    count_at: int = -1  # where the Frames: field starts, and its width
    count_width: int = 0

    def cut(self, n: int) -> None:
        os.ftruncate(self.fd, int(self.ends[n - 1]) if n else self.body)
        if self.count_at >= 0:
            os.pwrite(self.fd, str(n).ljust(self.count_width).encode(), self.count_at)


def _bvh_part(fd: int) -> _Part | None:
    head = os.pread(fd, _HEADER_MAX, 0)
    at = head.find(b"\nFrames:")
    ft = head.find(b"\nFrame Time:", at + 1)
    body = head.find(b"\n", ft + 1) + 1
    if at < 0 or ft < 0 or body <= 0:
        return None
    count_at = at + len(b"\nFrames:")
    while head[count_at : count_at + 1] == b" ":
        count_at += 1
    width = ft - count_at
    if width < 1:
        return None
    return _Part(fd, body, _line_ends(fd, body), count_at, width)


def repair_take(side: Path, reason: str = DEFAULT_REASON) -> Repaired | None:
    """Make the take of the sidecar ``side`` consistent, or mark it unusable (module docstring); None when
    there was nothing to repair (closed already, or not a sidecar the repair may touch)."""
    try:
        folder = side.parent
        if not stat.S_ISDIR(os.lstat(folder).st_mode) or not stat.S_ISREG(os.lstat(side).st_mode):
            return None
        info = TakeInfo.from_json(read_regular(side, MAX_SIDECAR_BYTES).decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:  # nothing in it can be trusted to name the files to cut
        log.warning("take %s: its sidecar is damaged (%s): not repaired, and apply --take refuses it", side, e)
        return None
    except OSError:
        return None
    if info.complete is not None:
        return None
    fds: list[int] = []
    parts: dict[str, _Part | None] = {}
    try:
        for key in ("raw", "styled", "times", "rows"):
            name = getattr(info, key)
            if name is None:
                continue
            try:
                fd = _open_regular(folder / name, os.O_RDWR)
            except OSError:
                parts[key] = None
                continue
            fds.append(fd)
            if key in ("raw", "styled"):
                parts[key] = _bvh_part(fd)
            elif key == "times":
                parts[key] = _Part(fd, 0, _line_ends(fd, 0))
            else:
                size = os.fstat(fd).st_size
                row = 8 * info.row_width
                ends = np.arange(row, size + 1, row) if row > 0 else np.zeros(0, dtype=np.intp)
                parts[key] = _Part(fd, 0, ends)
        missing = [k for k in ("raw", "styled", "times") if parts.get(k) is None]
        if info.rows is not None and parts.get("rows") is None:
            missing.append("rows")
        usable = not missing
        n = min(len(p.ends) for k, p in parts.items() if p is not None and k != "styled") if usable else 0
        styled = parts.get("styled")
        n_styled = min(len(styled.ends), n) if styled is not None and usable else 0
        if usable:
            for key, p in parts.items():
                assert p is not None
                p.cut(n_styled if key == "styled" else n)
        why = info.reason or reason
        if not usable:
            why += (f"; unusable: {', '.join(missing)} " + ("has" if len(missing) == 1 else "have") +
                    " no whole header or is missing (the take was cut off in its first moments)")
        elif n == 0:
            usable = False
            why += "; unusable: no frame was written before it stopped"
        info.frames = {"raw": n, "styled": n_styled}
        info.complete = False
        info.reason = why
        info.usable = usable
        tmp = folder / (side.name + ".repair")
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        with os.fdopen(fd, "w") as f:
            f.write(info.to_json())
        os.replace(tmp, side)
        return Repaired(side, n, n_styled, usable, why)
    except OSError:
        return None
    finally:
        for fd in fds:
            os.close(fd)


def repair_takes(folder: Path, before: str | None = None) -> list[Repaired]:
    """Repair every take left open under ``folder`` (``<folder>/<take>/*.take.json``) that started before
    the UTC stamp ``before`` (:func:`stream_filter.take.utc_stamp`; None: every one)."""
    out: list[Repaired] = []
    try:
        if not stat.S_ISDIR(os.stat(folder).st_mode):
            return out
        takes = sorted((e for e in os.scandir(folder) if e.is_dir(follow_symlinks=False)), key=lambda e: e.name)
    except OSError:
        return out
    for entry in takes:
        try:
            sides = sorted(e.path for e in os.scandir(entry.path)
                           if e.name.endswith(".take.json") and e.is_file(follow_symlinks=False))
        except OSError:
            continue
        for side in sides:
            if before is not None and _started(Path(side)) >= before:
                continue
            done = repair_take(Path(side))
            if done is not None:
                out.append(done)
    return out


def _started(side: Path) -> str:
    try:
        return TakeInfo.from_json(read_regular(side, MAX_SIDECAR_BYTES).decode("utf-8")).started_utc
    except (OSError, ValueError, UnicodeDecodeError):
        return ""
