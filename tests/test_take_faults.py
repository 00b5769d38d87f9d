"""Takes under faults (issue 16 items 4, 5, 7, 9; issue 21 items 6, 7, 8), on real files and a real service:

* two performer ids that sanitise alike (``a_b``, ``a b``), armed in the same millisecond, get two folders;
* the repair never touches a file outside the take's own folder (a sidecar naming ``../../x.bvh``, a link);
* a take whose folder is deleted mid-take ends incomplete in ``list``, with the reason, even when the error
  comes after the take ended; the sidecar keeps the reason a disk error gave, and the repair keeps it;
* a take killed in its first moments, or whose ``.times`` file is short, is repaired at the service's start
  (no ``record`` needed) into a consistent take or one marked unusable; ``apply --take`` refuses a take
  whose parts disagree, or a damaged sidecar, with one line and no traceback.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from test_record import _start_demo, control, read_motion, take_of

from stream_filter.app.service import SyntheticSource
from stream_filter.app.take_repair import repair_takes
from tests.netutil import EXE, eventually, running_service

pytestmark = pytest.mark.timeout(120)


async def _record(rec: Path, pids: tuple[str, ...] = ("synthetic",), frames: int = 90) -> dict[str, Any]:
    """Record ``pids`` (synthetic performers) together for ``frames`` raw frames; their list statuses."""
    async with running_service("cartoony", extra={"record": {"dir": str(rec), "flush_s": 0.1}}) as svc:
        srcs = [asyncio.create_task(SyntheticSource(pid, 60.0).run(svc.hub, svc.clock)) for pid in pids]
        try:
            await eventually(lambda: all(pid in svc.hub.performers and svc.hub.performers[pid].pipeline is not None
                                         for pid in pids), 10, "the performers")
            port = svc.endpoints["http"][1]
            [r] = await control(port, {"op": "record", "performer": "*", "on": True})
            assert r["ok"] and sorted(r["result"]["performers"]) == sorted(pids), r
            await eventually(lambda: all(t.n_raw >= frames for t in svc.recorder.active.values()), 20, "the takes")
            [r] = await control(port, {"op": "record", "performer": "*", "on": False})
            assert r["ok"], r
            await eventually(lambda: len(list(rec.glob("*/*.take.json"))) == len(pids) and all(
                json.loads(s.read_text())["complete"] is not None for s in rec.glob("*/*.take.json")), 15, "closed")
            [lst] = await control(port, {"op": "list"})
            return dict(lst["result"]["recording"]["last"])
        finally:
            for s in srcs:
                s.cancel()


@pytest.fixture(scope="module")
def a_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One complete take of the synthetic performer (its folder), recorded once for the module."""
    rec = tmp_path_factory.mktemp("recorded")
    asyncio.run(_record(rec))
    [folder] = [p for p in rec.iterdir() if p.is_dir()]
    return folder


def _copy(a_take: Path, tmp_path: Path) -> tuple[Path, Path, dict[str, Any]]:
    """A copy of the take under ``tmp_path/takes``: (its sidecar, raw BVH, sidecar contents)."""
    folder = tmp_path / "takes" / a_take.name
    shutil.copytree(a_take, folder)
    [side] = folder.glob("*.take.json")
    info = json.loads(side.read_text())
    return side, folder / info["raw"], info


def _apply(raw: Path, side: Path, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([EXE, "apply", str(raw), "-o", str(out), "--take", str(side)], capture_output=True,
                          text=True, timeout=120)


def _one_line_error(res: subprocess.CompletedProcess[str], *words: str) -> None:
    assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stream-filter: "), res.stderr
    assert "Traceback" not in res.stderr and "Warning" not in res.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


# -- 16.4 ------------------------------------------------------------------------------------------------------
def test_ids_that_sanitise_alike_armed_in_the_same_millisecond_get_their_own_folders(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import stream_filter.app.recorder as recorder

    monkeypatch.setattr(recorder, "utc_stamp", lambda: "20261216T101500.000Z")  # the same millisecond, surely
    rec = tmp_path / "takes"
    last = asyncio.run(_record(rec, ("a_b", "a b")))
    sides = sorted(rec.glob("*/*.take.json"))
    assert len(sides) == 2 and sides[0].parent != sides[1].parent, sides
    infos = {json.loads(s.read_text())["performer"]: (s, json.loads(s.read_text())) for s in sides}
    assert set(infos) == {"a_b", "a b"}
    for pid, (side, info) in infos.items():
        assert info["complete"] is True and last[pid]["complete"] is True, (pid, info, last[pid])
        assert last[pid]["folder"] == str(side.parent)  # list names the folder the take really got
        n, _, _, _ = read_motion(side.parent / info["raw"])
        assert n == info["frames"]["raw"] == len((side.parent / info["times"]).read_text().split())


# -- 16.5 ------------------------------------------------------------------------------------------------------
def test_the_repair_touches_nothing_outside_the_take_folder(a_take: Path, tmp_path: Path) -> None:
    side, raw, info = _copy(a_take, tmp_path)
    outside = tmp_path / "x.bvh"
    shutil.copy(raw, outside)
    with open(outside, "ab") as f:
        f.write(b"0 0 0 partial")  # a partial last line, which the repair would cut
    before = outside.read_bytes()
    info["complete"] = None
    info["raw"] = "../../x.bvh"
    side.write_text(json.dumps(info))
    # and a link in the folder where a part should be
    (side.parent / info["styled"]).unlink()
    (side.parent / info["styled"]).symlink_to(outside)
    repair_takes(tmp_path / "takes")
    assert outside.read_bytes() == before


def test_the_repair_does_not_cut_a_hard_link_to_a_file_outside(a_take: Path, tmp_path: Path) -> None:
    """A hard link is a regular file in the folder and no link to ``O_NOFOLLOW``, yet it is also the file
    outside: before the fix the repair cut that file's partial last line."""
    side, _raw, info = _copy(a_take, tmp_path)
    outside = tmp_path / "elsewhere.bvh"
    shutil.copy(side.parent / info["styled"], outside)
    with open(outside, "ab") as f:
        f.write(b"0 0 0 partial")
    before = outside.read_bytes()
    (side.parent / info["styled"]).unlink()
    os.link(outside, side.parent / info["styled"])
    info["complete"] = None
    side.write_text(json.dumps(info))
    repair_takes(tmp_path / "takes")
    assert outside.read_bytes() == before


# -- 21.6 ------------------------------------------------------------------------------------------------------
def test_a_take_whose_folder_is_deleted_ends_incomplete_in_list(tmp_path: Path) -> None:
    rec = tmp_path / "takes"

    async def main() -> dict[str, Any]:
        async with running_service("cartoony", extra={"record": {"dir": str(rec), "flush_s": 0.1}}) as svc:
            src = asyncio.create_task(SyntheticSource(fps=60.0).run(svc.hub, svc.clock))
            port = svc.endpoints["http"][1]
            await eventually(lambda: "synthetic" in svc.hub.performers
                             and svc.hub.performers["synthetic"].pipeline is not None, 10, "the performer")
            [r] = await control(port, {"op": "record", "performer": "synthetic", "on": True})
            assert r["ok"], r
            await eventually(lambda: any(rec.glob("*/*.take.json")), 15, "the take's folder")
            await eventually(lambda: svc.recorder.active["synthetic"].n_raw >= 30, 15, "frames")
            for folder in rec.iterdir():
                shutil.rmtree(folder)
            [r] = await control(port, {"op": "record", "performer": "synthetic", "on": False})
            assert r["ok"], r
            await eventually(lambda: svc.recorder.finished.get("synthetic", {}).get("complete") is False, 15,
                             "the take marked incomplete")
            [lst] = await control(port, {"op": "list"})
            src.cancel()
            return dict(lst["result"]["recording"])

    recording = asyncio.run(main())
    last = recording["last"]["synthetic"]
    assert last["complete"] is False and ("deleted" in last["reason"] or "does not exist" in last["reason"]), last
    assert sum(recording["errors"].values()) >= 1


def test_an_error_the_writer_reports_after_the_take_ended_reaches_that_take_in_list(tmp_path: Path) -> None:
    """The writer's error for a take that has ended already (its files lost while it closed): before the
    fix the recorder looked the take up by a ``tid`` key its status did not have, and ``list`` (and so the
    page) kept saying complete. The error is put on the writer's status queue as the writer puts it."""
    rec = tmp_path / "takes"

    async def main() -> tuple[dict[str, Any], dict[str, Any]]:
        async with running_service("cartoony", extra={"record": {"dir": str(rec), "flush_s": 0.1}}) as svc:
            src = asyncio.create_task(SyntheticSource(fps=60.0).run(svc.hub, svc.clock))
            try:
                port = svc.endpoints["http"][1]
                await eventually(lambda: "synthetic" in svc.hub.performers
                                 and svc.hub.performers["synthetic"].pipeline is not None, 10, "the performer")
                [r] = await control(port, {"op": "record", "performer": "synthetic", "on": True})
                assert r["ok"], r
                take = svc.recorder.active["synthetic"]
                await eventually(lambda: take.n_raw >= 30, 15, "frames")
                [r] = await control(port, {"op": "record", "performer": "synthetic", "on": False})
                assert r["ok"], r
                await eventually(lambda: any(json.loads(s.read_text())["complete"] for s in rec.glob("*/*.take.json")),
                                 15, "the take closed")
                [before] = await control(port, {"op": "list"})
                svc.recorder._status.put(("error", take.tid, "no permission (EACCES) writing the take", "permission"))
                await eventually(lambda: svc.recorder.finished["synthetic"]["complete"] is False, 15, "the error")
                [after] = await control(port, {"op": "list"})
                return before["result"]["recording"], after["result"]["recording"]
            finally:
                src.cancel()

    before, after = asyncio.run(main())
    assert before["last"]["synthetic"]["complete"] is True, before
    last = after["last"]["synthetic"]
    assert last["complete"] is False and "EACCES" in last["reason"], last
    assert after["errors"].get("permission", 0) >= 1, after


# -- 21.7 ------------------------------------------------------------------------------------------------------
def test_the_repair_keeps_a_reason_already_in_the_sidecar(a_take: Path, tmp_path: Path) -> None:
    side, _raw, info = _copy(a_take, tmp_path)
    info["complete"] = None
    info["reason"] = "the disk is full (ENOSPC) writing the take"
    side.write_text(json.dumps(info))
    repair_takes(tmp_path / "takes")
    after = json.loads(side.read_text())
    assert after["complete"] is False and after["reason"].startswith("the disk is full (ENOSPC)"), after
    assert "stopped during the take" not in after["reason"]


# -- 21.8 ------------------------------------------------------------------------------------------------------
def test_a_take_with_empty_files_is_marked_unusable_and_refused(a_take: Path, tmp_path: Path) -> None:
    """What a take killed 0.3 s in used to leave: a sidecar and 0-byte files (the repair skipped them)."""
    side, raw, info = _copy(a_take, tmp_path)
    for key in ("raw", "styled", "times", "rows"):
        if info.get(key):
            (side.parent / info[key]).write_bytes(b"")
    info["complete"] = None
    side.write_text(json.dumps(info))
    repair_takes(tmp_path / "takes")
    after = json.loads(side.read_text())
    assert after["complete"] is False and after["usable"] is False and "unusable" in after["reason"], after
    shutil.copy(a_take / info["raw"], raw)  # even with a good raw file, the take is refused
    _one_line_error(_apply(raw, side, tmp_path / "out.bvh"), "unusable")


def test_a_short_times_file_is_refused_then_repaired_to_a_consistent_take(a_take: Path, tmp_path: Path) -> None:
    side, raw, info = _copy(a_take, tmp_path)
    times = side.parent / info["times"]
    lines = times.read_text().splitlines()
    times.write_text("\n".join(lines[:-9]) + "\n" + lines[-9][:5])  # 9 lines short, the last one cut
    _one_line_error(_apply(raw, side, tmp_path / "out.bvh"), "disagree")
    info["complete"] = None
    side.write_text(json.dumps(info))
    [done] = repair_takes(tmp_path / "takes")
    n = len(lines) - 9
    assert done.usable and done.raw == n
    got, _, _, _ = read_motion(raw)
    assert got == n == len(times.read_text().split())
    res = _apply(raw, side, tmp_path / "out.bvh")
    assert res.returncode == 0, res.stderr
    assert read_motion(tmp_path / "out.bvh")[0] == n


def test_takes_are_repaired_when_the_service_starts(a_take: Path, tmp_path: Path) -> None:
    side, raw, info = _copy(a_take, tmp_path)
    info["complete"] = None
    side.write_text(json.dumps(info))
    with open(raw, "ab") as f:
        f.write(b"1.5 2.5")  # a partial row

    async def main() -> None:
        async with running_service("cartoony", extra={"record": {"dir": str(tmp_path / "takes")}}):
            await eventually(lambda: json.loads(side.read_text())["complete"] is False, 15, "the repair")

    asyncio.run(main())
    n, _, _, _ = read_motion(raw)  # strict: Frames says what the file holds
    assert n == info["frames"]["raw"]


def test_a_take_killed_in_its_first_moments_is_repaired_at_start(tmp_path: Path) -> None:
    """SIGKILL the service and its writer as soon as the take's folder exists: the next start repairs it
    into a consistent take or one marked unusable, and apply --take replays it or refuses it in one line."""
    rec = tmp_path / "takes"
    proc, port = _start_demo("--set", f"record.dir={json.dumps(str(rec))}")
    try:
        async def start() -> None:
            async def streaming() -> bool:
                [r] = await control(port, {"op": "list"})
                return any(p["id"] == "synthetic" and p["state"] == "streaming" for p in r["result"]["performers"])

            for _ in range(200):
                if await streaming():
                    break
                await asyncio.sleep(0.05)
            [r] = await control(port, {"op": "record", "performer": "*", "on": True})
            assert r["ok"], r

        asyncio.run(start())
        deadline = time.monotonic() + 30
        while not list(rec.glob("*/*.take.json")) and time.monotonic() < deadline:
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    side, info = take_of(rec, "synthetic")
    assert info["complete"] is None

    async def restart() -> None:
        async with running_service("cartoony", extra={"record": {"dir": str(rec)}}):
            await eventually(lambda: json.loads(side.read_text())["complete"] is False, 15, "the repair")

    asyncio.run(restart())
    after = json.loads(side.read_text())
    res = _apply(side.parent / info["raw"], side, tmp_path / "out.bvh")
    if after["usable"]:
        assert res.returncode == 0, res.stderr
        n = after["frames"]["raw"]
        assert read_motion(side.parent / info["raw"])[0] == n == len((side.parent / info["times"]).read_text().split())
    else:
        assert "unusable" in after["reason"]
        _one_line_error(res)


# -- 16.7 and 16.9: apply --take with a damaged sidecar or raw file: one line -----------------------------------
def _damaged(info: dict[str, Any], how: str, raw: Path) -> str:
    if how == "nan":
        return json.dumps({**info, "neutral": [float("nan")] * len(info["neutral"])}, allow_nan=True)
    if how == "infinity":
        return json.dumps({**info, "neutral": [float("inf"), *info["neutral"][1:]]}, allow_nan=True)
    if how == "1e308":
        return json.dumps({**info, "neutral": [1e+308, *info["neutral"][1:]]})
    if how == "not unit":
        return json.dumps({**info, "neutral": info["neutral"][:3] + [0.0] * (len(info["neutral"]) - 3)})
    if how == "nested":
        return "[" * 100_000 + "]" * 100_000
    if how == "joints":
        return json.dumps({**info, "joints": ["Nobody", *info["joints"][1:]]})
    if how == "show":
        return json.dumps({**info, "show": "/dev/zero"})
    if how == "convention":
        return json.dumps({**info, "convention": "weird"})
    if how == "huge raw":
        text = raw.read_text().split("\n")
        at = next(i for i, ln in enumerate(text) if ln.startswith("Frame Time")) + 1
        for i in range(at, at + 20):
            text[i] = "-1e308 " + text[i].split(" ", 1)[1]
        raw.write_text("\n".join(text))
        return json.dumps(info)
    raise AssertionError(how)


@pytest.mark.parametrize(("how", "word"), [
    ("nan", "NaN"), ("infinity", "Infinity"), ("1e308", "neutral"), ("not unit", "unit quaternion"),
    ("nested", "nested"), ("joints", "Nobody"), ("show", "show"), ("convention", "convention"),
    ("huge raw", "beyond"),
])
def test_apply_take_refuses_a_damaged_take_in_one_line(a_take: Path, tmp_path: Path, how: str, word: str) -> None:
    side, raw, info = _copy(a_take, tmp_path)
    side.write_text(_damaged(info, how, raw))
    out = tmp_path / "out.bvh"
    _one_line_error(_apply(raw, side, out), word)
    assert not out.exists()


def test_the_undamaged_take_replays(a_take: Path, tmp_path: Path) -> None:
    """The control for the test above: the same take, undamaged, replays to its styled file byte for byte."""
    side, raw, info = _copy(a_take, tmp_path)
    out = tmp_path / "out.bvh"
    res = _apply(raw, side, out)
    assert res.returncode == 0, res.stderr
    assert out.read_bytes() == (side.parent / info["styled"]).read_bytes()
