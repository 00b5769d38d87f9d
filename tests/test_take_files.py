"""Take sidecars and show files, the pure part (issue 16, items 6, 7 and 9):

* a show saved with any performer id, an emoji included, is a TOML file the loader reads back with the same
  id and settings (a hypothesis round trip through :func:`show_toml` and :func:`load_config`), and
  ``check-config`` accepts it;
* a sidecar holding NaN, Infinity or 1e308, a file name outside its folder, an unknown convention, or JSON
  nested 100,000 deep is a ValueError naming the problem, never another exception;
* the BVH writer refuses a non-finite value, the reader a value beyond 1e9 (with no numpy warning).
"""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import tomllib
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from stream_filter.config import load_config
from stream_filter.errors import BVHError
from stream_filter.hub import Hub
from stream_filter.live import LiveParams
from stream_filter.offline.bvh import parse_bvh, write_bvh
from stream_filter.pose import performer_id_ok
from stream_filter.take import TakeInfo, show_toml
from tests.netutil import EXE

SIDECAR: dict[str, Any] = {
    "performer": "alice", "started_utc": "20261216T101500.000Z", "fps": 60.0, "unit_m": 1.0,
    "show": "alice.show.toml", "raw": "alice_raw.bvh", "styled": "alice_styled.bvh", "times": "alice.times",
    "rows": "alice.rows", "row_width": 7, "convention": "unity", "joints": ["Hips"],
    "neutral": [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], "changes": [], "frames": {"raw": 3, "styled": 3},
    "complete": True}


def _show_for(pid: str, amount: float, waiting: bool = False) -> str:
    """The show file of a service configured with ``pid``'s own amount (``waiting``: settings sent for it
    before it connected, which the hub keeps as pending)."""
    cfg = load_config(preset="cartoony", extra={"performers": {pid: {"exaggerate": {"amount": amount}}}})
    hub = Hub(cfg, lambda: 0.0)
    if waiting:
        hub.pending[pid] = LiveParams(cfg.chain_for(pid))
    return show_toml(hub, "20261216T101500.000Z")


@given(st.text(min_size=1, max_size=40).filter(performer_id_ok))
def test_a_show_saved_with_any_performer_id_loads_back(pid: str) -> None:
    """What ``save`` writes, the loader reads: the id comes back, with its settings. Before the fix an id
    outside the Basic Multilingual Plane was written as a surrogate pair, which TOML refuses (and a
    configured performer not connected yet was left out)."""
    text = _show_for(pid, 2.25)
    doc = tomllib.loads(text)  # the TOML parser of the standard library agrees it is TOML
    assert pid in doc["performers"]
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "show.toml"
        path.write_text(text, encoding="utf-8")
        cfg = load_config(path)
    assert cfg.chain_for(pid).filters["exaggerate"]["amount"] == 2.25


def test_check_config_accepts_a_show_with_an_emoji_performer(tmp_path: Path) -> None:
    path = tmp_path / "show.toml"
    path.write_text(_show_for("\U0001f3ad stage", 1.75, waiting=True), encoding="utf-8")
    assert "\\ud83c" not in path.read_text()
    res = subprocess.run([EXE, "check-config", str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "OK" in res.stdout, res.stdout + res.stderr


def _sidecar(**over: Any) -> str:
    return json.dumps({**SIDECAR, **over}, allow_nan=True)


@pytest.mark.parametrize(("text", "named"), [
    (_sidecar(neutral=[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, math.nan]), "NaN"),
    (_sidecar(neutral=[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, math.inf]), "Infinity"),
    (_sidecar(neutral=[0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1e308]), "neutral"),
    (_sidecar(unit_m=1e308), "unit_m"),
    (_sidecar(raw="../../../x.bvh"), "raw"),
    (_sidecar(show="/dev/zero"), "show"),
    (_sidecar(rows="sub/alice.rows"), "rows"),
    (_sidecar(convention="weird"), "convention"),
    (_sidecar(joints=["Hips", "Hips"]), "joints"),
    (_sidecar(changes=[{"frame": -1, "bypass": True}]), "changes"),
    ("[" * 100_000 + "]" * 100_000, "nested"),
    ('{"a": ' * 100_000 + "1" + "}" * 100_000, "nested"),
])
def test_a_damaged_sidecar_is_one_value_error_naming_it(text: str, named: str) -> None:
    with pytest.raises(ValueError, match=named):
        TakeInfo.from_json(text)


def test_a_good_sidecar_still_loads() -> None:
    info = TakeInfo.from_json(_sidecar())
    assert info.rows == "alice.rows" and info.row_width == 7 and info.usable is True


_BVH = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tEnd Site
\t{
\t\tOFFSET 0 1 0
\t}
}
MOTION
Frames: 2
Frame Time: 0.0166666667
"""


def test_the_bvh_reader_refuses_huge_values_without_numpy_warnings() -> None:
    text = _BVH + "0 0 0 0 0 0\n-1e308 0 0 0 0 0\n"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning would be an exception here
        with pytest.raises(BVHError, match="beyond"):
            parse_bvh(text)
    assert parse_bvh(_BVH + "0 0 0 0 0 0\n1e8 0 0 3600000 0 0\n").n_frames == 2  # large but sane values are fine


def test_the_bvh_writer_never_writes_a_non_finite_number() -> None:
    clip = parse_bvh(_BVH + "0 0 0 0 0 0\n1 2 3 4 5 6\n")
    for bad in (math.nan, math.inf, -math.inf):
        motion = clip.motion.copy()
        motion[1, 2] = bad
        from dataclasses import replace

        out = io.StringIO()
        with pytest.raises(ValueError, match="non-finite"):
            write_bvh(out, replace(clip, motion=motion))  # type: ignore[arg-type]
        assert out.getvalue() == ""
    assert np.isfinite(clip.motion).all()


# -- 16.6: what no show file can hold is refused where it comes in ------------------------------------------------
def test_a_joint_pattern_with_a_lone_surrogate_is_refused_and_the_show_still_saves() -> None:
    """JSON lets a peer send ``"\\ud800"``, a lone surrogate, which no UTF-8 file holds. Before the fix a
    ``set`` took it as a joints pattern, and the next ``save`` raised out of the control surface."""
    from test_control import _hub

    from stream_filter.control import Controller

    hub, _ = _hub()
    ctl = Controller(hub)
    r = ctl.handle("test", "t", {"op": "set", "params": {"exaggerate": {"joints": {"\ud800": 0.5}}}})
    assert not r["ok"] and "exaggerate.joints" in r["error"] and "surrogate" in r["error"], r
    r = ctl.handle("test", "t", {"op": "set", "params": {"exaggerate": {"joints": {"\U0001f3ad*": 0.5}}}})
    assert r["ok"], r  # an emoji is a character like any other
    doc = tomllib.loads(show_toml(hub, "20261216T101500.000Z"))
    assert doc["exaggerate"]["joints"] == {"\U0001f3ad*": 0.5}


# -- 16.9: a file read whole is a regular file of a bounded size, wherever it is named ----------------------------
def _special(tmp_path: Path, kind: str) -> Path:
    if kind == "device":
        return Path("/dev/zero")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    return fifo


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    """The command under a 1 GiB address-space limit: reading /dev/zero whole ends in a MemoryError fast."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))

    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=60, preexec_fn=limit)


def _refused_in_one_line(res: subprocess.CompletedProcess[str]) -> None:
    lines = res.stderr.strip().splitlines()
    assert res.returncode in (1, 2) and len(lines) == 1, (res.returncode, res.stderr[-2000:])
    assert lines[0].startswith("stream-filter: ") and "not a regular file" in lines[0], lines


@pytest.mark.parametrize("kind", ["device", "fifo"])
def test_check_config_and_apply_read_only_regular_files(tmp_path: Path, kind: str) -> None:
    """Before the fix ``check-config /dev/zero`` and ``apply /dev/zero`` read until memory ran out (a
    MemoryError traceback), and a FIFO hung them for good (the timeout here)."""
    bad = str(_special(tmp_path, kind))
    good = tmp_path / "good.bvh"
    good.write_text(_BVH + "0 0 0 0 0 0\n1 2 3 4 5 6\n")
    out = str(tmp_path / "out.bvh")
    _refused_in_one_line(_cli("check-config", bad))
    _refused_in_one_line(_cli("apply", bad, "-o", out))
    _refused_in_one_line(_cli("apply", str(good), "-o", out, "--config", bad))
    assert not Path(out).exists()


def test_a_take_show_file_linked_to_a_device_is_refused(tmp_path: Path) -> None:
    """The sidecar names a plain file in its folder, but that file is a link to /dev/zero."""
    folder = tmp_path / "take"
    folder.mkdir()
    (folder / "alice.show.toml").symlink_to("/dev/zero")
    (folder / "alice_raw.bvh").write_text(_BVH + "0 0 0 0 0 0\n1 2 3 4 5 6\n")
    side = folder / "alice.take.json"
    side.write_text(json.dumps({**SIDECAR, "rows": None, "joints": None, "neutral": None, "frames": {"raw": 2}}))
    res = _cli("apply", str(folder / "alice_raw.bvh"), "-o", str(tmp_path / "out.bvh"), "--take", str(side))
    _refused_in_one_line(res)
    assert "show" in res.stderr


_SAVE_IN_ASCII_LOCALE = r"""
import os, queue, sys
from stream_filter.app.take_writer import writer_main
q, status = queue.Queue(), queue.Queue()
q.put(("save", sys.argv[1], open(sys.argv[2], encoding="utf-8").read()))
q.put(("quit",))
writer_main(q, status, os.getppid(), sys.argv[1], 0.05, 6)
print(status.get_nowait()[0])
"""


def test_the_writer_saves_a_show_as_utf8_whatever_the_locale(tmp_path: Path) -> None:
    """The loader reads a show as UTF-8 (TOML is UTF-8), so the writer must write it so: before the fix it
    wrote in the locale's encoding, and under an ASCII locale a show with an emoji killed the writer."""
    import sys

    path = tmp_path / "show.toml"
    text = _show_for("\U0001f3ad stage", 1.75)
    given = tmp_path / "given.txt"
    given.write_text(text, encoding="utf-8")
    env = {**os.environ, "LC_ALL": "C", "LANG": "C", "PYTHONCOERCECLOCALE": "0", "PYTHONUTF8": "0"}
    res = subprocess.run([sys.executable, "-c", _SAVE_IN_ASCII_LOCALE, str(path), str(given)],
                         capture_output=True, text=True, timeout=60, env=env)
    assert res.returncode == 0 and res.stdout.strip() == "saved", res.stderr[-2000:]
    assert path.read_text(encoding="utf-8") == text
    assert load_config(path).chain_for("\U0001f3ad stage").filters["exaggerate"]["amount"] == 1.75
