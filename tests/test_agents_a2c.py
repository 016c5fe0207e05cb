"""A2C (SB3's ``A2C``, Mnih et al. 2016) on the shared core, and the CNN policy (SB3's
CnnPolicy with NatureCNN) that PPO and A2C train on Maze3D's RGB-D frames."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import named_leaves
from envs import registry
from jaxplan.agents import algorithm_config, get_algorithm, make_train, setting_config
from jaxplan.agents import networks as nn
from jaxplan.agents.a2c import A2C
from jaxplan.agents.config import ALGORITHM_DEFAULTS, TrainConfig
from jaxplan.agents.core import optimizer
from jaxplan.agents.ppo import PPO, features, policy_dist, state_value
from jaxplan.errors import ConfigError


def _run(config: TrainConfig, seeds) -> dict[str, np.ndarray]:
    keys = jax.vmap(jax.random.key)(np.asarray(seeds))
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(make_train(config)))(keys))


# --- the algorithm -----------------------------------------------------------------------

def test_a2c_config_is_sb3s_defaults():
    c = algorithm_config("a2c", env="CartPole-v1")
    assert (c.n_steps, c.gamma, c.gae_lambda, c.ent_coef, c.vf_coef, c.max_grad_norm) == (5, 0.99, 1.0, 0.0, 0.5, 0.5)
    assert (c.learning_rate, c.optimizer, c.rmsprop_alpha, c.rmsprop_eps) == (7e-4, "rmsprop", 0.99, 1e-5)
    assert not c.normalize_advantage and not c.anneal_lr
    assert algorithm_config("ppo") == TrainConfig().validate()  # PPO keeps TrainConfig's defaults
    # a setting gives the environment, envs and budget; the hyperparameters stay A2C's
    cp = setting_config("a2c", "cartpole")
    assert (cp.env, cp.n_envs, cp.total_steps) == ("CartPole-v1", 8, 100_000)
    assert all(getattr(cp, k) == v for k, v in ALGORITHM_DEFAULTS["a2c"].items())
    # one step on the whole rollout: no batch_size constraint
    algorithm_config("a2c", n_envs=16, n_steps=20, batch_size=256)
    assert not get_algorithm("a2c").minibatches


def _np_mlp(layers, x):
    for p in layers:
        x = np.tanh(x @ np.asarray(p["w"]) + np.asarray(p["b"]))
    return x


@pytest.mark.parametrize("normalize_advantage", [False, True])
def test_a2c_loss_equals_a_direct_computation(normalize_advantage):
    """-mean(log pi(a|s) A) + vf_coef mean (R - V)^2 - ent_coef mean H, in NumPy from the
    parameters (2 x 64 tanh MLPs, linear heads), on a hand-made batch of 6 steps."""
    spec = nn.ActionSpec(True, 3)
    config = algorithm_config("a2c", ent_coef=0.01, vf_coef=0.25, normalize_advantage=normalize_advantage)
    params = A2C().init_params(jax.random.key(0), 4, spec, config)
    # a head far from SB3's near-uniform init (gain 0.01), so log pi varies over actions
    params["head"]["dense"]["w"] = jax.random.normal(jax.random.key(1), params["head"]["dense"]["w"].shape)
    obs = np.array([[0.1, -0.2, 0.3, 0.0], [1.0, 0.5, -0.5, 2.0], [0.0, 0.0, 0.0, 0.0],
                    [-1.0, 0.3, 0.2, -0.1], [0.4, 0.4, -0.4, 0.4], [2.0, -1.0, 0.0, 1.0]], np.float32)
    action = np.array([0, 2, 1, 1, 0, 2], np.int32)
    adv = np.array([1.0, -0.5, 0.25, 2.0, -1.5, 0.0], np.float32)
    ret = np.array([0.5, 1.0, -1.0, 2.0, 0.0, 0.3], np.float32)
    batch = {"obs": jnp.asarray(obs), "action": jnp.asarray(action), "adv": jnp.asarray(adv), "ret": jnp.asarray(ret)}
    loss, info = A2C().loss(params, batch, config, spec, clip=jnp.float32(0.2))

    logits = _np_mlp(params["pi"], obs) @ np.asarray(params["head"]["dense"]["w"]) + np.asarray(params["head"]["dense"]["b"])
    logits = logits.astype(np.float64)
    logp_all = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    logp = logp_all[np.arange(6), action]
    value = (_np_mlp(params["vf"], obs) @ np.asarray(params["value"]["w"]) + np.asarray(params["value"]["b"]))[:, 0]
    a = (adv - adv.mean()) / (adv.std(ddof=1) + 1e-8) if normalize_advantage else adv
    policy_loss = -np.mean(logp * a)  # no ratio, no clipping
    value_loss = np.mean((ret - value) ** 2)
    ent = np.mean(-(np.exp(logp_all) * logp_all).sum(-1))
    np.testing.assert_allclose(info["policy_loss"], policy_loss, rtol=1e-5)
    np.testing.assert_allclose(info["value_loss"], value_loss, rtol=1e-5)
    np.testing.assert_allclose(info["entropy"], ent, rtol=1e-5)
    np.testing.assert_allclose(loss, policy_loss + 0.25 * value_loss - 0.01 * ent, rtol=1e-5)


def test_rmsprop_steps_as_torch_with_gradient_clipping():
    """SB3's A2C step: clip_grad_norm_(max_grad_norm), then torch.optim.RMSprop(alpha 0.99,
    eps 1e-5) from zero square averages; core.optimizer scaled by -lr takes the same steps."""
    torch = pytest.importorskip("torch")
    config = algorithm_config("a2c", max_grad_norm=0.5)
    lr = 7e-4
    rng = np.random.default_rng(0)
    grads = [rng.normal(size=(5,)).astype(np.float32) * s for s in (1.0, 0.01, 3.0, 0.1)]  # clipped and not
    p0 = rng.normal(size=(5,)).astype(np.float32)

    tp = torch.nn.Parameter(torch.tensor(p0))
    opt = torch.optim.RMSprop([tp], lr=lr, alpha=0.99, eps=1e-5, weight_decay=0)
    tx = optimizer(config)
    p, state = jnp.asarray(p0), tx.init(jnp.asarray(p0))
    for g in grads:
        tp.grad = torch.tensor(g)
        torch.nn.utils.clip_grad_norm_([tp], 0.5)
        opt.step()
        updates, state = tx.update(jnp.asarray(g), state, p)
        p = p - lr * updates
        np.testing.assert_allclose(np.asarray(p), tp.detach().numpy(), rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_a2c_same_seed_same_numbers_and_one_step_on_the_whole_rollout():
    config = setting_config("a2c", "corridor-3", total_steps=640)
    a, b = _run(config, [3, 3, 4]), _run(config, [3, 3, 4])
    for (name, x), (_, y) in zip(named_leaves(a), named_leaves(b)):
        np.testing.assert_array_equal(x, y, err_msg=name)
        assert np.all(np.isfinite(x)), name
        np.testing.assert_array_equal(x[0], x[1], err_msg=name)  # same key
    assert a["final_value_loss"][0] != a["final_value_loss"][2]  # another seed
    assert a["curve_steps"][0, -1] == 640  # 128 rollouts of 5 steps
    # minibatch settings do not apply: the one step per rollout is on the whole batch
    c = _run(config.replace(n_epochs=4, batch_size=1), [3, 3, 4])
    for (name, x), (_, y) in zip(named_leaves(c), named_leaves(a)):
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_a2c_learns_cartpole():
    """SB3's A2C defaults on CartPole-v1 (rl-zoo's entry: 8 envs), 20k steps: the mean of
    the last 100 training episodes passes 75, over three times a random policy's 22
    (test_agents_core checks that baseline against Gymnasium)."""
    out = _run(setting_config("a2c", "cartpole", total_steps=20_000, eval_envs=8), [0, 1])
    assert np.all(out["return"] >= 75), out["return"]
    assert np.all(out["curve_return"][:, -1] > 2 * out["curve_return"][:, 1]), out["curve_return"]


# --- the CNN policy ----------------------------------------------------------------------

def test_nature_cnn_matches_torch():
    """NatureCNN (conv 8x8/4 32, 4x4/2 64, 3x3/1 64, valid, ReLU, Linear 512, ReLU) against
    torch's Conv2d / Linear with the same weights (HWIO -> OIHW; NHWC flattening)."""
    torch = pytest.importorskip("torch")
    p = jax.jit(nn.nature_cnn_init, static_argnums=1)(jax.random.key(0), (36, 48, 4))
    assert [c["w"].shape for c in p["convs"]] == [(8, 8, 4, 32), (4, 4, 32, 64), (3, 3, 64, 64)]
    assert p["dense"]["w"].shape == (1 * 2 * 64, 512)  # 36 x 48 -> 8 x 11 -> 3 x 4 -> 1 x 2
    p = jax.tree.map(lambda x: x + 0.01 * jax.random.normal(jax.random.key(1), x.shape), p)  # nonzero biases
    x = jax.random.uniform(jax.random.key(2), (2, 3, 36, 48, 4))
    y = np.asarray(nn.nature_cnn(p, x))
    assert y.shape == (2, 3, 512)

    t = torch.tensor(np.asarray(x).reshape(6, 36, 48, 4)).permute(0, 3, 1, 2)
    for layer, (_, _, stride) in zip(p["convs"], nn.NATURE_CNN):
        w = torch.tensor(np.asarray(layer["w"])).permute(3, 2, 0, 1)
        t = torch.relu(torch.nn.functional.conv2d(t, w, torch.tensor(np.asarray(layer["b"])), stride=stride))
    t = t.permute(0, 2, 3, 1).reshape(6, -1)
    t = torch.relu(t @ torch.tensor(np.asarray(p["dense"]["w"])) + torch.tensor(np.asarray(p["dense"]["b"])))
    np.testing.assert_allclose(y.reshape(6, 512), t.numpy(), rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_cnn_policy_on_a_batch_of_maze3d_observations():
    """The CNN reads RGB / 255 and depth / its bound stacked (60 x 80 x 4; the pose is not
    read); one NatureCNN is shared by the policy and the value heads, as SB3's CnnPolicy."""
    env, env_params = registry.make("Maze3D-v0", num_levels=4, success_on_near=True)
    space = env.observation_space(env_params)
    obs, _ = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(jax.random.key(0), 4), env_params)
    preprocess, shape = nn.observation_input(space, "cnn")
    assert shape == (60, 80, 4)
    images = jax.vmap(preprocess)(obs)
    assert images.shape == (4, 60, 80, 4) and images.dtype == jnp.float32
    np.testing.assert_allclose(images[..., :3], np.asarray(obs["rgb"], np.float32) / 255.0, rtol=1e-6)
    np.testing.assert_allclose(images[..., 3], np.asarray(obs["depth"]) / float(space.spaces["depth"].high), rtol=1e-6)
    assert 0.0 <= float(images.min()) and float(images.max()) <= 1.0

    spec = nn.ActionSpec.from_space(env.action_space(env_params))
    config = algorithm_config("a2c", env="Maze3D-v0", network="cnn")
    params = jax.jit(lambda k: A2C().init_params(k, shape, spec, config))(jax.random.key(1))
    assert set(params) == {"cnn", "head", "value"}  # no separate pi / vf torsos
    assert params["cnn"]["dense"]["w"].shape == (4 * 6 * 64, 512)
    assert params["head"]["dense"]["w"].shape == (512, 5) and params["value"]["w"].shape == (512, 1)
    ppo = jax.eval_shape(lambda k: PPO().init_params(k, shape, spec, config.replace(algorithm="ppo")), jax.random.key(1))
    assert jax.tree.map(jnp.shape, ppo) == jax.tree.map(jnp.shape, params)  # the same policy

    x = features(params, images)
    assert x.shape == (4, 512)
    assert policy_dist(params, x, spec).shape == (4, 1, 5) and state_value(params, x).shape == (4,)
    action, _, record = jax.jit(jax.vmap(lambda o, k: A2C().act(params, (), o, k, config, spec, False)))(
        images, jax.random.split(jax.random.key(2), 4))
    assert action.shape == (4,) and record["value"].shape == (4,) and record["logp"].shape == (4,)
    # both heads train the shared CNN
    for out in (lambda p: policy_dist(p, features(p, images), spec).sum(),
                lambda p: state_value(p, features(p, images)).sum()):
        g = jax.jit(jax.grad(out))(params)["cnn"]["convs"][0]["w"]
        assert float(jnp.abs(g).max()) > 0


@pytest.mark.slow
def test_network_options_are_validated():
    with pytest.raises(ConfigError, match="network 'cnn' is for ppo, a2c"):
        setting_config("soap", "corridor-3", network="cnn")
    with pytest.raises(ConfigError, match="unknown network"):
        algorithm_config("ppo", network="resnet")
    with pytest.raises(ConfigError, match="normalize_obs"):
        algorithm_config("ppo", network="cnn", normalize_obs=True)
    with pytest.raises(ConfigError, match="unknown optimizer"):
        algorithm_config("a2c", optimizer="sgd")
    env, env_params = registry.make("Maze3D-v0", num_levels=4)
    with pytest.raises(ConfigError, match="use network 'cnn'"):
        nn.observation_input(env.observation_space(env_params), "mlp")
    env, env_params = registry.make("CartPole-v1")
    with pytest.raises(ConfigError, match="needs image observations"):
        nn.observation_input(env.observation_space(env_params), "cnn")
    with pytest.raises(ConfigError, match="at least 36 x 36"):
        nn.nature_cnn_init(jax.random.key(0), (30, 40, 4))


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["ppo", "a2c"])
def test_cnn_agents_train_on_maze3d_end_to_end(algorithm):
    """A few updates on 3 x 3 Maze3D (success when near the box, 48 x 36 frames) under
    jit(vmap): finite metrics and losses; the same seed gives the same numbers."""
    env_kwargs = (("num_levels", 8), ("success_on_near", True), ("width", 48), ("height", 36))
    minibatches = dict(batch_size=8, n_epochs=2) if algorithm == "ppo" else {}
    config = algorithm_config(algorithm, env="Maze3D-v0", env_kwargs=env_kwargs, network="cnn", n_envs=2,
                              n_steps=8, total_steps=32, eval_envs=2, eval_steps=10, **minibatches)
    keys = jax.vmap(jax.random.key)(np.array([0, 0, 1]))
    run = jax.jit(jax.vmap(make_train(config)))
    a, b = jax.tree.map(np.asarray, run(keys)), jax.tree.map(np.asarray, run(keys))
    for name in ("final_policy_loss", "final_value_loss", "final_entropy", "greedy_return", "episodes"):
        assert np.all(np.isfinite(a[name])), (name, a[name])
    assert np.all((0.0 <= a["greedy_return"]) & (a["greedy_return"] <= 1.0))
    assert np.all(a["final_value_loss"] > 0.0) and np.all(a["final_entropy"] > 1.0)  # 5 actions: log 5 = 1.61
    for (name, x), (_, y) in zip(named_leaves(a), named_leaves(b)):
        np.testing.assert_array_equal(x, y, err_msg=name)
        np.testing.assert_array_equal(x[0], x[1], err_msg=name)
    assert a["final_value_loss"][0] != a["final_value_loss"][2]
