"""A run's trained agents: kept by ``suite.run_configuration`` (``jaxplan.runner.models``),
evaluated again by ``jaxplan evaluate`` and drawn by ``jaxplan render``.

The saved tree is ``core.trained_model``'s, stacked over the configuration's seeds. With
the saved evaluation key the greedy episodes are the run's own, so ``evaluate`` gives back
the recorded ``greedy_return`` (a check that the model is the one that scored it); with
``episodes_seed`` they are fresh episodes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import jax
import numpy as np

from jaxplan.agents import core
from jaxplan.agents.config import TrainConfig
from jaxplan.agents.train import get_algorithm
from jaxplan.runner.api import Configuration
from jaxplan.runner.models import configuration_meta, configuration_of, load_meta, load_models, save_models
from jaxplan.runner.seeds import map_seed_batches

ConfigOf = Callable[[Configuration], TrainConfig]


def keep(out_dir: Path, cfg: Configuration, model: Any) -> Path:
    """Save a configuration's trained agents (``model``: leaves stacked over ``cfg.seeds``)."""
    return save_models(out_dir, cfg.label, model, configuration_meta(cfg))


def restore(run_dir: Path, label: str, config_of: ConfigOf) -> tuple[dict[str, Any], TrainConfig, core.Algorithm, dict[str, Any]]:
    """(meta, training config, algorithm, model tree) of ``label``'s saved agents;
    ``config_of`` is the suite's map from a configuration to its training config. The
    saved tree is checked against the one ``core.train`` makes for that config."""
    meta = load_meta(run_dir, label)
    config = config_of(configuration_of(meta))
    algorithm = get_algorithm(config.algorithm, config.variant)
    keys = jax.random.split(jax.random.key(0), len(meta["seeds"]))
    template = jax.eval_shape(jax.vmap(lambda k: core.train(k, config, algorithm)["model"]), keys)
    return meta, config, algorithm, load_models(run_dir, label, template)


def _evaluation_keys(model: Mapping[str, Any], episodes_seed: int | None) -> jax.Array:
    run_keys = jax.vmap(jax.random.wrap_key_data)(np.asarray(model["key"]))
    if episodes_seed is None:
        return jax.vmap(core.evaluation_key)(run_keys)
    return jax.random.split(jax.random.key(episodes_seed), run_keys.shape[0])


def evaluate_saved(run_dir: Path, label: str, config_of: ConfigOf, episodes_seed: int | None = None) -> dict[str, Any]:
    """Greedy return of each saved seed's agent (``core.evaluate``, ``eval_envs`` episodes):
    the run's own episodes, or fresh ones drawn from ``episodes_seed``."""
    meta, config, algorithm, model = restore(run_dir, label, config_of)
    run = jax.jit(jax.vmap(lambda m: core.evaluate(m[0], m[1], config, algorithm, m[2])))
    seeded = (model["params"], _evaluation_keys(model, episodes_seed), model.get("obs_stats"))
    # As many seeds a program as in training: a seed's numbers depend on that width.
    returns = map_seed_batches(run, seeded, width=meta.get("seed_batch") or len(meta["seeds"]))
    return {"seeds": meta["seeds"], "metric": "greedy_return", "values": [float(x) for x in np.asarray(returns)],
            "episodes": config.eval_envs}


def episode_frames(run_dir: Path, label: str, config_of: ConfigOf, seed_index: int = 0,
                   episodes_seed: int | None = None) -> tuple[list[np.ndarray], float]:
    """The frames (``env.render``, one per step) of one greedy episode of a saved agent,
    drawn from the evaluation key as ``evaluate`` draws its episodes, and its return."""
    _, config, algorithm, model = restore(run_dir, label, config_of)
    one = jax.tree.map(lambda x: np.asarray(x)[seed_index : seed_index + 1], model)
    key = _evaluation_keys(one, episodes_seed)[0]
    one = jax.tree.map(lambda x: x[0], one)
    episode = jax.jit(lambda p, k, s: core.greedy_episodes(p, k, config, algorithm, s, envs=1))
    total, states, alive = jax.device_get(episode(one["params"], key, one.get("obs_stats")))
    env, env_params = core.evaluation_env(config)
    frames = [np.asarray(env.render(jax.tree.map(lambda x: x[t, 0], states), env_params))
              for t in range(alive.shape[0]) if alive[t, 0]]
    return frames, float(total[0])
