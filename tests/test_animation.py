"""The animation renders headless: a GIF of the asked frames, a PNG frame, and a plain note
instead of an MP4 when ffmpeg is missing."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from bbcli import animation as anim
from pipeline.model.task import parse_task

TASK = {"name": "moving", "robot": "paper-3r",
        "path": {"waypoints": [[0.62, 0.05], [0.52, 0.22], [0.36, 0.28]], "duration": 3}}
POSE = {"name": "moving4", "robot": {"links": [0.4, 0.3333333, 0.2666667, 0.1],
                                     "weights": [1, 1, 1, 1]},
        "path": {"waypoints": [[0.62, -0.10], [0.42, 0.10], [0.25, 0.32]], "orientation": 0.5}}


def _path(label: str, n: int = 201) -> dict:
    t = np.linspace(0, 1, n)
    q = np.stack([0.3 * t, 1.0 + t, -0.5 * t], axis=1)
    return {"label": label, "t": t, "q": q, "cost_rate": 1 + t**2, "cost": 1.234}


def test_a_gif_of_the_frames_and_a_png_without_ffmpeg(tmp_path, monkeypatch):
    monkeypatch.setattr(anim.shutil, "which", lambda _name: None)
    task = parse_task(TASK)
    written = anim.animation(task, [_path("bb best"), _path("multi-start best")],
                             np.array([0.4]), tmp_path / "animation", frames=5, fps=10)
    assert [p.name for p in written] == ["animation-frame.png", "animation.gif"]
    gif = Image.open(tmp_path / "animation.gif")
    assert gif.n_frames == 5 and gif.info["duration"] == 100
    gif.seek(0)
    first = np.asarray(gif.convert("RGB"))
    gif.seek(4)
    assert not np.array_equal(first, np.asarray(gif.convert("RGB")))  # the arm moved
    assert "no ffmpeg" in anim.ffmpeg_note() and not list(tmp_path.glob("*.tmp*"))


def test_a_pose_task_draws_all_four_links():
    task = parse_task(POSE)
    q = np.array([[0.2, 0.9, -0.4]])
    pts = anim.arm_points(task, q)
    assert pts.shape == (1, 5, 2)  # base, three joints, the tool point
    tool = task.pose.arm.fk(task.pose.joints(q))
    assert np.allclose(pts[0, -1], tool[0], atol=1e-12)


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="ffmpeg is not installed")
def test_an_mp4_of_the_same_frames_with_ffmpeg(tmp_path):
    task = parse_task(TASK)
    written = anim.animation(task, [_path("bb best")], np.array([0.4]), tmp_path / "a",
                             frames=6, fps=12)
    assert (tmp_path / "a.mp4") in written and anim.ffmpeg_note() is None
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-show_entries",
                            "stream=nb_read_frames", "-of", "csv=p=0",
                            str(tmp_path / "a.mp4")], capture_output=True, text=True)
    assert probe.stdout.strip() == "6"
