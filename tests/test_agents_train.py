"""Whole trainings: reproducibility, and the Gaussian (continuous-action) path end to end."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs import registry
from envs.core import EnvParams, Environment
from envs.spaces import Box
from jaxplan.agents import TrainConfig, make_train, setting_config



def test_same_seed_same_numbers_and_seeds_differ():
    config = setting_config("ppo", "corridor-3", total_steps=640)
    run = jax.jit(jax.vmap(make_train(config)))
    keys = jax.vmap(jax.random.key)(np.array([3, 3, 4]))
    a = jax.tree.map(np.asarray, run(keys))
    b = jax.tree.map(np.asarray, run(keys))
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        assert np.all(np.isfinite(a[name])), name
    np.testing.assert_array_equal(a["final_value_loss"][0], a["final_value_loss"][1])  # same key
    assert a["final_value_loss"][0] != a["final_value_loss"][2]  # another seed
    assert a["curve_steps"][0, -1] == 640 and a["curve_return"].shape == (3, 10)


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


@pytest.mark.parametrize("algorithm", ["ppo", "soap"])
def test_gaussian_actions_learn_a_continuous_bandit(algorithm):
    config = TrainConfig(algorithm=algorithm, env="PointTarget-test", total_steps=6400, n_steps=64,
                         batch_size=64, n_epochs=10, gae_lambda=1.0, learning_rate=1e-3, eval_envs=64)
    out = jax.tree.map(np.asarray, jax.jit(jax.vmap(make_train(config)))(jax.vmap(jax.random.key)(np.arange(2))))
    # a N(0, 1) policy scores E[-(a - t)^2] = -(1 + 1/3); the greedy mean should track the target
    assert np.all(out["curve_return"][:, 0] < -0.8), out["curve_return"][:, 0]
    assert np.all(out["return"] > -0.8), out["return"]
    assert np.all(out["greedy_return"] > -0.3), out["greedy_return"]
