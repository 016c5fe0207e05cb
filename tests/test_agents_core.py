"""The shared PPO core's pure pieces: GAE, normalisation, schedules, episode statistics,
minibatching, initialisation, distributions, configuration and suite options."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import stats

from jaxplan.agents import networks as nn
from jaxplan.agents.config import TrainConfig, setting_config
from jaxplan.agents.core import (
    EpisodeBuffer,
    _minibatches,
    gae,
    normalize,
    ppo_clip_objective,
    progress_remaining,
)
from jaxplan.agents.suite import training_config
from jaxplan.errors import ConfigError

_gae = jax.jit(gae)


def _loop_gae(r, v, nv, term, done, gamma, lam):
    adv = np.zeros_like(v)
    nxt = np.zeros_like(v[0])
    for t in reversed(range(len(r))):
        delta = r[t] + gamma * (1 - term[t]) * nv[t] - v[t]
        nxt = delta + gamma * lam * (1 - done[t]) * nxt
        adv[t] = nxt
    return adv


@settings(max_examples=30, deadline=None)
@given(st.sampled_from([(1, 1), (9, 3)]), st.floats(0.5, 1.0), st.floats(0.0, 1.0), st.integers(0, 2**31 - 1))
def test_gae_equals_a_direct_python_loop(shape, gamma, lam, seed):
    rng = np.random.default_rng(seed)
    r, v, nv = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
    done = rng.random(shape) < 0.3
    term = done & (rng.random(shape) < 0.5)
    adv, ret = _gae(r, v, nv, term, done, gamma, lam)
    expected = _loop_gae(r, v, nv, term, done, gamma, lam)
    np.testing.assert_allclose(adv, expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ret, expected + v, rtol=1e-4, atol=1e-5)


def test_gae_bootstraps_truncation_but_not_termination():
    v = np.zeros((1, 1), np.float32)
    nv = np.full((1, 1), 10.0, np.float32)
    r = np.ones((1, 1), np.float32)
    trunc_adv, _ = _gae(r, v, nv, np.zeros((1, 1), bool), np.ones((1, 1), bool), 0.9, 0.95)
    term_adv, _ = _gae(r, v, nv, np.ones((1, 1), bool), np.ones((1, 1), bool), 0.9, 0.95)
    assert float(trunc_adv[0, 0]) == pytest.approx(1 + 0.9 * 10)
    assert float(term_adv[0, 0]) == pytest.approx(1.0)


def test_gae_broadcasts_over_trailing_value_axes():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(5, 2)).astype(np.float32)
    v, nv = rng.normal(size=(2, 5, 2, 3)).astype(np.float32)
    done = rng.random((5, 2)) < 0.4
    adv, _ = _gae(r, v, nv, done, done, 0.99, 0.9)
    for k in range(3):
        np.testing.assert_allclose(adv[..., k], _loop_gae(r, v[..., k], nv[..., k], done, done, 0.99, 0.9),
                                   rtol=1e-4, atol=1e-5)


def test_normalize_uses_unbiased_std_like_torch():
    x = jnp.asarray([1.0, 2.0, 4.0, 7.0])
    np.testing.assert_allclose(normalize(x), (np.asarray(x) - 3.5) / (np.std(np.asarray(x), ddof=1) + 1e-8), rtol=1e-6)


def test_ppo_clip_objective():
    adv = jnp.asarray([1.0, 1.0, -1.0, -1.0])
    ratio = jnp.asarray([1.5, 0.5, 1.5, 0.5])
    np.testing.assert_allclose(ppo_clip_objective(ratio, adv, 0.2), [1.2, 0.5, -1.5, -0.8], rtol=1e-6)
    grad = jax.grad(lambda r: ppo_clip_objective(r, adv, 0.2).sum())(ratio)
    np.testing.assert_allclose(grad, [0.0, 1.0, -1.0, 0.0])  # no gradient outside the trust region


def test_progress_remaining_follows_sb3():
    config = setting_config("ppo", "cartpole")  # 1e5 steps, 256 per rollout -> 391 rollouts
    assert config.n_updates == 391
    p = np.asarray(progress_remaining(jnp.arange(config.n_updates), config))
    assert p[0] == pytest.approx(1 - 256 / 1e5)
    assert p[-1] == 0.0 and np.all(np.diff(p) <= 0)


def test_episode_buffer_keeps_the_last_window_in_env_order():
    buf = EpisodeBuffer.create(4)
    assert math.isnan(float(buf.mean()))
    buf = buf.add(jnp.asarray([True, False, True]), jnp.asarray([1.0, 99.0, 2.0]))
    assert int(buf.count) == 2 and float(buf.mean()) == pytest.approx(1.5)
    buf = buf.add(jnp.asarray([True, True, True]), jnp.asarray([3.0, 4.0, 5.0]))
    assert int(buf.count) == 5
    # the ring now holds the last four: 2, 3, 4, 5
    assert float(buf.mean()) == pytest.approx(3.5)
    assert sorted(np.asarray(buf.returns).tolist()) == [2.0, 3.0, 4.0, 5.0]


def test_minibatches_are_a_permutation_and_sequences_keep_time_order():
    config = TrainConfig(n_envs=4, n_steps=6, batch_size=12)
    batch = {"x": jnp.arange(24).reshape(6, 4), "y": jnp.arange(24).reshape(6, 4) * 10}
    flat = _minibatches(batch, jax.random.key(0), config, sequences=False)
    assert flat["x"].shape == (2, 12)
    assert sorted(np.asarray(flat["x"]).ravel().tolist()) == list(range(24))
    np.testing.assert_array_equal(flat["y"], flat["x"] * 10)  # fields stay aligned
    seq = _minibatches(batch, jax.random.key(0), config, sequences=True)
    assert seq["x"].shape == (2, 6, 2)  # (minibatch, time, envs)
    x = np.asarray(seq["x"])
    np.testing.assert_array_equal(np.diff(x, axis=1), 4)  # consecutive steps of one env
    assert sorted(x[:, 0].ravel().tolist()) == [0, 1, 2, 3]
    # one env, more minibatches than envs: chunks of the rollout, shuffled, time order kept
    config = TrainConfig(n_envs=1, n_steps=12, batch_size=3)
    batch = {"x": jnp.arange(12).reshape(12, 1), "y": jnp.arange(12).reshape(12, 1) * 10}
    chunks = _minibatches(batch, jax.random.key(0), config, sequences=True)
    assert chunks["x"].shape == (4, 3, 1)  # (minibatch, time, envs)
    x = np.asarray(chunks["x"])[..., 0]
    np.testing.assert_array_equal(np.diff(x, axis=1), 1)
    assert sorted(x[:, 0].tolist()) == [0, 3, 6, 9] and x[:, 0].tolist() != [0, 3, 6, 9]
    np.testing.assert_array_equal(chunks["y"], chunks["x"] * 10)
    from jaxplan.errors import ConfigError

    TrainConfig(algorithm="ppo-lstm", n_envs=1, n_steps=12, batch_size=3).validate()
    with pytest.raises(ConfigError, match="ppo-lstm trains on sequences"):  # 3 minibatches over 2 envs
        TrainConfig(algorithm="ppo-lstm", n_envs=2, n_steps=3, batch_size=2).validate()


_orthogonal = jax.jit(nn.orthogonal, static_argnums=(1, 2, 3))


@pytest.mark.slow
def test_orthogonal_init_is_orthonormal_and_haar():
    for n_in, n_out in [(5, 64), (64, 64), (64, 3)]:
        w = np.asarray(_orthogonal(jax.random.key(n_in), n_in, n_out, 2.0))
        gram = w.T @ w if n_in >= n_out else w @ w.T
        np.testing.assert_allclose(gram, 4.0 * np.eye(min(n_in, n_out)), atol=1e-4)
    # Haar: an entry of a random orthogonal n x n matrix has mean 0 and variance 1/n.
    keys = jax.random.split(jax.random.key(0), 200)
    rows = jax.jit(jax.vmap(lambda k: nn.orthogonal(k, 16, 16)[0]))(keys)
    entries = np.asarray(rows).ravel()
    assert abs(entries.mean()) < 0.02 and entries.var() == pytest.approx(1 / 16, rel=0.15)


def test_distributions_match_scipy():
    spec = nn.ActionSpec(False, 3, (-1.0,) * 3, (1.0,) * 3)
    p = nn.head_init(jax.random.key(0), 4, spec, 2)
    p["log_std"] = jnp.asarray([[0.1, -0.3, 0.5], [0.0, 0.2, -1.0]])
    mean = jnp.asarray([[0.5, -0.2, 0.1], [1.0, 0.0, -0.5]])
    a = jnp.asarray([0.3, 0.1, -0.4])
    lp = np.asarray(nn.log_prob(p, mean, a, spec))
    for h in range(2):
        ref = stats.norm(np.asarray(mean[h]), np.exp(np.asarray(p["log_std"][h]))).logpdf(np.asarray(a)).sum()
        assert lp[h] == pytest.approx(ref, rel=1e-5)
        ent = stats.norm(0, np.exp(np.asarray(p["log_std"][h]))).entropy().sum()
        assert float(nn.entropy(p, mean, spec)[h]) == pytest.approx(ent, rel=1e-5)
    np.testing.assert_allclose(spec.to_env(jnp.asarray([2.0, -3.0, 0.5])), [1.0, -1.0, 0.5])
    dspec = nn.ActionSpec(True, 3)
    logits = jnp.asarray([[0.0, 1.0, 2.0]])
    ref = np.log(np.exp([0, 1, 2]) / np.exp([0, 1, 2]).sum())
    assert float(nn.log_prob({}, logits, jnp.int32(2), dspec)[0]) == pytest.approx(ref[2], rel=1e-6)
    assert float(nn.entropy({}, logits, dspec)[0]) == pytest.approx(-(np.exp(ref) * ref).sum(), rel=1e-6)


def test_lstm_step_matches_the_gate_equations():
    p = nn.lstm_init(jax.random.key(0), 3, 2)
    x, h, c = jnp.asarray([0.1, -0.2, 0.3]), jnp.asarray([0.5, -0.5]), jnp.asarray([1.0, 0.0])
    z = np.concatenate([x, h]) @ np.asarray(p["w"]) + np.asarray(p["b"])
    sig = lambda v: 1 / (1 + np.exp(-v))  # noqa: E731
    i, f, g, o = z[:2], z[2:4], z[4:6], z[6:]
    c_ref = sig(f) * np.asarray(c) + sig(i) * np.tanh(g)
    h2, c2 = nn.lstm_step(p, (h, c), x)
    np.testing.assert_allclose(c2, c_ref, rtol=1e-5)
    np.testing.assert_allclose(h2, sig(o) * np.tanh(c_ref), rtol=1e-5)


def test_settings_follow_the_thesis():
    c = setting_config("soap", "corridor-20")
    assert (c.total_steps, c.n_envs, c.n_steps, c.batch_size, c.n_epochs) == (100_000, 1, 64, 256, 10)
    assert (c.gamma, c.gae_lambda, c.ent_coef, c.learning_rate, c.n_options) == (0.99, 1.0, 0.0, 3e-4, 4)
    assert dict(c.env_kwargs) == {"length": 20}
    cp = setting_config("ppo", "cartpole")
    assert (cp.n_envs, cp.n_steps, cp.n_epochs, cp.gamma, cp.gae_lambda, cp.learning_rate) == (8, 32, 20, 0.98, 0.8, 1e-3)
    assert cp.anneal_lr and cp.anneal_clip
    # hyperparameters are pytree leaves (sweepable), structure is static
    leaves = jax.tree.leaves(c)
    assert 0.99 in leaves and 3e-4 in leaves and 100_000 not in leaves
    with pytest.raises(ConfigError, match="allowed"):
        setting_config("soap", "pendulum")
    with pytest.raises(ConfigError, match="allowed"):
        setting_config("sac", "corridor-3")
    with pytest.raises(ConfigError, match="divide"):
        setting_config("ppo", "corridor-3", batch_size=48)


def test_suite_options_are_validated(monkeypatch):
    assert training_config("soap", "corridor-10", {"total_steps": 6400}).total_steps == 6400
    assert training_config("soap", "corridor-10", {"steps_scale": 0.5}).total_steps == 20_000
    assert training_config("ppo", "cartpole", {}).total_steps == 100_000
    with pytest.raises(ConfigError, match="allowed: total_steps"):
        training_config("ppo", "cartpole", {"epochs": 3})
    with pytest.raises(ConfigError, match="positive int"):
        training_config("ppo", "cartpole", {"total_steps": -5})
    # the MuJoCo settings' physics backend: recorded in env_kwargs, resolved when not given
    assert training_config("ppo", "reacher", {"backend": "mjx"}).env_kwargs == (("backend", "mjx"),)
    assert dict(training_config("ppo", "reacher", {}).env_kwargs)["backend"] in ("mjx", "c")
    with pytest.raises(ConfigError, match="backend must be one of mjx, c"):
        training_config("ppo", "reacher", {"backend": "warp"})
    with pytest.raises(ConfigError, match="MuJoCo settings only"):
        training_config("ppo", "cartpole", {"backend": "c"})
    # the resolved backend is part of the resume key; other settings keep their options as written
    from jaxplan.agents import suite
    from jaxplan.runner.api import Configuration
    from jaxplan.runner.bench import configuration_key

    def key(setting, **options):
        return configuration_key(suite, Configuration("s", "p", "ppo", setting, "default", (0,), options, 1))

    default = dict(training_config("ppo", "reacher", {}).env_kwargs)["backend"]
    assert key("reacher") == key("reacher", backend=default) != key("reacher", backend={"c": "mjx", "mjx": "c"}[default])
    cartpole = suite.resume_options(Configuration("s", "p", "ppo", "cartpole", "default", (0,), {"total_steps": 5}, 1))
    assert cartpole["total_steps"] == 5 and "backend" not in cartpole
    # so is the training config itself: an edited setting entry redoes the configuration
    from jaxplan.agents import config as agents_config

    before = key("reacher")
    monkeypatch.setitem(agents_config.MUJOCO_HYPERPARAMETERS, "reacher",
                        {**agents_config.MUJOCO_HYPERPARAMETERS["reacher"], "gamma": 0.95})
    assert key("reacher") != before


@pytest.mark.slow
def test_random_policy_baseline_matches_gymnasium_cartpole():
    """The normalised score's 0: a random policy on the JAX CartPole scores what it scores on
    Gymnasium's own CartPole-v1 (about 22; 100 episodes per seed, 3 seeds vs 600 episodes)."""
    import gymnasium

    from jaxplan.agents.suite import random_returns

    ours = random_returns("CartPole-v1", (), (0, 1, 2))
    assert ours == random_returns("CartPole-v1", (), (0, 1, 2)) and len(set(ours)) == 3
    env = gymnasium.make("CartPole-v1")
    env.action_space.seed(0)
    lengths = []
    for episode in range(600):
        env.reset(seed=episode)
        n, done = 0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            n, done = n + r, terminated or truncated
        lengths.append(n)
    assert abs(np.mean(ours) - np.mean(lengths)) < 2.0, (ours, np.mean(lengths))


def test_normalised_scores_in_the_table():
    """Per-seed normalised scores (return - random) / (best mean - random), aggregated over
    settings, beside the thesis' own normalised scores (its tab:ppoem/scores_normalised)."""
    from jaxplan.agents.suite import format_table
    from jaxplan.runner.suites import load_suite_file
    from pathlib import Path

    suite = load_suite_file(Path(__file__).resolve().parents[1] / "benchmarks" / "soap-corridor.toml")
    rec = lambda a, s, seed, ret, rnd: {"algorithm": a, "setting": s, "variant": "default", "seed": seed,
                                        "metrics": {"return": ret, "greedy_return": ret, "random_return": rnd},
                                        "compile_seconds": 1.0, "run_seconds": 1.0}
    # corridor-3: random 0, best SOAP (mean 1.0); PPO seeds 0.2 and 0.6 -> 0.2 and 0.6, mean 0.40
    # corridor-10: random 0.2, best PPO (mean 0.6) -> PPO (0.5 - 0.2)/0.4, (0.7 - 0.2)/0.4 = 0.75, 1.25
    records = [rec("ppo", "corridor-3", 0, 0.2, 0.0), rec("ppo", "corridor-3", 1, 0.6, 0.0),
               rec("soap", "corridor-3", 0, 1.0, 0.0), rec("soap", "corridor-3", 1, 1.0, 0.0),
               rec("ppo", "corridor-10", 0, 0.5, 0.2), rec("ppo", "corridor-10", 1, 0.7, 0.2),
               rec("soap", "corridor-10", 0, 0.2, 0.2), rec("soap", "corridor-10", 1, 0.2, 0.2)]
    text = format_table(records, suite, "cpu")
    rows = {line.split(" | ")[0][2:]: line for line in text.split("## Normalised scores")[1].splitlines()
            if line.startswith("| PPO |") or line.startswith("| SOAP |")}
    # thesis: PPO -0.08 (L = 3), -0.01 (L = 10); SOAP 1.00 and 1.00; over these two settings only
    # (the thesis has three): PPO -0.045, SOAP 1.00, marked
    assert rows["PPO"].startswith("| PPO | 2 | 0.40 [0.20, 0.60]* / -0.08 | 1.00 [0.75, 1.25]* / -0.01 | 0.70 "), text
    assert rows["SOAP"].startswith("| SOAP | 2 | 1.00 [1.00, 1.00]* / 1.00 | 0.00 [0.00, 0.00]* / 1.00 | 0.50 "), text
    assert rows["PPO"].endswith("| -0.04 † |") and rows["SOAP"].endswith("| 1.00 † |"), text
    # P(SOAP > PPO): corridor-3 4 wins of 4, corridor-10 0 of 4: 0.5
    assert "| SOAP > PPO | 2 | 4 / 4 | 0.50 |" in text, text
