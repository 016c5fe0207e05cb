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
from jaxplan.agents import TrainConfig, get_algorithm, make_train, setting_config
from jaxplan.agents import networks as nn
from jaxplan.agents.config import MUJOCO_HYPERPARAMETERS, MUJOCO_TASKS
from jaxplan.errors import ConfigError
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


def test_mujoco_settings_are_rl_zoo_tuned_entries():
    ant = setting_config("soap", "ant")  # rl-zoo's Ant entry is SB3's PPO defaults
    assert (ant.env, ant.total_steps, ant.n_envs, ant.n_steps, ant.batch_size, ant.n_epochs) == ("Ant-v5", 1_000_000, 1, 2048, 64, 10)
    assert (ant.gamma, ant.gae_lambda, ant.learning_rate, ant.clip_range, ant.ent_coef, ant.vf_coef,
            ant.max_grad_norm) == (0.99, 0.95, 3e-4, 0.2, 0.0, 0.5, 0.5)
    assert (ant.hidden, ant.activation, ant.ortho_init, ant.log_std_init) == ((64, 64), "tanh", True, 0.0)
    assert setting_config("ppo", "swimmer").gamma == 0.9999
    c = setting_config("soap", "hopper")
    assert (c.env, c.n_steps, c.batch_size, c.n_epochs, c.gamma, c.gae_lambda, c.clip_range) == (
        "Hopper-v5", 512, 32, 5, 0.999, 0.99, 0.2)
    assert (c.learning_rate, c.ent_coef, c.vf_coef, c.max_grad_norm) == (9.80828e-5, 0.00229519, 0.835671, 0.7)
    assert (c.hidden, c.activation, c.ortho_init, c.log_std_init) == ((256, 256), "relu", False, -2.0)
    walker = setting_config("dac", "walker2d")  # tuned hyperparameters on the default network
    assert (walker.n_steps, walker.n_epochs, walker.clip_range, walker.hidden, walker.activation) == (512, 20, 0.1, (64, 64), "tanh")
    lstm = setting_config("ppo-lstm", "halfcheetah")  # the entry's hyperparameters, its own network
    assert (lstm.n_steps, lstm.n_epochs, lstm.learning_rate) == (512, 20, 2.0633e-5)
    assert (lstm.hidden, lstm.activation, lstm.ortho_init, lstm.log_std_init) == ((64, 64), "tanh", True, 0.0)
    for task in MUJOCO_TASKS:  # every agent has a valid config on every task, normalize: true
        for algorithm in ("ppo", "ppoc", "soap", "ppoem", "ppo-lstm", "dac"):
            t = setting_config(algorithm, task).validate()
            assert t.normalize_obs and t.normalize_reward and t.total_steps == 1_000_000
            assert t.rollout_size == MUJOCO_HYPERPARAMETERS[task].get("n_steps", 2048)
    assert not setting_config("ppo", "cartpole").normalize_obs
    # PPO-LSTM's tuned CartPole entry (sb3-contrib, the authors' ppo_lstm.yml) has normalize: true
    lstm = setting_config("ppo-lstm", "cartpole")
    assert lstm.normalize_obs and lstm.normalize_reward and not setting_config("soap", "cartpole").normalize_reward
    env, params = registry.make(c.env)
    assert type(env).__name__ == "Hopper" and params.max_steps == 1000


# The agents whose MLPs take the policy options, with their variant (PPO-LSTM's network is its own).
MLP_AGENTS = [("ppo", "default"), ("a2c", "default"), ("ppoc", "default"), ("ppoc", "authors"),
              ("soap", "default"), ("ppoem", "default"), ("dac", "default")]
# make test trains three of them (one per forward helper: ppo, ppoc, soap); make test-all all
ACTIVATION_AGENTS = [a if a[0] in ("ppo", "soap") or a == ("ppoc", "default") else pytest.param(*a, marks=pytest.mark.slow)
                     for a in MLP_AGENTS]


def _tanh_is_not_called(x):
    raise AssertionError("an MLP ran tanh where the config says relu")


@pytest.mark.parametrize("algorithm,variant", ACTIVATION_AGENTS)
def test_every_agent_runs_its_mlps_with_the_configured_activation(algorithm, variant, monkeypatch):
    """A training whose config says relu traces, acting, valuing and in the loss, without
    one call of tanh through an MLP; the same training with tanh does call it. Tracing
    (``jax.eval_shape``) runs every Python call of the network, so it decides this without
    compiling the training."""
    monkeypatch.setitem(nn.ACTIVATIONS, "tanh", _tanh_is_not_called)
    config = TrainConfig(algorithm=algorithm, variant=variant, env="PointTarget-test", total_steps=64, n_steps=32,
                         batch_size=32, n_epochs=1, hidden=(8, 8), activation="relu", eval_envs=2)
    out = jax.eval_shape(make_train(config), jax.random.key(0))
    assert out["final_value_loss"].shape == ()
    with pytest.raises(AssertionError, match="ran tanh"):
        jax.eval_shape(make_train(config.replace(activation="tanh")), jax.random.key(0))


def _dense_layers(tree, path=""):
    """(path, layer) of every {"w", "b"} dense layer in a parameter tree."""
    if isinstance(tree, dict) and set(tree) == {"w", "b"}:
        yield path, tree
    elif isinstance(tree, dict):
        for k, v in tree.items():
            yield from _dense_layers(v, f"{path}/{k}")
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from _dense_layers(v, f"{path}/{i}")


@pytest.mark.parametrize("algorithm,variant", MLP_AGENTS)
def test_orthogonal_init_off_is_pytorchs_default_and_log_std_starts_at_its_option(algorithm, variant):
    spec = nn.ActionSpec(False, 3, (-1.0,) * 3, (1.0,) * 3)
    base = TrainConfig(algorithm=algorithm, variant=variant, hidden=(48, 48))
    algo = get_algorithm(algorithm, variant)
    ortho = algo.init_params(jax.random.key(1), 20, spec, base)
    torch = algo.init_params(jax.random.key(1), 20, spec, base.replace(ortho_init=False, log_std_init=-2.0))
    for (path, o), (_, t) in zip(_dense_layers(ortho), _dense_layers(torch)):
        w, b, fan_in = np.asarray(t["w"]), np.asarray(t["b"]), t["w"].shape[0]
        bound = 1 / np.sqrt(fan_in)  # torch.nn.Linear: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), weights and bias
        assert np.abs(w).max() <= bound and np.abs(b).max() <= bound and np.any(b != 0), path
        assert w.std() == pytest.approx(bound / np.sqrt(3), rel=0.25), path
        assert np.all(np.asarray(o["b"]) == 0), path  # SB3's orthogonal init zeroes the biases
        wo = np.asarray(o["w"])
        gram = wo.T @ wo if wo.shape[0] >= wo.shape[1] else wo @ wo.T
        gain2 = gram[0, 0]
        np.testing.assert_allclose(gram, gain2 * np.eye(len(gram)), atol=1e-4 + 1e-3 * gain2, err_msg=path)
    assert sum(1 for _ in _dense_layers(torch)) >= 5
    np.testing.assert_array_equal(np.asarray(torch["head"]["log_std"]), -2.0)
    np.testing.assert_array_equal(np.asarray(ortho["head"]["log_std"]), 0.0)


def test_policy_options_are_refused_where_they_do_not_apply():
    with pytest.raises(ConfigError, match="ppo-lstm's network is its own"):
        TrainConfig(algorithm="ppo-lstm", activation="relu").validate()
    with pytest.raises(ConfigError, match="NatureCNN"):
        TrainConfig(network="cnn", ortho_init=False).validate()
    with pytest.raises(ConfigError, match="allowed: tanh, relu"):
        TrainConfig(activation="gelu").validate()
