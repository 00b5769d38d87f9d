"""The take writer process: batches of live rows in, BVH files out (the recorder's other half).

Theory of operation
-------------------
:class:`stream_filter.app.recorder.Recorder` (in the service) packs each performer's rows into batches and
hands them over a bounded queue; :func:`writer_main` runs in a process of its own (spawned), so the costly
part, turning rows into Euler angles and formatting text, holds neither the service's GIL nor its event
loop. Ops on the queue: ``open`` (a take's folder, show file, sidecar and three files), ``rows``,
``events`` (live changes for the sidecar), ``close``, ``save`` (a show file) and ``quit``, each in a
``batch``. What happens is reported on the status queue: ``error`` (a disk error ended a take),
``closed``, ``saved``, ``save_error``, ``repaired``.

Crash safety: every ``flush_s`` each file is flushed and its fixed-width ``Frames:`` count rewritten in
place, so a file is a valid BVH of everything flushed whatever happens next; the writer notices when the
service is gone (even SIGKILLed), writes what it still has and closes the takes; takes left open by a
writer that died too are repaired when the writer next starts (:mod:`stream_filter.app.take_repair`).
"""

from __future__ import annotations

import contextlib
import errno
import os
import queue
from pathlib import Path
from typing import Any

import numpy as np

from stream_filter.pose import Skeleton
from stream_filter.take import TakeInfo

from .take_repair import repair_takes

__all__ = ["writer_main", "error_kind", "describe_error"]

_KINDS = {errno.ENOSPC: "disk_full", errno.EDQUOT: "disk_full", errno.EFBIG: "file_too_large",
          errno.EACCES: "permission", errno.EPERM: "permission", errno.EROFS: "read_only",
          errno.ENOENT: "missing_folder", errno.ENOTDIR: "missing_folder"}


def error_kind(e: OSError) -> str:
    return _KINDS.get(e.errno or 0, "io")


def describe_error(e: OSError, what: str) -> str:
    name = errno.errorcode.get(e.errno or 0, "")
    text = {"disk_full": "the disk is full", "file_too_large": "the file is too large for this file system or "
            "limit", "permission": "no permission", "read_only": "the file system is read-only",
            "missing_folder": "the folder does not exist and cannot be made"}.get(error_kind(e), e.strerror or str(e))
    return f"{text} ({name}) writing {what}" if name else f"{text} writing {what}"



class _File:
    def __init__(self, path: Path, header: str = "", count_at: int = -1) -> None:
        self.path = path
        self.f = open(path, "w", newline="", buffering=1 << 16)  # noqa: SIM115 - held for the take's life
        self.count_at = count_at
        self.n = 0
        if header:
            self.f.write(header)

    def flush(self) -> None:
        from stream_filter.offline.bvh import frames_field

        self.f.flush()
        if self.count_at >= 0:
            os.pwrite(self.f.fileno(), frames_field(self.n).encode(), self.count_at)

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self.f.close()


class _WTake:
    def __init__(self, tid: int, folder: Path, files: dict[str, str], skeleton: Skeleton, aux: int, fps: float,
                 show: str, info: dict[str, Any], precision: int) -> None:
        from stream_filter.offline.bvh import file_order, skeleton_clip, stream_header
        from stream_filter.pose import Layout

        self.tid = tid
        self.folder = folder
        self.names = files
        self.info = info
        self.precision = precision
        self.clip = skeleton_clip(skeleton, fps)
        self.layout = Layout(skeleton, aux)
        self.skeleton = skeleton
        self.order = file_order(skeleton)
        self.ref: list[Any] = []  # raw channel rows not yet matched by a styled row (the Euler references)
        self.dirty = True
        self.files: dict[str, _File] = {}
        folder.mkdir(parents=True, exist_ok=True)
        (folder / files["show"]).write_text(show)
        self.write_info()
        header, at, _ = stream_header(self.clip)
        for k in ("raw", "styled"):
            self.files[k] = _File(folder / files[k], header, at)
        self.files["times"] = _File(folder / files["times"])

    def write_info(self) -> None:
        tmp = self.folder / (self.names["take"] + ".tmp")
        tmp.write_text(TakeInfo(**self.info).to_json())
        os.replace(tmp, self.folder / self.names["take"])
        self.dirty = False

    def block(self, rows: Any) -> Any:
        from stream_filter.offline.bvh import reorder
        from stream_filter.pose import FrameBlock

        _, out = reorder(self.skeleton, FrameBlock(self.layout, np.zeros((len(rows), self.layout.meta_width)), rows),
                         self.order)
        return out

    def rows(self, raw: Any, times: Any, styled: Any) -> None:
        from stream_filter.offline.bvh import motion_text

        if raw is not None and len(raw):
            text, motion = motion_text(self.clip, self.block(raw))
            self.files["raw"].f.write(text)
            self.files["raw"].n += len(raw)
            self.files["times"].f.write("".join(f"{t!r}\n" for t in times.tolist()))
            self.ref.extend(motion)
        if styled is not None and len(styled):
            k = min(len(styled), len(self.ref))
            styled = styled[:k]
            ref = np.stack(self.ref[:k]) if k else None
            del self.ref[:k]
            if k:
                text, _ = motion_text(self.clip, self.block(styled), ref, self.precision)
                self.files["styled"].f.write(text)
                self.files["styled"].n += k
        self.info["frames"] = {"raw": self.files["raw"].n, "styled": self.files["styled"].n}

    def flush(self) -> None:
        for f in self.files.values():
            f.flush()
        if self.dirty:
            self.write_info()

    def close(self, complete: bool | None, reason: str, dropped: int) -> None:
        self.info["frames"] = {"raw": self.files["raw"].n, "styled": self.files["styled"].n}
        self.info["complete"] = complete
        self.info["reason"] = reason
        self.info["dropped"] = dropped
        for f in self.files.values():
            f.close()
        self.write_info()


def _report(status: Any, *msg: Any) -> None:
    with contextlib.suppress(Exception):
        status.put_nowait(msg)


def writer_main(q: Any, status: Any, parent: int, folder: str, flush_s: float, precision: int) -> None:
    """The writer process: batches in, files out (see the module docstring). Never raises."""
    import signal
    import time

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service stops it (Ctrl-C reaches the whole group)
    takes: dict[int, _WTake] = {}
    dead: set[int] = set()
    for path, n in repair_takes(Path(folder)):
        _report(status, "repaired", str(path), n)
    next_flush = time.monotonic() + flush_s

    def fail(tid: int, e: OSError, what: str) -> None:
        t = takes.pop(tid, None)
        dead.add(tid)
        _report(status, "error", tid, describe_error(e, what), error_kind(e))
        if t is not None:
            for f in t.files.values():
                with contextlib.suppress(Exception):
                    f.f.close()

    def handle(op: tuple[Any, ...]) -> bool:
        kind = op[0]
        if kind == "quit":
            return False
        if kind == "batch":
            for sub in op[1]:
                handle(sub)
            return True
        if kind == "save":
            path = Path(op[1])
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.name + ".tmp")
                tmp.write_text(op[2])
                os.replace(tmp, path)
                _report(status, "saved", str(path))
            except OSError as e:
                _report(status, "save_error", str(path), describe_error(e, str(path)), error_kind(e))
            return True
        tid = op[1]
        if tid in dead:
            return True
        try:
            if kind == "open":
                _, _, fold, files, sk, aux, fps, show, info = op
                takes[tid] = _WTake(tid, Path(fold), files, sk, aux, fps, show, dict(info), precision)
            elif kind == "rows" and tid in takes:
                takes[tid].rows(op[2], op[3], op[4])
            elif kind == "events" and tid in takes:
                takes[tid].info["changes"].extend(op[2])
                takes[tid].dirty = True
            elif kind == "close" and tid in takes:
                takes.pop(tid).close(op[2], op[3], op[4])
                _report(status, "closed", tid)
        except OSError as e:
            fail(tid, e, str(op[2]) if kind == "open" else str(takes[tid].folder) if tid in takes else "the take")
        return True

    running = True
    while running:
        try:
            op = q.get(timeout=min(flush_s, 0.25))
        except queue.Empty:
            op = None
        except (EOFError, OSError):
            break
        if op is not None:
            running = handle(op)
        if os.getppid() != parent:  # the service is gone (killed): write what is queued, close, leave
            while True:
                try:
                    op = q.get(timeout=0.2)
                except Exception:
                    break
                if not handle(op):
                    break
            break
        if time.monotonic() >= next_flush or not running:
            next_flush = time.monotonic() + flush_s
            for tid, t in list(takes.items()):
                try:
                    t.flush()
                except OSError as e:
                    fail(tid, e, str(t.folder))
    for tid, t in list(takes.items()):
        try:
            t.close(False, "the service stopped without closing the take", 0)
        except OSError as e:
            fail(tid, e, str(t.folder))

