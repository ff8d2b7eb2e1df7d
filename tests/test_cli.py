"""The command line: the simulation demo end to end."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mushroom_harvest.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_sim_writes_a_video_and_the_bend_uproots(tmp_path: Path) -> None:
    bed = tmp_path / "bed.yaml"
    assert _run("scene", "generate", "--n", "5", "--seed", "2", "--out", str(bed)).returncode == 0
    video, plot = tmp_path / "sim.gif", tmp_path / "sim.png"
    out = _run("sim", "--scene", str(bed), "--video", str(video), "--plot", str(plot))
    assert out.returncode == 0, out.stderr
    assert "detached" in out.stdout and "not detached" not in out.stdout
    frames = imageio.mimread(video)
    assert len(frames) > 50 and frames[0].shape[0] > 100
    # the scene changes over the video (the gripper moves)
    assert abs(frames[0].astype(float) - frames[-1].astype(float)).mean() > 1.0
    assert plot.stat().st_size > 10_000


def test_sim_rejects_a_bad_target(tmp_path: Path) -> None:
    out = _run("sim", "--target", "7", "--video", str(tmp_path / "x.gif"))
    assert out.returncode == 2 and "no mushroom with id 7" in out.stderr and "Traceback" not in out.stderr
