"""The take recorder and show files, end to end on real sockets (issue 13).

* a take of the synthetic performer through cartoony, with a live change in the middle, replays bit for bit
  (at the styled file's precision) with ``stream-filter apply RAW --take SIDECAR``;
* the files parse with a minimal BVH reader written here (not ours) while the take is running and after;
* show files: save after changing three parameters on two performers, restart with ``--config``, the
  same parameters come back; ``check-config`` validates a show file; a name that leaves the folder is refused;
* OSC ``/stream_filter/*/record 1|0`` records too.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pytest
import websockets

from stream_filter.app.service import SyntheticSource
from tests.netutil import EXE, eventually, running_service

pytestmark = pytest.mark.timeout(120)


# -- an independent BVH reader: only what a take needs (Frames and the motion rows) ----------------------------
def read_motion(path: Path, strict: bool = True) -> tuple[int, float, list[list[str]], int]:
    """(declared frames, frame time, the first ``declared`` motion rows as strings, channels). Counts
    CHANNELS in the hierarchy itself; ``strict``: the rows after the header must be exactly ``declared``."""
    lines = path.read_text().splitlines()
    channels = sum(int(ln.split()[1]) for ln in lines if ln.strip().startswith("CHANNELS"))
    i = next(k for k, ln in enumerate(lines) if ln.strip() == "MOTION")
    declared = int(lines[i + 1].split(":")[1])
    frame_time = float(lines[i + 2].split(":")[1])
    rows = [ln.split() for ln in lines[i + 3 :] if ln.strip()]
    if strict:
        assert len(rows) == declared, f"{path.name}: Frames says {declared}, the file holds {len(rows)} rows"
    assert len(rows) >= declared, f"{path.name}: Frames says {declared} but only {len(rows)} rows are there"
    rows = rows[:declared]
    assert all(len(r) == channels for r in rows), f"{path.name}: a motion row without {channels} values"
    for r in rows:
        [float(x) for x in r]
    return declared, frame_time, rows, channels


async def control(port: int, *cmds: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/control") as ws:
        for c in cmds:
            await ws.send(orjson.dumps(c).decode())
            out.append(orjson.loads(await ws.recv()))
    return out


def take_of(record_dir: Path, performer: str) -> tuple[Path, dict[str, Any]]:
    sides = sorted(record_dir.glob(f"*/{performer}_*.take.json"))
    assert sides, f"no take of {performer} under {record_dir}"
    return sides[-1], json.loads(sides[-1].read_text())


async def wait_closed(side_glob: Path, performer: str) -> tuple[Path, dict[str, Any]]:
    got: dict[str, Any] = {}

    def closed() -> bool:
        try:
            side, info = take_of(side_glob, performer)
        except (AssertionError, ValueError):
            return False
        got.update(side=side, info=info)
        return info.get("complete") is not None

    await eventually(closed, 15, "the take's sidecar marked closed")
    return got["side"], got["info"]


def test_take_replays_exactly(tmp_path: Path) -> None:
    """10 s through cartoony, exaggerate.amount changed at about 5 s: apply --take == the styled take."""
    rec = tmp_path / "takes"

    async def main() -> dict[str, Any]:
        async with running_service("cartoony", extra={"record": {"dir": str(rec), "flush_s": 0.2}}) as svc:
            svc_task = asyncio.create_task(SyntheticSource(fps=60.0).run(svc.hub, svc.clock))
            port = svc.endpoints["http"][1]
            await eventually(lambda: "synthetic" in svc.hub.performers
                             and svc.hub.performers["synthetic"].pipeline is not None, 10, "the synthetic performer")
            [r] = await control(port, {"op": "record", "performer": "synthetic", "on": True})
            assert r["ok"], r
            await asyncio.sleep(5.0)
            [r] = await control(port, {"op": "set", "performer": "*", "params": {"exaggerate": {"amount": 2.2}}})
            assert r["ok"], r
            await asyncio.sleep(5.0)
            [lst, stop] = await control(port, {"op": "list"}, {"op": "record", "performer": "synthetic", "on": False})
            assert lst["result"]["recording"]["takes"]["synthetic"]["state"] == "recording"
            assert stop["ok"], stop
            side, info = await wait_closed(rec, "synthetic")
            [lst] = await control(port, {"op": "list"})
            svc_task.cancel()
            return {"side": side, "info": info, "last": lst["result"]["recording"]["last"]["synthetic"]}

    got = asyncio.run(main())
    side, info = got["side"], got["info"]
    assert info["complete"] is True, info
    assert got["last"]["complete"] is True
    assert [c for c in info["changes"] if c["frame"] > 0], "the live change is not in the take"
    change = [c for c in info["changes"] if c["frame"] > 0][0]
    assert change["params"] == {"exaggerate": {"amount": 2.2}}
    assert 200 < change["frame"] < 400, change  # about 5 s in at 60 fps
    raw = side.parent / info["raw"]
    styled = side.parent / info["styled"]
    n_raw, ft, raw_rows, _ = read_motion(raw)
    n_styled, ft2, styled_rows, _ = read_motion(styled)
    assert n_raw == n_styled == info["frames"]["raw"] >= 550
    assert ft == ft2 and abs(1.0 / ft - 60.0) < 1e-9
    out = tmp_path / "replayed.bvh"
    res = subprocess.run([EXE, "apply", str(raw), "-o", str(out), "--take", str(side)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    n_out, _, out_rows, _ = read_motion(out)
    assert n_out == n_styled
    diff = [i for i, (a, b) in enumerate(zip(out_rows, styled_rows, strict=True)) if a != b]
    assert not diff, f"{len(diff)} of {n_out} frames differ, first {diff[0]}: {out_rows[diff[0]][:6]} vs " \
                     f"{styled_rows[diff[0]][:6]}"
    # and it is not trivially so: the change is visible, and without the change the replay differs
    nochange = dict(info, changes=[c for c in info["changes"] if c["frame"] == 0])
    side2 = side.with_name("nochange.take.json")
    side2.write_text(json.dumps(nochange))
    out2 = tmp_path / "nochange.bvh"
    res = subprocess.run([EXE, "apply", str(raw), "-o", str(out2), "--take", str(side2)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    _, _, rows2, _ = read_motion(out2)
    differ = [i for i, (a, b) in enumerate(zip(rows2, styled_rows, strict=True)) if a != b]
    assert differ and min(differ) >= change["frame"] - 60, "the change made no difference, or a too early one"
    raw_vals = np.array(raw_rows, dtype=float)
    styled_vals = np.array(styled_rows, dtype=float)
    assert np.abs(raw_vals - styled_vals).max() > 1.0  # stylised, not a copy of the input
