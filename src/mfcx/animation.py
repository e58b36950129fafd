"""Animation of the swarm over time: a GIF always (Pillow), an MP4 too when ffmpeg is available.

Redrawing every trajectory line in mplot3d is slow (~25 s for 50 frames of 1,000 lines), so each frame draws
the agents as points (at most ``max_points``, a fixed random subsample beyond that) and short trails for a
smaller subsample (``max_trails`` agents, the last ``trail`` steps), with the target as a black X and the
obstacle boxes translucent. The axis limits are fixed over the whole run.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation as manim

from .plots import _equalish_3d, _subsample, draw_boxes_3d, subsample_note

MAX_FRAMES = 51
MAX_POINTS = 2000
MAX_TRAILS = 60


@dataclass(frozen=True)
class AnimationResult:
    """What :func:`animate` wrote: the GIF, the MP4 (None when skipped) and why an MP4 was skipped."""

    gif: Path
    mp4: Path | None
    frames: int
    message: str


def ffmpeg_available() -> bool:
    return shutil.which("ffmpeg") is not None and manim.writers.is_available("ffmpeg")


def frame_steps(n_states: int, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """The time indices animated: all of 0..n_states-1, or ``max_frames`` of them evenly spaced (first and last kept)."""
    if n_states <= max_frames:
        return np.arange(n_states)
    return np.unique(np.linspace(0, n_states - 1, max_frames).round().astype(int))


def animate(
    states: np.ndarray,
    path: str | Path,
    *,
    target=None,
    boxes=(),
    T: float = 1.0,
    fps: int = 10,
    dpi: int = 80,
    max_frames: int = MAX_FRAMES,
    max_points: int = MAX_POINTS,
    max_trails: int = MAX_TRAILS,
    trail: int = 5,
    mp4: bool = True,
    title: str = "",
) -> AnimationResult:
    """Write ``path`` (a .gif) and, when ``mp4`` and ffmpeg is available, the same animation as .mp4 beside it.

    ``states`` is (N, n+1, d), positions first. Files are written under a temporary name and renamed.
    """
    states = np.asarray(states)
    path = Path(path).with_suffix(".gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    n_agents, n_states = states.shape[:2]
    steps = frame_steps(n_states, max_frames)
    pts_idx = _subsample(n_agents, max_points)
    trail_idx = _subsample(n_agents, max_trails, seed=1)
    pos = states[pts_idx, :, :3]
    tpos = states[trail_idx, :, :3]

    every = [states[pts_idx, :, :3].reshape(-1, 3)]
    if target is not None:
        every.append(np.asarray(target[:3], dtype=float)[None])
    every += [np.array([lo, hi], dtype=float) for lo, hi in boxes]
    allpts = np.concatenate(every)
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    pad = 0.05 * (hi - lo) + 1e-3

    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    ax.set_zlim(lo[2] - pad[2], hi[2] + pad[2])
    _equalish_3d(ax, allpts)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    draw_boxes_3d(ax, boxes)
    if target is not None:
        ax.scatter([target[0]], [target[1]], [target[2]], marker="x", s=80, color="black", zorder=4)
    scat = ax.scatter(*pos[:, 0].T, s=2, color="tab:blue", alpha=0.6, depthshade=False, zorder=2)
    lines = [ax.plot([], [], [], lw=1.0, color="tab:red", alpha=0.9, zorder=3)[0] for _ in trail_idx]
    head = ax.set_title("")
    n = n_states - 1
    note = subsample_note(len(pts_idx), n_agents)

    def update(frame: int):
        k = int(steps[frame])
        p = pos[:, k]
        scat._offsets3d = (p[:, 0], p[:, 1], p[:, 2])
        k0 = max(0, k - trail)
        for line, tp in zip(lines, tpos, strict=True):
            seg = tp[k0 : k + 1]
            line.set_data_3d(seg[:, 0], seg[:, 1], seg[:, 2])
        head.set_text(f"{title + ', ' if title else ''}t = {k * T / max(n, 1):.2f}{note}")
        return [scat, *lines, head]

    try:
        gif = _write(fig, update, len(steps), path, manim.PillowWriter(fps=fps), dpi)
        mp4_path, message = None, ""
        if mp4:
            if ffmpeg_available():
                mp4_path = _write(fig, update, len(steps), path.with_suffix(".mp4"), manim.FFMpegWriter(fps=fps), dpi)
            else:
                message = "MP4 skipped: ffmpeg is not available (install ffmpeg for an .mp4 beside the .gif)"
    finally:
        plt.close(fig)
    return AnimationResult(gif=gif, mp4=mp4_path, frames=len(steps), message=message)


def _write(fig, update, frames: int, path: Path, writer, dpi: int) -> Path:
    """Draw each frame once and hand it to ``writer`` (``FuncAnimation.save`` draws every frame twice)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix)
    os.close(fd)
    try:
        with writer.saving(fig, tmp, dpi):
            for frame in range(frames):
                update(frame)
                writer.grab_frame()
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
