"""Plots and value videos for critic evaluation.

matplotlib and av are imported inside the functions so that importing this module stays cheap.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lerobot_wcm.constants import EPISODE_KINDS
from lerobot_wcm.evaluation.metrics import episode_group

if TYPE_CHECKING:
    from lerobot_wcm.evaluation.metrics import EpisodeValues

KIND_COLORS = {
    "success": "tab:green",
    "near_success": "tab:orange",
    "random": "tab:purple",
    "stall": "tab:red",
    "failure": "tab:red",
}
VIDEO_TARGET_WIDTH = 256  # small camera frames are upscaled to about this width


def pyplot():
    """matplotlib.pyplot on the headless Agg backend (imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")  # headless: never pick an interactive backend
    import matplotlib.pyplot as plt

    return plt


def _prepare(path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _ylim(*arrays: np.ndarray) -> tuple[float, float]:
    """The normalised range [-1, 1] with a margin, widened if a critic overshoots it."""
    lo = min([-1.1, *(float(np.nanmin(a)) - 0.05 for a in arrays)])
    hi = max([1.1, *(float(np.nanmax(a)) + 0.05 for a in arrays)])
    return lo, hi


def plot_value_curves(episodes: list[EpisodeValues], path: str | Path, max_episodes: int = 12) -> Path:
    """Grid of per-episode curves: predicted V (solid) and target G (dashed) against step; for a
    categorical critic, the 10-90% band of its value distribution around V."""
    plt = pyplot()
    path = _prepare(path)
    shown = episodes[:max_episodes]
    n = max(len(shown), 1)
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 2.4 * nrows), squeeze=False, sharey=True)
    for ax in axes.flat[len(shown) :]:
        ax.axis("off")
    ylim = _ylim(*(e.values for e in shown), *(e.returns for e in shown)) if shown else (-1.1, 1.1)
    for ax, ep in zip(axes.flat, shown):
        color = KIND_COLORS.get(episode_group(ep), "tab:blue")
        steps = np.arange(len(ep))
        ax.plot(steps, ep.returns, "--", color="gray", lw=1.2, label="target G")
        ax.plot(steps, ep.values, "-", color=color, lw=1.5, label="predicted V")
        if ep.quantiles is not None:  # columns at VALUE_QUANTILES: 0.1, 0.5, 0.9
            ax.fill_between(steps, ep.quantiles[:, 0], ep.quantiles[:, -1], color=color, alpha=0.25, lw=0, label="10–90%")
        ax.set_title(f"ep {ep.episode_index} | {ep.kind or '-'} | success={ep.success}", fontsize=8)
        ax.set_ylim(*ylim)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    if shown:
        axes.flat[0].legend(fontsize=7, loc="lower right")
    fig.supxlabel("step", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_kind_summary(episodes: list[EpisodeValues], path: str | Path) -> Path:
    """Mean ± std of V against absolute step per episode kind (over the episodes still running)."""
    plt = pyplot()
    path = _prepare(path)
    groups: dict[str, list[np.ndarray]] = {}
    for ep in episodes:
        groups.setdefault(episode_group(ep), []).append(ep.values)
    # Known kinds first in their canonical order, then anything else.
    order = [k for k in (*EPISODE_KINDS, "failure") if k in groups] + sorted(
        k for k in groups if k not in EPISODE_KINDS and k != "failure"
    )

    fig, ax = plt.subplots(figsize=(7, 4))
    for kind in order:
        curves = groups[kind]
        max_len = max(len(c) for c in curves)
        # NaN-pad so each step averages only the episodes that are still running there.
        padded = np.full((len(curves), max_len), np.nan)
        for i, c in enumerate(curves):
            padded[i, : len(c)] = c
        mean = np.nanmean(padded, axis=0)
        std = np.nanstd(padded, axis=0)
        steps = np.arange(max_len)
        color = KIND_COLORS.get(kind)
        ax.plot(steps, mean, color=color, lw=1.8, label=f"{kind} (n={len(curves)})")
        ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    ax.set_xlabel("step")
    ax.set_ylabel("predicted V")
    ax.set_ylim(*_ylim(*(ep.values for ep in episodes)))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Value by episode kind (mean ± std at each absolute step)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _open_video_stream(container, fps: int, width: int, height: int):
    """H.264 via libx264 when this PyAV build has it, else MPEG-4 Part 2."""
    import av

    for codec in ("libx264", "mpeg4"):
        try:
            stream = container.add_stream(codec, rate=fps)
        except (av.error.FFmpegError, ValueError):  # UnknownCodecError is a ValueError
            continue
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        return stream
    raise RuntimeError("no usable video encoder (libx264 or mpeg4) in this PyAV build")


def write_value_video(
    frames: np.ndarray,
    values: np.ndarray,
    returns: np.ndarray,
    path: str | Path,
    fps: int = 10,
    title: str = "",
) -> Path:
    """MP4 with the camera frame on top and the value curve drawn up to the current step below."""
    import av

    plt = pyplot()
    path = _prepare(path)
    frames = np.asarray(frames)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    returns = np.asarray(returns, dtype=np.float64).reshape(-1)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    T = len(frames)
    if not (len(values) == len(returns) == T):
        raise ValueError(f"lengths differ: frames {T}, values {len(values)}, returns {len(returns)}")

    # Nearest-neighbour upscaling keeps 64 px frames crisp at a watchable size.
    scale = max(1, VIDEO_TARGET_WIDTH // frames.shape[2])
    if scale > 1:
        frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    # yuv420p needs even sizes.
    width = frames.shape[2] + frames.shape[2] % 2
    img_h = frames.shape[1]
    plot_h = max(96, round(width * 0.5))
    plot_h += plot_h % 2
    height = img_h + img_h % 2 + plot_h

    # Draw the static parts once; per frame only the animated artists are redrawn (blitting).
    dpi = 100
    fig = plt.figure(figsize=(width / dpi, plot_h / dpi), dpi=dpi)
    ax = fig.add_axes((0.13, 0.2, 0.84, 0.68 if title else 0.75))
    steps = np.arange(T)
    ax.plot(steps, returns, "--", color="gray", lw=1, label="G")
    ax.set_xlim(-0.5, max(T - 0.5, 0.5))
    ax.set_ylim(*_ylim(values, returns))
    ax.tick_params(labelsize=6)
    ax.set_xlabel("step", fontsize=6, labelpad=1)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=7, pad=2)
    (line,) = ax.plot([], [], "-", color="tab:blue", lw=1.5, animated=True)
    (marker,) = ax.plot([], [], "o", color="tab:blue", ms=4, animated=True)
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)

    container = av.open(str(path), mode="w")
    try:
        stream = _open_video_stream(container, fps, width, height)
        canvas = np.zeros((height, width, 3), dtype=np.uint8)
        for t in range(T):
            fig.canvas.restore_region(background)
            line.set_data(steps[: t + 1], values[: t + 1])
            marker.set_data([t], [values[t]])
            ax.draw_artist(line)
            ax.draw_artist(marker)
            plot_rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3]
            canvas[:] = 255
            canvas[:img_h, : frames.shape[2]] = frames[t]
            # Agg may round the figure size by a pixel; crop to the slot.
            ph, pw = min(plot_rgb.shape[0], plot_h), min(plot_rgb.shape[1], width)
            canvas[height - plot_h : height - plot_h + ph, :pw] = plot_rgb[:ph, :pw]
            frame = av.VideoFrame.from_ndarray(canvas, format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():  # flush delayed (B-)frames
            container.mux(packet)
    finally:
        container.close()
        plt.close(fig)
    return path
