"""Repair of takes left open: the service and its writer both died during a take (see
:mod:`stream_filter.app.take_writer`)."""

from __future__ import annotations

from pathlib import Path

from stream_filter.take import TakeInfo

__all__ = ["repair_takes"]


def repair_takes(folder: Path) -> list[tuple[Path, int]]:
    """Takes left open (sidecar ``complete`` still null: the service and its writer died during the take):
    cut a partial last line, set ``Frames:`` to the rows there are, mark the take incomplete."""
    from stream_filter.offline.bvh import frames_field

    out: list[tuple[Path, int]] = []
    try:
        sidecars = sorted(folder.glob("*/*.take.json"))
    except OSError:
        return out
    for side in sidecars:
        try:
            info = TakeInfo.from_json(side.read_text())
            if info.complete is not None:
                continue
            counts = {}
            for key in ("raw", "styled"):
                path = side.parent / getattr(info, key)
                data = path.read_bytes()
                head = data.find(b"Frame Time:")
                body_at = data.find(b"\n", head) + 1
                at = data.find(b"Frames:")
                if head < 0 or body_at <= 0 or at < 0:
                    continue
                end = data.rfind(b"\n") + 1
                body = data[body_at:end]
                n = body.count(b"\n")
                with open(path, "r+b") as f:
                    f.truncate(end)
                    f.seek(at + len(b"Frames: "))
                    f.write(frames_field(n).encode())
                counts[key] = n
                out.append((path, n))
            info.frames = {"raw": counts.get("raw", 0), "styled": counts.get("styled", 0)}
            info.complete = False
            info.reason = "the service stopped during the take (repaired when the recorder next started)"
            side.write_text(info.to_json())
        except (OSError, ValueError, TypeError):
            continue
    return out
