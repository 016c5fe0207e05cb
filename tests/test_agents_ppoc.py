"""PPOC/DAC pieces: the option choice and the detached termination advantage; the thesis
authors' PPOC form (variant "authors")."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import named_leaves
from jaxplan.agents import get_algorithm, make_train, setting_config
from jaxplan.agents.config import TrainConfig
from jaxplan.agents.core import gae
from jaxplan.agents.networks import ActionSpec
from jaxplan.agents.ppoc import (
    PPOCAuthors,
    switch_mixed_gae,
    option_choice_probs,
    option_critic_forward,
    option_critic_init,
    termination_advantage,
    termination_loss,
)
from jaxplan.agents import suite as agents_suite
from jaxplan.errors import ConfigError
from jaxplan.runner.api import Configuration

SPEC = ActionSpec(True, 2)
CONFIG = TrainConfig(n_options=3)


def test_option_choice_probs():
    beta = jnp.asarray([0.2, 0.6, 0.9])
    pi_omega = jnp.asarray([0.5, 0.3, 0.2])
    # continue option 1 with prob 1 - 0.6, else re-draw from pi_Omega
    probs = option_choice_probs(beta, pi_omega, jnp.int32(1), jnp.bool_(False))
    np.testing.assert_allclose(probs, [0.6 * 0.5, 0.4 + 0.6 * 0.3, 0.6 * 0.2], rtol=1e-6)
    # at an episode start there is no previous option: draw from pi_Omega
    np.testing.assert_allclose(option_choice_probs(beta, pi_omega, jnp.int32(1), jnp.bool_(True)), pi_omega)


def test_termination_advantage_value():
    q = jnp.asarray([1.0, 3.0, -1.0])
    pi_omega = jnp.asarray([0.5, 0.25, 0.25])
    # Q(s, z_prev = 1) - V_Omega(s) + margin = 3 - (0.5 + 0.75 - 0.25) + 0.01
    assert float(termination_advantage(q, pi_omega, jnp.int32(1), 0.01)) == pytest.approx(2.01)


@pytest.mark.slow
def test_termination_advantage_is_detached():
    """The termination loss trains only the termination head (and the policy trunk
    below it): its gradient w.r.t. the Q network and the policy over options is zero."""
    params = jax.jit(lambda k: option_critic_init(k, 5, SPEC, CONFIG))(jax.random.key(0))
    params["termination"]["b"] = params["termination"]["b"] + 0.3  # away from the 0-init
    obs = jax.random.normal(jax.random.key(1), (16, 5))
    prev = jnp.arange(16) % 3
    start = jnp.arange(16) % 5 == 0
    grads = jax.jit(jax.grad(lambda p: termination_loss(p, obs, prev, start, SPEC, 3, 0.01)))(params)
    for name in ("q", "vf", "option", "head"):
        for leaf in jax.tree.leaves(grads[name]):
            np.testing.assert_array_equal(leaf, 0.0, err_msg=name)
    assert float(jnp.abs(grads["termination"]["w"]).sum()) > 0
    assert float(jnp.abs(grads["pi"][0]["w"]).sum()) > 0
    # without the stop_gradient the same loss would train Q: the detach matters
    def undetached(p):
        _, logits, beta, q = option_critic_forward(p, obs, SPEC, 3)
        adv = jnp.take_along_axis(q, prev[:, None], -1)[:, 0] - jnp.sum(jax.nn.softmax(logits) * q, -1)
        return jnp.mean(jnp.take_along_axis(beta, prev[:, None], -1)[:, 0] * adv)
    assert float(jnp.abs(jax.jit(jax.grad(undetached))(params)["q"]["w"]).sum()) > 0


@pytest.mark.slow
def test_starts_are_excluded_from_the_termination_loss():
    params = jax.jit(lambda k: option_critic_init(k, 5, SPEC, CONFIG))(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(1), (4, 5))
    prev = jnp.zeros(4, jnp.int32)
    all_starts = termination_loss(params, obs, prev, jnp.ones(4, bool), SPEC, 3, 0.01)
    assert float(all_starts) == 0.0


# --- the thesis authors' PPOC form (variant "authors") --------------------------------------

def _switch_gae_by_hand(r, q, next_q, b, pi, term, done, gamma, lam):
    """The recursion written out with Python loops over time and options (one env)."""
    T, O = q.shape
    adv = np.zeros((T, O))
    nxt = np.zeros(O)
    for t in reversed(range(T)):
        y = [r[t] + gamma * (1 - term[t]) * next_q[t, j] + gamma * lam * (1 - done[t]) * nxt[j] for j in range(O)]
        mixed = sum(pi[t, j] * y[j] for j in range(O))
        for i in range(O):
            adv[t, i] = (1 - b[t]) * y[i] + b[t] * mixed - q[t, i]
        nxt = adv[t].copy()
    return adv


def test_switch_mixed_gae_equals_the_recursion_by_hand():
    rng = np.random.default_rng(0)
    T, O = 5, 3
    r, q, next_q = rng.normal(size=T), rng.normal(size=(T, O)), rng.normal(size=(T, O))
    b = rng.uniform(size=T)
    pi = rng.dirichlet(np.ones(O), size=T)
    term = np.array([0, 0, 1, 0, 0.0])  # an episode ends at t = 2 ...
    done = np.array([0, 0, 1, 0, 0.0])
    done[4] = 1.0  # ... and one is truncated at the rollout's end
    adv, ret = switch_mixed_gae(*(jnp.asarray(x, jnp.float32) for x in (r, q, next_q, b, pi, term, done)), 0.9, 0.8)
    expected = _switch_gae_by_hand(r, q, next_q, b, pi, term, done, 0.9, 0.8)
    np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, expected + q, rtol=1e-5, atol=1e-5)
    # never switching, each option's advantage is the plain GAE of its own Q
    never, _ = switch_mixed_gae(*(jnp.asarray(x, jnp.float32) for x in (r, q, next_q, 0 * b, pi, term, done)), 0.9, 0.8)
    for i in range(O):
        plain, _ = gae(jnp.asarray(r), jnp.asarray(q[:, i]), jnp.asarray(next_q[:, i]), jnp.asarray(term),
                       jnp.asarray(done), 0.9, 0.8)
        np.testing.assert_allclose(never[:, i], plain, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_authors_variant_is_ppoc_only_and_trains_reproducibly():
    assert isinstance(get_algorithm("ppoc", "authors"), PPOCAuthors)
    assert type(get_algorithm("ppoc")).__name__ == "PPOC"
    with pytest.raises(ConfigError, match="ppo has no variant 'authors'; allowed: default"):
        setting_config("ppo", "corridor-3", variant="authors")
    with pytest.raises(ConfigError, match="allowed: default, authors"):
        get_algorithm("ppoc", "sb3")
    # the suite rejects the pair before anything runs
    with pytest.raises(ConfigError, match="ppo has no variant 'authors'"):
        agents_suite.validate_configuration(Configuration("soap-corridor", "x", "ppo", "corridor-3", "authors", (0,), {}))
    agents_suite.validate_configuration(Configuration("soap-corridor", "x", "ppoc", "corridor-3", "authors", (0,), {}))
    config = setting_config("ppoc", "corridor-3", variant="authors", total_steps=640)
    run = jax.jit(jax.vmap(make_train(config)))
    keys = jax.vmap(jax.random.key)(np.array([1, 2]))
    a, b = (jax.tree.map(np.asarray, run(keys)) for _ in range(2))
    for (name, x), (_, y) in zip(named_leaves(a), named_leaves(b)):
        np.testing.assert_array_equal(x, y, err_msg=name)
        assert np.all(np.isfinite(x)), name
    default = jax.tree.map(np.asarray, jax.jit(jax.vmap(make_train(config.replace(variant="default"))))(keys))
    assert not np.array_equal(a["final_value_loss"], default["final_value_loss"])


@pytest.mark.slow
def test_authors_switch_at_a_start_redraws_the_next_option():
    """At an episode start the option is drawn from pi_Omega and the switch is forced to 1,
    so the option carried to step 1 is a fresh draw: with pi_Omega putting all mass on one
    option, both the acting and the carried option are that option."""
    config = TrainConfig(algorithm="ppoc", variant="authors", n_options=3)
    agent = PPOCAuthors()
    params = agent.init_params(jax.random.key(0), 5, SPEC, config)
    params["option"]["b"] = jnp.asarray([-50.0, 50.0, -50.0])  # pi_Omega = onehot(1)
    params["switch"]["b"] = jnp.asarray([-50.0])  # b(s) ~ 0 away from starts
    obs = jnp.zeros(5)
    _, memory, record = agent.act(params, agent.initial_memory(config, SPEC), obs, jax.random.key(1), config, SPEC, False)
    assert int(record["option"]) == 1 and float(record["switch"]) == 1.0 and int(memory["option"]) == 1
    # later steps keep the carried option (b ~ 0) whatever pi_Omega says
    _, memory2, record2 = agent.act(params, {"option": jnp.int32(2), "start": jnp.bool_(False)}, obs,
                                    jax.random.key(2), config, SPEC, False)
    assert int(record2["option"]) == 2 and int(memory2["option"]) == 2 and float(record2["switch"]) < 1e-6


# --- DAC ----------------------------------------------------------------------------------

def _dac_batch(n: int = 12, options: int = 3):
    from jaxplan.agents.dac import DAC

    config = TrainConfig(algorithm="dac", n_options=options)
    params = jax.jit(lambda k: DAC().init_params(k, 5, SPEC, config))(jax.random.key(0))
    k = jax.random.split(jax.random.key(1), 4)
    batch = {
        "obs": jax.random.normal(k[0], (n, 5)), "action": jnp.arange(n) % 2,
        "logp": jnp.full((n,), -0.7), "option_logp": jnp.full((n,), -1.1),
        "option": jnp.zeros((n,), jnp.int32), "prev_option": jnp.zeros((n,), jnp.int32),
        "start": jnp.arange(n) % 4 == 0, "option_probs": jnp.full((n, options), 1.0 / options),
        "adv_high": jax.random.normal(k[1], (n,)), "adv_low": jax.random.normal(k[2], (n,)),
        "ret_high": jax.random.normal(k[3], (n,)), "ret_low": jnp.ones((n,)),
    }
    return DAC(), params, batch, config


@pytest.mark.slow
def test_dac_high_value_loss_trains_every_option_value():
    """The high MDP's value V_H = sum_z P_old(z) Q(s, z) is fitted too (the authors' DAC), so
    Q of options never sampled gets a gradient; the low-level loss alone trains only Q(s, z_t)."""
    dac, params, batch, config = _dac_batch()
    grad_q = jax.grad(lambda p: dac.loss(p, batch, config, SPEC, 0.2)[0])(params)["q"]["w"]
    assert np.all(np.abs(np.asarray(grad_q)).sum(0) > 0)  # every option's column
    one_hot = {**batch, "option_probs": jax.nn.one_hot(batch["option"], 3)}
    grad_q = jax.grad(lambda p: dac.loss(p, one_hot, config, SPEC, 0.2)[0])(params)["q"]["w"]
    np.testing.assert_array_equal(np.asarray(grad_q)[:, 1:], 0.0)


@pytest.mark.slow
def test_dac_option_heads_have_their_own_network_and_entropy_bonus():
    """pi_Omega and the terminations read a third MLP ("trans"), not the policy MLP; the
    loss falls by option_ent_coef * H(P(. | s, z_prev)) exactly."""
    dac, params, batch, config = _dac_batch()
    moved = {**params, "pi": jax.tree.map(lambda x: x + 0.5, params["pi"])}
    a, b = option_critic_forward(params, batch["obs"], SPEC, 3), option_critic_forward(moved, batch["obs"], SPEC, 3)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    assert not np.allclose(a[0], b[0])
    base, info = dac.loss(params, batch, config.replace(option_ent_coef=0.0), SPEC, 0.2)
    with_bonus, _ = dac.loss(params, batch, config.replace(option_ent_coef=0.3), SPEC, 0.2)
    assert float(info["option_entropy"]) > 0
    np.testing.assert_allclose(float(base - with_bonus), 0.3 * float(info["option_entropy"]), rtol=1e-5)
