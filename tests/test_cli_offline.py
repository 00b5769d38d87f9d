"""The offline command line: `apply` on every clip with every preset, `--report`, `demo`, errors."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import CLIP_FILES, MOCAP, PRESETS, clip

from stream_filter import quat as Q
from stream_filter.bvh import read_bvh
from stream_filter.cli import main

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("preset", PRESETS)
def test_apply_works_on_every_clip_with_every_preset(preset: str, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    for src in CLIP_FILES:
        dst = tmp_path / f"{src.stem}-{preset}.bvh"
        assert main(["apply", str(src), "-o", str(dst), "--preset", preset, "--no-progress"]) == 0
        out = read_bvh(dst)
        original = clip(src.name)
        assert out.n_frames == original.n_frames
        assert out.channels == original.channels
        assert np.array_equal(out.skeleton.offsets, original.skeleton.offsets)
        if preset == "neutral":
            # values equal within print precision (6 decimals; the files have 4)
            assert np.array_equal(out.motion, original.motion)
        else:
            assert not np.array_equal(out.motion, original.motion)
    assert "real time" in capsys.readouterr().out


def test_apply_report_prints_the_quality_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = MOCAP / "cmu_07_01_walk.bvh"
    assert main(["apply", str(src), "-o", str(tmp_path / "o.bvh"), "--preset", "cartoony", "--report"]) == 0
    out = capsys.readouterr().out
    assert "look-ahead 300.0 ms" in out
    for measure in ("bone-length error", "foot skate", "jitter"):
        assert measure in out
    m = re.search(r"bone-length error.*?(\S+)\s+(\S+)\s*$", out, re.M)
    assert m and float(m.group(2)) < 1e-12


def test_apply_set_and_config_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = str(MOCAP / "cmu_09_01_run.bvh")
    assert main(["apply", src, "-o", str(tmp_path / "o.bvh"), "--set", "cartoon.strength=lots"]) == 2
    assert "cartoon.strength = 'lots' is not valid" in capsys.readouterr().err
    assert main(["apply", src, "-o", str(tmp_path / "o.bvh"), "--preset", "wobbly"]) == 2
    assert "one of" in capsys.readouterr().err
    assert main(["apply", str(tmp_path / "missing.bvh"), "-o", str(tmp_path / "o.bvh")]) == 1


def test_apply_offline_scale_changes_the_duration(tmp_path: Path) -> None:
    src = MOCAP / "cmu_09_01_run.bvh"
    dst = tmp_path / "slow.bvh"
    assert main(["apply", str(src), "-o", str(dst), "--preset", "neutral", "--set", "timing.scale=2"]) == 0
    out = read_bvh(dst)
    assert out.n_frames == 2 * (clip(src.name).n_frames - 1) + 1
    assert out.frame_time == clip(src.name).frame_time


def test_first_frame_tpose_is_passed_through(tmp_path: Path) -> None:
    src = MOCAP / "cmu_07_01_walk.bvh"
    dst = tmp_path / "o.bvh"
    assert main(["apply", str(src), "-o", str(dst), "--preset", "cartoony"]) == 0
    assert np.array_equal(read_bvh(dst).motion[0], clip(src.name).motion[0])


def test_console_script_and_demo_run_as_subprocesses(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "stream-filter"
    src = MOCAP / "cmu_09_01_run.bvh"
    r = subprocess.run([str(exe), "apply", str(src), "-o", str(tmp_path / "o.bvh"), "--preset", "subtle"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "o.bvh").stat().st_size > 0
    r = subprocess.run([str(exe), "demo", "--offline", "--seconds", "3"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "foot skate" in r.stdout


def test_quality_table_in_the_docs_matches_the_code() -> None:
    """docs/QUALITY.md holds the preset-by-clip table; recompute it and compare (`make docs` rewrites it)."""
    from stream_filter.docgen import block
    from stream_filter.quality import markdown_table, quality_rows

    rows = quality_rows(CLIP_FILES)
    for r in rows:
        assert r.bone_error < 1e-12, (r.clip, r.preset)  # only rotations change: lengths are exact
        if r.preset == "neutral":
            assert r.skate_out == r.skate_in and r.jitter_ratio == 1.0

    def without_tiny(text: str) -> str:  # bone errors of ~1e-15 vary in the last digit across numpy builds
        return re.sub(r"\d\.\de-1\d", "~0", text)

    assert without_tiny(block(ROOT / "docs" / "QUALITY.md", "quality-table").strip()) == without_tiny(
        markdown_table(rows)), "docs/QUALITY.md is out of date: run `make docs`"


def test_parameter_reference_in_the_docs_matches_the_code() -> None:
    from stream_filter.docgen import block
    from stream_filter.reference import parameter_tables

    assert block(ROOT / "docs" / "FILTERS.md", "parameters").strip() == parameter_tables().strip(), (
        "docs/FILTERS.md is out of date: run `make docs`")


def test_a_closed_pipe_is_not_an_error() -> None:
    """`stream-filter check-config … | head -1`: the reader leaving early is no traceback. The read end is
    closed before the program (which takes a few hundred ms to start) writes anything."""
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).parent / "stream-filter")
    proc = subprocess.Popen([exe, "check-config", "--preset", "cartoony"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 0 and "Traceback" not in err, err


def test_apply_neutral_takes_that_frame_as_the_neutral_pose(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """``--neutral FRAME`` is ``recalibrate`` before the take: the same as calibrating a pipeline with that
    frame; ``auto`` picks the frame closest to the take's mean pose (never the glued-on T-pose)."""
    from stream_filter.bvh import read_bvh
    from stream_filter.config import load_config
    from stream_filter.offline import apply_frames, neutral_frame

    src = MOCAP / "cmu_07_01_walk.bvh"
    c = read_bvh(src)
    assert main(["apply", str(src), "-o", str(tmp_path / "a.bvh"), "--preset", "cartoony", "--neutral", "auto"]) == 0
    auto = neutral_frame(c.frames)
    assert f"neutral pose: frame {auto}" in capsys.readouterr().out
    rot = c.frames.rot[1:]
    cost = np.array([sum(Q.angle_between(rot[i], rot[j]).sum() for j in range(0, len(rot), 25))
                     for i in range(len(rot))])  # a coarse independent check: central, not an end
    assert 0 < auto < len(c.frames) - 1 and cost[auto - 1] <= np.percentile(cost, 25)
    assert main(["apply", str(src), "-o", str(tmp_path / "b.bvh"), "--preset", "cartoony", "--neutral", "40"]) == 0
    chain = load_config(preset="cartoony").chain
    want = apply_frames(c.frames, chain, c.fps, pass_first=True, neutral=40).frames
    got = read_bvh(tmp_path / "b.bvh").frames
    assert Q.angle_between(got.rot, want.rot).max() < 1e-4  # the file's 6 decimals of each Euler angle
    plain = apply_frames(c.frames, chain, c.fps, pass_first=True).frames
    assert not np.allclose(plain.data, want.data)  # the neutral pose made a difference
    capsys.readouterr()
    assert main(["apply", str(src), "-o", str(tmp_path / "c.bvh"), "--neutral", "sideways"]) == 2
    assert main(["apply", str(src), "-o", str(tmp_path / "c.bvh"), "--neutral", "99999"]) == 2
