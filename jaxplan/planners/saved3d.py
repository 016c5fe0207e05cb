"""calvin-3d's trained models (kept by ``suite3d``: the planners through ``saved.keep``, the
A2C / PPO baselines through ``jaxplan.agents.saved``), evaluated again by ``jaxplan
evaluate`` and drawn by ``jaxplan render``.

A planner's selected parameters (``best_params``) rerun the suite's test rollouts
(``suite3d.evaluation_program``, the same test mazes, optimal lengths and noise key) and
give back the recorded ``success``; an RL baseline's greedy episodes are the run's own
(``jaxplan.agents.saved``), whose return is its success.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxplan.agents import saved as agent_models
from jaxplan.planners import saved as planner_models
from jaxplan.planners import training3d as tr
from jaxplan.runner.models import configuration_of, load_meta, load_models
from jaxplan.runner.seeds import map_seed_batches, seed_keys


def _is_rl(label: str) -> bool:
    from jaxplan.planners.suite3d import RL_AGENTS

    return label.split("/")[0] in RL_AGENTS


def _rl_config_of(cfg):
    from jaxplan.planners.suite3d import rl_config

    return rl_config(cfg)[0]


def restore(run_dir: Path, label: str):
    """(configuration, planner config, data sizes, test levels, model tree) of ``label``'s
    saved planners; the saved tree is checked against the one ``training3d.init_state`` makes.
    The test mazes come from the configuration alone, so no dataset is read."""
    from jaxplan.planners import suite3d

    cfg = configuration_of(load_meta(run_dir, label))
    config, data = suite3d.planner_config(cfg)
    levels = suite3d.test_levels(config, data)
    init = jax.vmap(lambda k: tr.init_state(jax.random.wrap_key_data(k), config))
    template = planner_models.model_tree(jax.eval_shape(init, seed_keys(cfg.seeds)))
    return cfg, config, data, levels, load_models(run_dir, label, template)


def rollouts(config: tr.Planner3DConfig, data, levels: tr.Levels, best_params, width: int) -> tr.Evaluation:
    """The suite's test rollouts of stacked ``best_params``, ``width`` seeds a program."""
    from jaxplan.planners import suite3d

    optimal = jax.jit(lambda lv: tr.optimal_steps(config, lv))(levels)
    run = jax.jit(suite3d.evaluation_program(config, suite3d.test_rollout_key(data)))
    # As many seeds a program as in the run: a seed's numbers depend on that width.
    return jax.device_get(map_seed_batches(run, best_params, levels, optimal, width=width))


def evaluate_saved(run_dir: Path, label: str, *, cache_dir: Path, episodes_seed: int | None = None) -> dict[str, Any]:
    """Success of each saved seed: a planner's on the run's test mazes, an RL baseline's
    over its greedy episodes (the run's own, or fresh ones from ``episodes_seed``)."""
    if _is_rl(label):
        out = agent_models.evaluate_saved(run_dir, label, _rl_config_of, episodes_seed)
        return {**out, "metric": "success"}  # the baselines' return is 1 on success only
    planner_models.no_episodes_seed(episodes_seed)
    cfg, config, data, levels, model = restore(run_dir, label)
    ev = rollouts(config, data, levels, model["best_params"], cfg.seed_batch or len(cfg.seeds))
    return {"seeds": list(cfg.seeds), "metric": "success", "values": [float(x) for x in np.asarray(ev.success)],
            "episodes": levels.count}


def render_saved(run_dir: Path, label: str, out_dir: Path, *, cache_dir: Path, episodes_seed: int | None = None) -> list[Path]:
    """Seed 0's episode as MP4 frames of ``Maze3D.render`` (top-down map beside the
    first-person view); for a planner on the first test maze, with the thesis' figure of it
    (frames, reward and value maps, the agent's and the expert's paths) as a PNG."""
    from envs.maze3d import Maze3D
    from jaxplan.planners import figures3d
    from jaxplan.planners.suite3d import figure_data
    from jaxplan.runner.video import write_mp4

    name = label.replace("/", "__")
    if _is_rl(label):
        frames, _ = agent_models.episode_frames(run_dir, label, _rl_config_of, 0, episodes_seed)
        return [write_mp4(Path(out_dir) / f"{name}.mp4", frames)]
    planner_models.no_episodes_seed(episodes_seed)
    cfg, config, data, levels, model = restore(run_dir, label)
    width = cfg.seed_batch or len(cfg.seeds)
    first_batch = jax.tree.map(lambda x: np.asarray(x)[:width], model["best_params"])
    ev = rollouts(config, data, levels, first_batch, width)
    fig = figure_data(config, levels, jax.tree.map(lambda x: np.asarray(x)[0], ev.outcomes))
    png = Path(out_dir) / f"{name}.png"
    figures3d.plot_episode(png, label, fig)
    params = config.env_params()
    env = Maze3D(config.size, num_levels=0)
    state = env.initial_state(jax.random.key(0), params).replace(walls=levels.walls[0], target=levels.target[0])
    frames = [env.render(state.replace(pose=np.asarray(pose, np.float32)), params) for pose in fig["agent"]]
    return [png, write_mp4(Path(out_dir) / f"{name}.mp4", frames)]
