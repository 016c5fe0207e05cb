"""PPOC/DAC pieces: the option choice and the detached termination advantage."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplan.agents.config import TrainConfig
from jaxplan.agents.networks import ActionSpec
from jaxplan.agents.ppoc import (
    option_choice_probs,
    option_critic_forward,
    option_critic_init,
    termination_advantage,
    termination_loss,
)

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


def test_starts_are_excluded_from_the_termination_loss():
    params = jax.jit(lambda k: option_critic_init(k, 5, SPEC, CONFIG))(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(1), (4, 5))
    prev = jnp.zeros(4, jnp.int32)
    all_starts = termination_loss(params, obs, prev, jnp.ones(4, bool), SPEC, 3, 0.01)
    assert float(all_starts) == 0.0
