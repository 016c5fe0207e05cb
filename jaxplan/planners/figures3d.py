"""Figures of the calvin-3d suite (matplotlib, Agg), as the thesis' MiniWorld figures
(fig:calvin/experiments/miniworld and miniworld_motion_model), from the results' extras:

- ``figures/ALGORITHM__SETTING__VARIANT.png``: for one unseen maze (the first test maze, the
  same for every configuration of a setting), a strip of the agent's first-person frames,
  then top-down the predicted reward and value maps of the agent's last plan (averaged
  over orientations) with the walls, the target, the expert's path (dashed) and the
  agent's (solid).
- ``figures/motion__ALGORITHM__SETTING__VARIANT.png`` (CALVIN): the learnt motion kernel of
  the forward action per orientation, P(o', d | forward, o) summed over o' (5 x 5 offsets;
  the arrow is the orientation's direction).
- ``training_curves.png``: validation loss per epoch (``figures.plot_curves``).

The frames are rendered here from the stored poses (``envs.maze3d_render``: a pure function
of layout, target and pose), so the results file holds no images.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from envs import grid
from jaxplan.planners import figures
from jaxplan.planners.figures import _matplotlib

STRIP_FRAMES = 4


def _frames(fig: Mapping[str, Any]) -> list[np.ndarray]:
    """RGB frames at evenly spaced poses of the agent's episode."""
    import jax.numpy as jnp

    from envs.maze3d import params_for_size
    from envs.maze3d_render import render_rgbd

    params = params_for_size(int(fig["rooms"]), None, width=int(fig["image"][0]), height=int(fig["image"][1]))
    poses = np.asarray(fig["agent"], np.float32)
    picks = np.unique(np.linspace(0, len(poses) - 1, STRIP_FRAMES).round().astype(int))
    walls, target = jnp.asarray(fig["walls"], bool), jnp.asarray(fig["target"], jnp.float32)
    return [np.asarray(render_rgbd(walls, jnp.asarray(poses[i]), target, params)[0]) for i in picks]


def _top_down(ax, fig: Mapping[str, Any], image: np.ndarray, title: str, f) -> None:
    """A lattice map (N, N) with walls, target and paths in lattice units (x / cell)."""
    from envs.maze3d_geometry import boundary

    cell = float(fig["cell"])
    shown = np.ma.masked_where(~np.isfinite(image), image)
    im = ax.imshow(shown, cmap="viridis", origin="upper", extent=(0, image.shape[1], image.shape[0], 0))
    f.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    walls = np.asarray(fig["walls"], bool)
    k = np.arange(walls.shape[0] + 1)
    edges = np.asarray(boundary(k, float(fig["room_size"]), float(fig["gap_size"]))) / cell
    for r, c in np.argwhere(walls):
        ax.fill([edges[c], edges[c + 1], edges[c + 1], edges[c]], [edges[r], edges[r], edges[r + 1], edges[r + 1]],
                color="white", alpha=0.55, lw=0)
    target = np.asarray(fig["target"], float) / cell
    ax.plot(target[0], target[1], "s", color="red", ms=7)
    agent = np.asarray(fig["agent"], float)
    expert = np.asarray(fig["expert"], float)
    if len(agent):
        ax.plot(agent[:, 0] / cell, agent[:, 1] / cell, "-", color="tab:orange", lw=2.2, label="agent")
    if len(expert):
        ax.plot(expert[:, 0] / cell, expert[:, 1] / cell, "--", color="tab:cyan", lw=1.3, label="expert")
    ax.set_xlim(edges[0], edges[-1])
    ax.set_ylim(edges[-1], edges[0])
    ax.set_title(title)
    ax.set_xticks([])
    ax.set_yticks([])


def plot_episode(path: Path, label: str, fig: Mapping[str, Any]) -> None:
    plt = _matplotlib()
    frames = _frames(fig)
    f = plt.figure(figsize=(3.0 * max(len(frames), 3), 6.4))
    grid_spec = f.add_gridspec(2, max(len(frames), 2) * 2)
    for i, frame in enumerate(frames):
        ax = f.add_subplot(grid_spec[0, 2 * i : 2 * i + 2] if len(frames) > 1 else grid_spec[0, :])
        ax.imshow(frame)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"frame {i + 1}/{len(frames)}", fontsize=8)
    half = max(len(frames), 2)
    for j, (key, title) in enumerate((("reward", "predicted reward"), ("value", "value"))):
        ax = f.add_subplot(grid_spec[1, j * half : (j + 1) * half])
        _top_down(ax, fig, np.asarray(fig[key], float), title, f)
        if j == 0:
            ax.legend(loc="lower right", fontsize=7)
    outcome = "success" if fig.get("success") else "failure"
    f.suptitle(f"{label} ({outcome}; expert dashed, agent solid)")
    f.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    f.savefig(path, dpi=80)
    plt.close(f)


def plot_motion(path: Path, label: str, kernel: np.ndarray) -> None:
    """kernel (8, 5, 5): P(offset | forward, o) summed over the next orientation."""
    plt = _matplotlib()
    kernel = np.asarray(kernel, float)
    O, k = kernel.shape[0], kernel.shape[-1]
    f, axes = plt.subplots(1, O, figsize=(1.9 * O, 2.3))
    for o, ax in enumerate(np.atleast_1d(axes)):
        ax.imshow(kernel[o], cmap="viridis", vmin=0.0, vmax=1.0)
        dr, dc = grid.MOVES[o]
        ax.annotate("", xy=(k // 2 + 0.8 * dc, k // 2 + 0.8 * dr), xytext=(k // 2, k // 2),
                    arrowprops=dict(arrowstyle="->", color="white"))
        ax.set_title(f"o = {o}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    f.suptitle(f"{label}: learnt forward motion per orientation")
    f.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    f.savefig(path, dpi=80)
    plt.close(f)


def write_figures(out_dir: Path, extras: Mapping[str, Any]) -> None:
    """``figures.write_figures`` with the episode strips and the learnt forward motion."""
    figures.write_figures(out_dir, extras, {"figure": ("", plot_episode), "motion": ("motion__", plot_motion)})
