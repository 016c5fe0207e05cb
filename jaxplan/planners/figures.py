"""Figures of the planner suites (matplotlib, Agg; NumPy inputs from the results' extras).

- ``figures/ALGORITHM__SETTING__VARIANT.png``: for one unseen maze (the same one for every
  planner of a setting), the observation map at the end of the agent's episode, the
  predicted reward and the value maps (averaged over orientations when embodied), with the
  expert path dashed and the agent's path solid (as in the thesis' figures of CALVIN).
- ``training_curves.png``: validation loss and rollout success per epoch (mean over seeds),
  one column per setting, one line per planner and variant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np


def _matplotlib():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def observation_image(obs_map: np.ndarray) -> np.ndarray:
    """RGB float image (H, W, 3) of an observation map: walls black, free white, target
    yellow, unseen grey (partially observable maps: channels seen wall, seen free, target)."""
    obs_map = np.asarray(obs_map, float)
    H, W, C = obs_map.shape
    img = np.full((H, W, 3), 0.35)
    if C == 2:  # [wall, target]
        img[obs_map[..., 0] < 0.5] = 1.0
        img[obs_map[..., 0] >= 0.5] = 0.0
        img[obs_map[..., 1] >= 0.5] = (1.0, 0.85, 0.0)
    else:  # [seen wall, seen free, target if seen]
        img[obs_map[..., 0] >= 0.5] = 0.0
        img[obs_map[..., 1] >= 0.5] = 1.0
        img[obs_map[..., 2] >= 0.5] = (1.0, 0.85, 0.0)
    return img


def _paths(ax, fig: Mapping[str, Any]) -> None:
    expert = np.asarray(fig["expert"], float)
    agent = np.asarray(fig["agent"], float)
    if len(agent):  # the expert's dashes go on top, so both show where the paths agree
        ax.plot(agent[:, 1], agent[:, 0], "-", color="tab:orange", lw=2.5, label="agent")
        ax.plot(agent[-1, 1], agent[-1, 0], "o", color="tab:orange", ms=7)
    if len(expert):
        ax.plot(expert[:, 1], expert[:, 0], "--", color="tab:cyan", lw=1.3, label="expert")


def plot_configuration(path: Path, label: str, fig: Mapping[str, Any]) -> None:
    plt = _matplotlib()
    f, axes = plt.subplots(1, 3, figsize=(10.5, 3.8))
    panels = [("observation", observation_image(np.asarray(fig["map"]))),
              ("predicted reward", np.asarray(fig["reward"], float)),
              ("value", np.asarray(fig["value"], float))]
    walls = np.asarray(fig["walls"], bool)
    for ax, (title, img) in zip(axes, panels):
        if img.ndim == 2:
            shown = np.ma.masked_where(~np.isfinite(img), img)
            im = ax.imshow(shown, cmap="viridis")
            f.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
            ax.contour(walls.astype(float), levels=[0.5], colors="white", linewidths=0.5)
        else:
            ax.imshow(img)
        _paths(ax, fig)
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0].legend(loc="lower right", fontsize=7)
    outcome = "success" if fig.get("success") else "failure"
    f.suptitle(f"{label} ({outcome}; expert dashed, agent solid)")
    f.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    f.savefig(path, dpi=90)
    plt.close(f)


def plot_curves(path: Path, curves: Mapping[str, Mapping[str, Any]]) -> None:
    """``curves``: label -> {"epoch", "val_loss", "success"}; labels algorithm/setting/variant."""
    plt = _matplotlib()
    settings = sorted({label.split("/")[1] for label in curves})
    has_success = any(any(v is not None for v in c.get("success", [])) for c in curves.values())
    rows = 2 if has_success else 1
    f, axes = plt.subplots(rows, len(settings), figsize=(4.5 * len(settings), 3.2 * rows), squeeze=False)
    for j, setting in enumerate(settings):
        for label, c in sorted(curves.items()):
            if label.split("/")[1] != setting:
                continue
            name = label.split("/")[0] + "/" + label.split("/")[2]
            axes[0, j].plot(c["epoch"], c["val_loss"], marker=".", label=name)
            if has_success:
                s = [np.nan if v is None else v for v in c["success"]]
                axes[1, j].plot(c["epoch"], s, marker=".", label=name)
        axes[0, j].set_title(setting)
        axes[0, j].set_ylabel("validation loss")
        axes[0, j].legend(fontsize=7)
        if has_success:
            axes[1, j].set_ylabel("success")
            axes[1, j].set_ylim(-0.02, 1.02)
        axes[-1, j].set_xlabel("epoch")
    f.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    f.savefig(path, dpi=90)
    plt.close(f)


def write_figures(out_dir: Path, extras: Mapping[str, Any], plots: Optional[Mapping[str, tuple[str, Any]]] = None) -> None:
    """Per configuration (``extras``: label -> its extra data), ``figures/PREFIXLABEL.png`` from
    each entry of ``plots`` (extra key -> (file prefix, plot(path, label, data))) that the
    configuration has (default: ``"figure"`` by ``plot_configuration``), and one
    ``training_curves.png`` of every configuration's ``curve``."""
    plots = {"figure": ("", plot_configuration)} if plots is None else plots
    curves = {}
    for label, e in extras.items():
        if not isinstance(e, Mapping):
            continue
        name = label.replace("/", "__")
        for key, (prefix, plot) in plots.items():
            if e.get(key) is not None:
                plot(out_dir / "figures" / f"{prefix}{name}.png", label, e[key])
        if e.get("curve", {}).get("epoch"):
            curves[label] = e["curve"]
    if curves:
        plot_curves(out_dir / "training_curves.png", curves)
