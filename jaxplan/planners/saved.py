"""A run's trained planners: kept by ``suite.run_configuration`` and calvin-3d's
(``jaxplan.runner.models``); the 2D ones evaluated again by ``jaxplan evaluate`` and drawn
by ``jaxplan render`` (the 3D ones: ``saved3d``).

The saved tree holds, stacked over the configuration's seeds, the selected epoch's
parameters (``best_params``: what the test rollouts use), the final ones and the optimiser
state. Evaluating ``best_params`` on the run's test mazes (regenerated from its
``data_seed`` in the dataset cache) gives back the recorded ``success`` and ``spl``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxplan.errors import UserError
from jaxplan.planners import training as tr
from jaxplan.runner.api import Configuration
from jaxplan.runner.models import configuration_meta, configuration_of, load_meta, load_models, save_models
from jaxplan.runner.seeds import map_seed_batches, seed_keys


def model_tree(state: tr.TrainState) -> dict[str, Any]:
    """What is saved of a training state (2D or calvin-3d's): selected and final
    parameters, optimiser state."""
    return {"best_params": state.best_params, "params": state.params, "opt_state": state.opt_state}


def keep(out_dir: Path, cfg: Configuration, state: tr.TrainState) -> Path:
    """Save a configuration's trained planners (``state`` stacked over ``cfg.seeds``: the
    2D ``training.TrainState`` or calvin-3d's, which has the same parameter fields)."""
    return save_models(out_dir, cfg.label, model_tree(state), configuration_meta(cfg))


def restore(run_dir: Path, label: str, cache_dir: Path):
    """(configuration, planner config, test levels, model tree) of ``label``'s saved
    planners; the saved tree is checked against the one ``training.init_state`` makes."""
    from jaxplan.planners import suite

    cfg = configuration_of(load_meta(run_dir, label))
    config, data = suite.planner_config(cfg)
    train_samples, _, test_levels, _ = suite.load_data(config, data, Path(cache_dir))
    init = jax.vmap(lambda k: tr.init_state(jax.random.wrap_key_data(k), config, train_samples.maps[0]))
    template = model_tree(jax.eval_shape(init, seed_keys(cfg.seeds)))
    return cfg, config, test_levels, load_models(run_dir, label, template)


def no_episodes_seed(episodes_seed: int | None) -> None:
    if episodes_seed is not None:
        raise UserError("a planner is evaluated on its run's test mazes; --episodes-seed is for the RL agents' suites")


def evaluate_saved(run_dir: Path, label: str, *, cache_dir: Path, episodes_seed: int | None = None) -> dict[str, Any]:
    """Success of each saved seed's selected parameters on the run's test mazes."""
    no_episodes_seed(episodes_seed)
    cfg, config, test_levels, model = restore(run_dir, label, cache_dir)
    run = jax.jit(jax.vmap(lambda p, lv: tr.evaluate(p, config, *lv), in_axes=(0, None)))
    # As many seeds a program as in training: a seed's numbers depend on that width.
    ev = jax.device_get(map_seed_batches(run, model["best_params"], test_levels, width=cfg.seed_batch or len(cfg.seeds)))
    return {"seeds": list(cfg.seeds), "metric": "success", "values": [float(x) for x in np.asarray(ev.success)],
            "episodes": int(np.shape(test_levels[0])[0])}


def render_saved(run_dir: Path, label: str, out_dir: Path, *, cache_dir: Path, episodes_seed: int | None = None) -> list[Path]:
    """The first seed's episode on the first test maze: the observation, reward and value
    maps with the agent's and the expert's paths (PNG) and the agent's walk (MP4)."""
    from envs.render import render_grid
    from jaxplan.planners import figures
    from jaxplan.planners.suite import figure_data
    from jaxplan.runner.video import write_mp4

    no_episodes_seed(episodes_seed)
    _, config, test_levels, model = restore(run_dir, label, cache_dir)
    params = jax.tree.map(lambda x: np.asarray(x)[0], model["best_params"])
    ev = jax.device_get(jax.jit(lambda p, lv: tr.evaluate(p, config, *lv))(params, test_levels))
    ev = jax.tree.map(lambda x: np.asarray(x)[None], ev)  # figure_data reads seed 0 of a stack
    fig = figure_data(config, test_levels, ev)
    name = label.replace("/", "__")
    png = Path(out_dir) / f"{name}.png"
    figures.plot_configuration(png, label, fig)
    walls = np.asarray(fig["walls"], bool)
    target = tuple(fig["target"])
    frames = [render_grid(walls, target, (int(r), int(c))) for r, c in fig["agent"]]
    return [png, write_mp4(Path(out_dir) / f"{name}.mp4", frames)]
