"""A vin-gridworld or gppn-protocol run's trained planners (``gridworld_suite``), evaluated
again by ``jaxplan evaluate`` and drawn by ``jaxplan render``.

The saved tree holds, stacked over the configuration's seeds, the last epoch's parameters
(what the suite evaluates) and the optimiser state. Evaluating them on the run's test maps
(regenerated from its ``data_seed``) gives back the recorded table metric: Tamar et al.'s
``rollout_success`` on the obstacle grids, the GPPN paper's ``pct_success`` on the mazes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import numpy as np

from envs import grid, obstacle_grid
from jaxplan.planners import gridworld_suite as gs
from jaxplan.planners.saved import no_episodes_seed
from jaxplan.runner.models import configuration_of, load_meta, load_models
from jaxplan.runner.seeds import map_seed_batches, seed_keys


def table_metric(setting: str) -> str:
    """The metric a setting's suite tabulates (each suite's ``[table]``)."""
    return "rollout_success" if setting in gs.OBSTACLE_SETTINGS else "pct_success"


def restore(run_dir: Path, label: str, cache_dir: Path):
    """(configuration, static config, test maps, model tree) of ``label``'s saved planners;
    the saved tree is checked against the one ``gridworld_suite.init_state`` makes."""
    cfg = configuration_of(load_meta(run_dir, label))
    config, o = gs.static_config(cfg)
    train_set, _, test_set = gs.load_data(cfg.setting, cfg.variant, o, config, Path(cache_dir))
    init = jax.vmap(lambda k: gs.init_state(jax.random.wrap_key_data(k), config, train_set.maps))
    shapes = jax.eval_shape(init, seed_keys(cfg.seeds))
    model = load_models(run_dir, label, {"params": shapes.params, "opt_state": shapes.opt_state})
    return cfg, config, test_set, model


def evaluate_saved(run_dir: Path, label: str, *, cache_dir: Path, episodes_seed: int | None = None) -> dict[str, Any]:
    """The table metric of each saved seed's parameters on the run's test maps."""
    no_episodes_seed(episodes_seed)
    cfg, config, test_set, model = restore(run_dir, label, cache_dir)
    run = jax.jit(jax.vmap(lambda p, m: gs.evaluate(p, config, m), in_axes=(0, None)))
    # As many seeds a program as in training: a seed's numbers depend on that width.
    out = jax.device_get(map_seed_batches(run, model["params"], test_set, width=cfg.seed_batch or len(cfg.seeds)))
    metric = table_metric(cfg.setting)
    return {"seeds": list(cfg.seeds), "metric": metric, "values": [float(x) for x in np.asarray(out[metric])],
            "episodes": test_set.num_maps}


def walk(walls: np.ndarray, target: tuple[int, int], actions: np.ndarray, start: tuple[int, int], limit: int,
         corner_rule: bool) -> list[tuple[int, int]]:
    """The cells a greedy policy ``actions`` (H, W) visits from ``start``: at most ``limit``
    moves, ended at the target or by an illegal move (which ``obstacle_grid.follow_policy``
    treats as staying put for good)."""
    legal = np.asarray(grid.legal_moves(walls, corner_rule))
    moves = np.asarray(grid.MOVES)
    path = [tuple(int(x) for x in start)]
    for _ in range(limit):
        r, c = path[-1]
        if (r, c) == tuple(target):
            break
        a = int(actions[r, c])
        if not legal[a, r, c]:
            break
        path.append((r + int(moves[a][0]), c + int(moves[a][1])))
    return path


def render_saved(run_dir: Path, label: str, out_dir: Path, *, cache_dir: Path, episodes_seed: int | None = None) -> list[Path]:
    """The first seed on the first test map, from its recorded random start (Tamar et al.'s
    test): the map, predicted reward and value with the agent's and a shortest path (PNG)
    and the agent's walk (MP4)."""
    from envs.render import render_grid
    from jaxplan.planners import figures
    from jaxplan.runner.video import write_mp4

    no_episodes_seed(episodes_seed)
    cfg, config, test_set, model = restore(run_dir, label, cache_dir)
    params = jax.tree.map(lambda x: np.asarray(x)[0], model["params"])
    maps = test_set.maps[:1]
    plan = jax.device_get(config.model().apply(params, maps))
    actions = np.asarray(plan.scores[0, : gs.MOVES]).argmax(axis=0)
    walls, target = np.asarray(test_set.walls[0], bool), tuple(int(x) for x in np.asarray(test_set.target[0]))
    start, limit = tuple(int(x) for x in np.asarray(test_set.start[0])), int(np.asarray(test_set.limit[0]).max())
    optimal = np.asarray(obstacle_grid.optimal_labels(walls, np.asarray(target), config.corner_rule, config.unit_cost))
    agent = walk(walls, target, actions, start, limit, config.corner_rule)
    expert = walk(walls, target, optimal.argmax(axis=0), start, limit, config.corner_rule)
    fig = {"map": np.asarray(maps[0]), "reward": np.asarray(plan.reward[0]), "value": np.asarray(plan.value[0]),
           "walls": walls, "target": target, "agent": agent, "expert": expert, "success": agent[-1] == target}
    name = label.replace("/", "__")
    png = Path(out_dir) / f"{name}.png"
    figures.plot_configuration(png, label, fig)
    frames = [render_grid(walls, target, cell) for cell in agent]
    return [png, write_mp4(Path(out_dir) / f"{name}.mp4", frames)]


__all__ = ["evaluate_saved", "render_saved", "restore", "table_metric", "walk"]
