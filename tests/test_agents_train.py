"""Whole trainings: reproducibility, and the Gaussian (continuous-action) path end to end."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from conftest import named_leaves
from envs import registry
from envs.core import EnvParams, Environment
from envs.spaces import Box
from jaxplan.agents import TrainConfig, make_train, setting_config
from jaxplan.runner.seeds import run_seeds



@pytest.mark.slow  # make test: the runner's same-seed test
def test_same_seed_same_numbers_and_seeds_differ():
    config = setting_config("ppo", "corridor-3", total_steps=640)
    run = jax.jit(jax.vmap(make_train(config)))
    keys = jax.vmap(jax.random.key)(np.array([3, 3, 4]))
    a = jax.tree.map(np.asarray, run(keys))
    b = jax.tree.map(np.asarray, run(keys))
    for (name, x), (_, y) in zip(named_leaves(a), named_leaves(b)):
        np.testing.assert_array_equal(x, y, err_msg=name)
        assert np.all(np.isfinite(x)), name
    np.testing.assert_array_equal(a["final_value_loss"][0], a["final_value_loss"][1])  # same key
    assert a["final_value_loss"][0] != a["final_value_loss"][2]  # another seed
    assert a["curve_steps"][0, -1] == 640 and a["curve_return"].shape == (3, 10)


@pytest.mark.slow
def test_a_seeds_run_does_not_depend_on_how_many_seeds_run_beside_it():
    """XLA compiles vmap(train) differently for 1 and 8 seeds and PPO amplifies the rounding
    (seed 4 of this run diverges by update 35 when widths differ); in batches of a fixed
    width, seed 4 trained among 8 seeds equals seed 4 trained alone or elsewhere in a batch."""
    config = setting_config("ppo", "cartpole", total_steps=256 * 60)
    train = make_train(config)
    among_eight = run_seeds(train, list(range(8)), seed_batch=2).outputs
    alone = run_seeds(train, [4], seed_batch=2).outputs
    second = run_seeds(train, [9, 4, 1], seed_batch=2).outputs
    for (name, x), (_, y), (_, z) in zip(named_leaves(among_eight), named_leaves(alone), named_leaves(second)):
        np.testing.assert_array_equal(x[4], y[0], err_msg=name)
        np.testing.assert_array_equal(x[4], z[1], err_msg=name)
    assert among_eight["final_value_loss"][4] != among_eight["final_value_loss"][5]


@struct.dataclass
class _PointParams(EnvParams):
    max_steps: int = struct.field(pytree_node=False, default=1)


@struct.dataclass
class _PointState:
    target: jax.Array
    time: jax.Array


class _PointTarget(Environment):
    """A one-step continuous bandit: observe a target in [-1, 1], reward -(a - target)^2."""

    name = "PointTarget"

    @property
    def default_params(self) -> _PointParams:
        return _PointParams()

    def reset(self, key, params):
        target = jax.random.uniform(key, (), minval=-1.0, maxval=1.0)
        return jnp.stack([target]), _PointState(target, jnp.zeros((), jnp.int32))

    def step(self, key, state, action, params):
        reward = -((action[0] - state.target) ** 2)
        done = jnp.ones((), bool)
        return jnp.stack([state.target]), _PointState(state.target, state.time + 1), reward, done, ~done, {}

    def observation_space(self, params):
        return Box(-1.0, 1.0, (1,))

    def action_space(self, params):
        return Box(-2.0, 2.0, (1,))


registry.register("PointTarget-test", _PointTarget, overwrite=True)


@pytest.mark.slow  # the soap-mujoco smoke preset trains Gaussian PPO
@pytest.mark.parametrize("algorithm", ["ppo", "soap"])
def test_gaussian_actions_learn_a_continuous_bandit(algorithm):
    config = TrainConfig(algorithm=algorithm, env="PointTarget-test", total_steps=6400, n_steps=64,
                         batch_size=64, n_epochs=10, gae_lambda=1.0, learning_rate=1e-3, eval_envs=64)
    out = jax.tree.map(np.asarray, jax.jit(jax.vmap(make_train(config)))(jax.vmap(jax.random.key)(np.arange(2))))
    # a N(0, 1) policy scores E[-(a - t)^2] = -(1 + 1/3); the greedy mean should track the target
    assert np.all(out["curve_return"][:, 0] < -0.8), out["curve_return"][:, 0]
    assert np.all(out["return"] > -0.8), out["return"]
    assert np.all(out["greedy_return"] > -0.3), out["greedy_return"]


class _ScaledPointTarget(_PointTarget):
    """The bandit with the target observed as 1000 + 500 * target: tanh features saturate unnormalised."""

    name = "ScaledPointTarget"

    def reset(self, key, params):
        obs, state = super().reset(key, params)
        return 1000.0 + 500.0 * obs, state

    def step(self, key, state, action, params):
        obs, *rest = super().step(key, state, action, params)
        return (1000.0 + 500.0 * obs, *rest)

    def observation_space(self, params):
        return Box(500.0, 1500.0, (1,))


registry.register("ScaledPointTarget-test", _ScaledPointTarget, overwrite=True)


@pytest.mark.slow
def test_observation_normalisation_in_training_and_frozen_in_evaluation():
    """With normalize_obs the running statistics are part of the training state, pooled over
    the run's envs; the greedy evaluation reuses them frozen, so it scores as training does
    (evaluating on raw 1000 + 500 t observations would aim the mean far off the target)."""
    base = dict(algorithm="ppo", env="ScaledPointTarget-test", total_steps=6400, n_envs=4, n_steps=16,
                batch_size=64, n_epochs=10, gae_lambda=1.0, learning_rate=1e-3, eval_envs=64)
    keys = jax.vmap(jax.random.key)(np.arange(2))
    runs = {}
    for normalize in (False, True):
        config = TrainConfig(normalize_obs=normalize, **base).validate()
        runs[normalize] = jax.tree.map(np.asarray, jax.jit(jax.vmap(make_train(config)))(keys))
    assert np.all(runs[True]["return"] > -0.8), runs[True]["return"]
    assert np.all(runs[True]["greedy_return"] > -0.3), runs[True]["greedy_return"]
    assert np.all(runs[True]["greedy_return"] > runs[False]["greedy_return"] + 0.1), (
        runs[True]["greedy_return"], runs[False]["greedy_return"])


def test_mujoco_settings_are_rl_zoo_defaults_with_normalisation():
    c = setting_config("soap", "hopper")
    assert (c.env, c.total_steps, c.n_envs, c.n_steps, c.batch_size, c.n_epochs) == ("Hopper-v5", 1_000_000, 1, 2048, 64, 10)
    assert (c.gamma, c.gae_lambda, c.learning_rate, c.clip_range, c.ent_coef) == (0.99, 0.95, 3e-4, 0.2, 0.0)
    assert c.normalize_obs and not setting_config("ppo", "cartpole").normalize_obs
    # PPO-LSTM's tuned CartPole entry (sb3-contrib, the authors' ppo_lstm.yml) has normalize: true
    lstm = setting_config("ppo-lstm", "cartpole")
    assert lstm.normalize_obs and lstm.normalize_reward and not setting_config("soap", "cartpole").normalize_reward
    for algorithm in ("ppo", "ppoc", "soap", "ppoem", "ppo-lstm", "dac"):  # every agent has a valid config
        assert setting_config(algorithm, "reacher").validate().rollout_size == 2048
    env, params = registry.make(c.env)
    assert type(env).__name__ == "Hopper" and params.max_steps == 1000
