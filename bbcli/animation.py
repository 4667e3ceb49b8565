"""``bb plot RUN --figure animation``: the arm following the task, as a GIF (Pillow, from
frames blitted on one matplotlib canvas) and, when ffmpeg is on PATH, the same frames as an
MP4, with a PNG of its middle frame.

Top: the arm on bb's best path, beside the multi-start's best when a multistart-N.h5 exists.
Bottom: the cost rate with a time cursor, and the solution space (the absolute angle of link
3 over time, as in Figs. 11–13) with the current configuration marked.  Everything is
computed before the first frame, so a frame only moves a few artists.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline.kinematics.selfmotion import analytic_configurations  # noqa: E402
from pipeline.model.task import Task  # noqa: E402

# 80 frames at 20 per second: 4 s of playback whatever the task's duration (a GIF counts
# frame times in hundredths of a second, so 20 fps is exact in both the GIF and the MP4)
FRAMES, FPS, GIF_DPI = 80, 20, 72


def ffmpeg_note() -> str | None:
    """What the user should know when no MP4 can be written (None when one can)."""
    if shutil.which("ffmpeg"):
        return None
    return "no ffmpeg on PATH, so no MP4: the GIF is written (install ffmpeg for an MP4 too)"


def arm_points(task: Task, q: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
    """Joint and tool positions (frames, links + 1, 2) of bb's angles ``q`` at times ``t``
    (a pose task's wrist angles get the fourth link back, so all four joints show; a
    varying orientation needs the times)."""
    links = np.asarray(task.robot.links, dtype=float)
    if task.pose is not None:
        q, links = task.pose.joints(q, t), np.asarray(task.pose.arm.links, dtype=float)
    ang = np.cumsum(q, axis=1)
    seg = links[None, :, None] * np.stack([np.cos(ang), np.sin(ang)], axis=2)
    return np.concatenate([np.zeros((len(q), 1, 2)), np.cumsum(seg, axis=1)], axis=1)


def tool_path(task: Task, t: np.ndarray) -> np.ndarray:
    """The path the end effector follows (a pose task's tool point, not its wrist)."""
    x = task.path.x(t)
    return x + task.pose.wrist_offset(t) if task.pose is not None else x


def animation(task: Task, paths: list[dict], crossings: np.ndarray, out: Path,
              frames: int = FRAMES, fps: int = FPS) -> list[Path]:
    """Write ``out``.gif (and .mp4 with ffmpeg) and ``out``-frame.png.  ``paths``: bb's best
    first, then the multi-start's, each sampled over normalised t with its cost in the
    task's time (as :mod:`bbcli.plots` gives them)."""
    D = task.duration
    fig = plt.figure(figsize=(4.6 * max(2, len(paths)), 8.2))
    grid = fig.add_gridspec(2, max(2, len(paths)), height_ratios=[1.25, 1])
    arm_axes = ([fig.add_subplot(grid[0, i]) for i in range(len(paths))] if len(paths) > 1
                else [fig.add_subplot(grid[0, :])])  # one arm: the whole top row
    rate_ax = fig.add_subplot(grid[1, 0])
    space_ax = fig.add_subplot(grid[1, 1:] if len(paths) > 2 else grid[1, 1])
    idx = np.linspace(0, len(paths[0]["t"]) - 1, frames).astype(int)
    tool = tool_path(task, np.linspace(0, 1, 400))
    reach = float(np.sum(task.pose.arm.links if task.pose is not None else task.robot.links))
    arms, trails, points = [], [], []
    for ax, p, colour in zip(arm_axes, paths, ("k", "C1"), strict=False):
        pts = arm_points(task, p["q"], p["t"])[idx]
        points.append(pts)
        ax.plot(tool[:, 0], tool[:, 1], "--", color="0.6", lw=1, label="task path")
        arms.append(ax.plot([], [], "-o", color=colour, lw=2.5, ms=4)[0])
        trails.append(ax.plot([], [], "-", color="C3", lw=1.2, label="tool so far")[0])
        ax.set_xlim(-1.05 * reach, 1.05 * reach)
        ax.set_ylim(-1.05 * reach, 1.05 * reach)
        ax.set_aspect("equal")
        ax.set_title(f"{p['label']}: G = {p['cost']:.5g}", fontsize=10)
        ax.legend(loc="lower left", fontsize=8)
    for p, style in zip(paths, ("-", "--"), strict=False):
        rate_ax.plot(p["t"] * D, p["cost_rate"] / D**2, style, lw=1.2, label=p["label"])
    for tc in crossings:
        rate_ax.axvline(tc * D, color="0.85", lw=0.8, zorder=0)
        space_ax.axvline(tc * D, color="0.7", lw=0.6, zorder=0)
    cursor = rate_ax.axvline(0.0, color="C3", lw=1.2)
    rate_ax.set_xlabel("time [s]")
    rate_ax.set_ylabel("cost rate [per s]")
    rate_ax.legend(fontsize=8)
    ts = np.linspace(0, 1, 120)
    phi = np.linspace(-np.pi, np.pi, 361)
    feasible = np.array([~np.isnan(analytic_configurations(task.robot.links, task.path.x(t),
                                                           phi)[:, 0, 0]) for t in ts])
    space_ax.imshow(feasible.T, origin="lower", aspect="auto", extent=(0, D, -np.pi, np.pi),
                    cmap="Greys", vmin=0, vmax=3, interpolation="nearest")
    phi3 = [np.angle(np.exp(1j * p["q"].sum(axis=1))) for p in paths]
    for p, ph, colour in zip(paths, phi3, ("k", "C1"), strict=False):
        jumps = np.flatnonzero(np.abs(np.diff(ph)) > np.pi) + 1
        for seg in np.split(np.arange(len(ph)), jumps):
            space_ax.plot(p["t"][seg] * D, ph[seg], color=colour, lw=1.3)
    # bb's dot larger, the multi-start's smaller on top of it: an identical path hides neither
    marks = [space_ax.plot([], [], "o", color=c, ms=s, mec="w", zorder=z)[0]
             for c, s, z in (("C3", 9, 6), ("C1", 5, 7))[:len(paths)]]
    space_ax.set_xlim(0, D)
    space_ax.set_ylim(-np.pi, np.pi)
    space_ax.set_xlabel("time [s]")
    space_ax.set_ylabel("angle of link 3, φ3 [rad]")
    space_ax.set_title("solution space (grey: reachable; dot: the arm now)", fontsize=10)
    clock = fig.suptitle("")

    def draw(n: int) -> None:
        i = idx[n]
        for line, trail, pts in zip(arms, trails, points, strict=True):
            line.set_data(pts[n, :, 0], pts[n, :, 1])
            trail.set_data(pts[:n + 1, -1, 0], pts[:n + 1, -1, 1])
        cursor.set_xdata([paths[0]["t"][i] * D] * 2)
        for mark, p, ph in zip(marks, paths, phi3, strict=True):
            mark.set_data([p["t"][i] * D], [ph[i]])
        clock.set_text(f"{task.name}: t = {paths[0]['t'][i] * D:.3f} s of {D:g} s "
                       f"(played in {frames / fps:g} s)")

    out.parent.mkdir(parents=True, exist_ok=True)
    written = []
    try:
        draw(frames // 2)
        written.append(_atomic(out.with_name(out.name + "-frame.png"),
                               lambda f: fig.savefig(f, dpi=150, format="png")))
        images = _blitted_frames(fig, draw, frames, [*arms, *trails, cursor, *marks, clock])
        written.append(_atomic(out.with_suffix(".gif"), lambda f: images[0].save(
            f, format="GIF", save_all=True, append_images=images[1:], loop=0,
            duration=round(1000 / fps))))
        if ffmpeg_note() is None:
            written.append(_atomic(out.with_suffix(".mp4"),
                                   lambda f: _mp4(images, f, fps)))
    finally:
        plt.close(fig)
    return written


def _blitted_frames(fig, draw, frames: int, moving: list) -> list:
    """The frames as Pillow images: the still parts drawn once, then per frame only the
    ``moving`` artists on a copy of that background (a full redraw per frame, as
    matplotlib's movie writers do, is 20-50× slower: axes, ticks and text dominate)."""
    from PIL import Image

    fig.set_dpi(GIF_DPI)
    for a in moving:
        a.set_animated(True)
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    images = []
    for n in range(frames):
        canvas.restore_region(background)
        draw(n)
        for a in moving:
            fig.draw_artist(a)
        images.append(Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3].copy()))
    for a in moving:
        a.set_animated(False)
    return images


def _mp4(images: list, path: str, fps: int) -> None:
    """The same frames as an H.264 MP4, piped to ffmpeg as raw RGB (matplotlib's
    FFMpegWriter would redraw every frame in full: 64 s of CPU instead of about 2 for
    Task 1's 72 frames)."""
    w, h = images[0].size
    cmd = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{w}x{h}", "-framerate", str(fps), "-i", "-", "-c:v", "libx264",
           "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-f", "mp4", path]
    with subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE) as proc:
        try:
            for im in images:
                proc.stdin.write(im.tobytes())
        except BrokenPipeError:
            pass
        proc.stdin.close()
        err = proc.stderr.read().decode(errors="replace").strip()
    if proc.returncode != 0:
        raise OSError(f"ffmpeg failed to write the MP4 (exit {proc.returncode}): "
                      f"{err.splitlines()[-1] if err else 'no message'}")


def _atomic(path: Path, write) -> Path:
    """``write`` a temporary file with ``path``'s suffix, renamed into place."""
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(str(tmp))
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
