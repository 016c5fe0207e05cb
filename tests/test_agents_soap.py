"""SOAP's and PPOEM's recursions: hand-worked examples, brute force, and the claim that the
generalised option advantage is the analytic back-propagation of the policy gradient."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from jaxplan.agents.ppoem import (
    conditional_posterior,
    joint_log_prob,
    option_backward,
    option_posteriors,
    posterior_clip_objective,
)
from jaxplan.agents.soap import (
    generalised_option_advantage,
    option_forward,
    option_gae,
    option_transition,
    option_networks_init,
    soap_policy_loss,
)
from jaxplan.agents.config import TrainConfig
from jaxplan.agents.networks import ActionSpec

# A 2-step, 2-option episode worked out by hand (see the comments for the arithmetic).
ZETA0 = np.array([0.5, 0.5])
PI = np.array([[0.8, 0.4], [0.25, 0.5]])  # pi(a_t | s_t, i) for t = 0, 1
T0 = np.array([[0.9, 0.1], [0.2, 0.8]])
T1 = np.array([[0.5, 0.5], [0.0, 1.0]])
TRANS = np.stack([T0, T1])


def test_forward_recursion_by_hand():
    # t = 0: p = pi * T = [[.72, .08], [.08, .32]]; alpha = .5 * .8 + .5 * .4 = .6
    #        zeta_1 = (.5 * .72 + .5 * .08, .5 * .08 + .5 * .32) / .6 = (2/3, 1/3)
    p0, alpha0, zeta1 = option_forward(jnp.asarray(ZETA0), jnp.asarray(PI[0]), jnp.asarray(T0))
    np.testing.assert_allclose(p0, [[0.72, 0.08], [0.08, 0.32]], rtol=1e-6)
    np.testing.assert_allclose(alpha0, 0.6, rtol=1e-6)
    np.testing.assert_allclose(zeta1, [2 / 3, 1 / 3], rtol=1e-6)
    # t = 1: p = [[.125, .125], [0, .5]]; alpha = 2/3 * .25 + 1/3 * .5 = 1/3
    #        zeta_2 = (2/3 * .125, 2/3 * .125 + 1/3 * .5) / (1/3) = (1/4, 3/4)
    p1, alpha1, zeta2 = option_forward(zeta1, jnp.asarray(PI[1]), jnp.asarray(T1))
    np.testing.assert_allclose(p1, [[0.125, 0.125], [0.0, 0.5]], rtol=1e-6)
    np.testing.assert_allclose(alpha1, 1 / 3, rtol=1e-6)
    np.testing.assert_allclose(zeta2, [0.25, 0.75], rtol=1e-6)


def _hand_episode():
    p0, a0, z1 = option_forward(jnp.asarray(ZETA0), jnp.asarray(PI[0]), jnp.asarray(T0))
    p1, a1, _ = option_forward(z1, jnp.asarray(PI[1]), jnp.asarray(T1))
    return jnp.stack([jnp.asarray(ZETA0), z1]), jnp.stack([p0, p1]), jnp.stack([a0, a1])


def test_goa_by_hand():
    zeta, p, alpha = _hand_episode()
    adv = jnp.asarray([[1.0, -1.0], [2.0, 0.0]])  # A_t(i)
    done = jnp.asarray([False, True])
    # t = 1 (last step): G_1(j) = sum_i zeta_1 A_1 = 2/3 * 2 = 4/3 for both j
    #   U_1 = p_1 G_1 / alpha_1 = (.25 * 4/3, .5 * 4/3) * 3 = (1, 2); sum zeta_1 U_1 = 4/3
    #   Utilde_1 = (-1/3, 2/3)
    # t = 0: G_0(j) = sum_i zeta_0 A_0 (= 0) + Utilde_1(j) = (-1/3, 2/3)
    goa = generalised_option_advantage(adv, zeta, p, alpha, done)
    np.testing.assert_allclose(goa, [[-1 / 3, 2 / 3], [4 / 3, 4 / 3]], rtol=1e-5)
    # An episode end after step 0 cuts the propagation: G_0 = sum_i zeta_0 A_0 = 0.
    goa_cut = generalised_option_advantage(adv, zeta, p, alpha, jnp.asarray([True, True]))
    np.testing.assert_allclose(goa_cut[0], [0.0, 0.0], atol=1e-7)


def test_option_gae_by_hand():
    rewards = jnp.asarray([0.0, 1.0])
    values = jnp.asarray([[0.1, 0.2], [0.3, 0.4]])
    next_values = jnp.asarray([[0.3, 0.4], [0.7, 0.9]])  # t = 1 is terminal: not used
    terminated = done = jnp.asarray([False, True])
    adv, ret, delta = option_gae(rewards, values, next_values, jnp.asarray(TRANS), terminated, done, 0.5, 0.5)
    # t = 1: target_j = r = 1, A_1(i) = 1 - V_1(i) = (.7, .6)
    # t = 0: target_j = .5 V_1(j) + .5 * .5 A_1(j) = (.325, .35)
    #   delta_0(0, .) = (.225, .25) -> A_0(0) = .9 * .225 + .1 * .25 = .2275
    #   delta_0(1, .) = (.125, .15) -> A_0(1) = .2 * .125 + .8 * .15 = .145
    np.testing.assert_allclose(adv, [[0.2275, 0.145], [0.7, 0.6]], rtol=1e-5)
    np.testing.assert_allclose(ret, adv + values, rtol=1e-6)
    np.testing.assert_allclose(delta[0], [[0.225, 0.25], [0.125, 0.15]], rtol=1e-5)


def _loop_option_gae(r, v, nv, trans, term, done, gamma, lam):
    T, O = v.shape
    adv = np.zeros((T, O))
    nxt = np.zeros(O)
    for t in reversed(range(T)):
        target = r[t] + gamma * (1 - term[t]) * nv[t] + gamma * lam * (1 - done[t]) * nxt
        delta = target[None, :] - v[t][:, None]
        adv[t] = (trans[t] * delta).sum(1)
        nxt = adv[t]
    return adv


_option_gae_jit = jax.jit(option_gae)


@settings(max_examples=25, deadline=None)
@given(st.sampled_from([(1, 3), (6, 3)]), st.integers(0, 2**31 - 1))
def test_option_gae_equals_python_loop(shape, seed):
    T, O = shape
    rng = np.random.default_rng(seed)
    r, v, nv = rng.normal(size=T), rng.normal(size=(T, O)), rng.normal(size=(T, O))
    trans = rng.dirichlet(np.ones(O), size=(T, O))
    done = rng.random(T) < 0.3
    term = done & (rng.random(T) < 0.5)
    got, _, _ = _option_gae_jit(jnp.asarray(r), jnp.asarray(v), jnp.asarray(nv), jnp.asarray(trans),
                           jnp.asarray(term), jnp.asarray(done), 0.9, 0.8)
    np.testing.assert_allclose(got, _loop_option_gae(r, v, nv, trans, term, done, 0.9, 0.8), rtol=1e-4, atol=1e-5)


def _p_of(theta, wa, wt):
    """p_t(theta): a differentiable joint option policy per step (pi * T)."""
    pi = jax.nn.sigmoid(wa * theta[0] + theta[1])  # prob of the taken action, per option
    trans = jax.nn.softmax(wt * theta[2] + theta[3], axis=-1)
    return pi[..., :, None] * trans


def _forward_all(p, done):
    """The zeta recursion over a rollout (zeta reset to uniform after an episode end)."""
    O = p.shape[-1]
    uniform = jnp.full((O,), 1.0 / O)

    def step(zeta, inputs):
        pt, dn = inputs
        _, alpha, zeta_next = option_forward(zeta, pt.sum(-1), pt / pt.sum(-1, keepdims=True))
        return jnp.where(dn, uniform, zeta_next), (zeta, alpha)

    _, (zetas, alphas) = jax.lax.scan(step, uniform, (p, done))
    return zetas, alphas


@jax.jit
def _both_gradients(theta, wa, wt, adv, done):
    def through_recursion(th):
        zeta, alpha = _forward_all(_p_of(th, wa, wt), done)
        weight = jax.lax.stop_gradient(jnp.sum(adv * zeta, -1) / alpha)
        return jnp.sum(weight * alpha)

    p = _p_of(theta, wa, wt)
    zeta, alpha = _forward_all(p, done)
    goa = generalised_option_advantage(adv, zeta, p, alpha, done)

    def with_goa(th):
        w = zeta[:, :, None] * goa[:, None, :] / alpha[:, None, None]
        return jnp.sum(w * _p_of(th, wa, wt))

    return jax.grad(through_recursion)(theta), jax.grad(with_goa)(theta)


@settings(max_examples=20, deadline=None)
@given(st.sampled_from([(1, 2), (6, 3)]), st.integers(0, 2**31 - 1))
def test_goa_is_the_back_propagated_policy_gradient(shape, seed):
    """Thesis eq. for SOAP: sum_t [sum_i A_t(i) zeta_t(i) / alpha_t] grad alpha_t, with zeta
    differentiated through the forward recursion (across steps, reset at episode ends),
    equals sum_t sum_ij [G_t(j) zeta_t(i) / alpha_t] grad p_ij with zeta and alpha fixed."""
    T, O = shape
    rng = np.random.default_rng(seed)
    wa, wt = jnp.asarray(rng.normal(size=(T, O))), jnp.asarray(rng.normal(size=(T, O, O)))
    theta = jnp.asarray(rng.normal(size=4))
    adv = jnp.asarray(rng.normal(size=(T, O)))
    done = jnp.asarray(rng.random(T) < 0.3)
    g_recursion, g_goa = _both_gradients(theta, wa, wt, adv, done)
    np.testing.assert_allclose(g_recursion, g_goa, rtol=2e-4, atol=1e-5)


def test_soap_loss_gradient_at_old_params_is_the_goa_gradient_and_clips():
    """At p = p_old the clip is inactive: grad of the loss = -mean_t sum_ij zeta G / alpha grad p.
    Far outside the trust region (p > (1+eps) p_old with G > 0) the gradient vanishes."""
    zeta, p, alpha = _hand_episode()
    p = p + 0.05  # no zero entries (a zero p_old pins the clip range to a point)
    goa = jnp.asarray([[0.5, -1.0], [2.0, 0.3]])
    grad = jax.grad(lambda q: soap_policy_loss(q, p, zeta, alpha, goa, 0.2))(p)
    expected = -(zeta[:, :, None] * goa[:, None, :] / alpha[:, None, None]) / 2.0
    np.testing.assert_allclose(grad, expected, rtol=1e-5)
    grad_far = jax.grad(lambda q: soap_policy_loss(q, p, zeta, alpha, jnp.abs(goa), 0.2))(1.5 * p)
    np.testing.assert_allclose(grad_far, 0.0, atol=1e-7)


@pytest.mark.slow
def test_transition_network_rows_are_distributions():
    config = TrainConfig(n_options=4)
    spec = ActionSpec(True, 2)

    @jax.jit
    def run(key):
        params = option_networks_init(key, 5, spec, config)
        obs = jax.random.normal(jax.random.key(1), (7, 5))
        return option_transition(params, obs, spec.embed(jnp.arange(7) % 2), 4)

    trans = run(jax.random.key(0))
    assert trans.shape == (7, 4, 4)
    np.testing.assert_allclose(trans.sum(-1), 1.0, rtol=1e-6)
    assert float(trans.min()) >= 1e-8 / 4 * 0.99
    # sw = sigmoid(. - 1) starts small: the initial transition favours staying.
    assert float(jnp.mean(jnp.diagonal(trans, axis1=-2, axis2=-1))) > 0.5


# --- PPOEM -------------------------------------------------------------------------------

def _brute_force_posteriors(p, O):
    """q_t(i,j) by enumerating every option sequence of one episode (zeta_0 uniform)."""
    T = p.shape[0]
    q = np.zeros((T, O, O))
    total = 0.0
    for seq in itertools.product(range(O), repeat=T + 1):
        w = 1.0 / O
        for t in range(T):
            w *= p[t, seq[t], seq[t + 1]]
        total += w
        for t in range(T):
            q[t, seq[t], seq[t + 1]] += w
    return q / total


@jax.jit
def _posteriors(p, done):
    zeta, alpha = _forward_all(p, done)
    return option_posteriors(zeta, p, alpha, option_backward(p, alpha, done))


@settings(max_examples=20, deadline=None)
@given(st.sampled_from([(1, 3), (4, 2)]), st.integers(0, 2**31 - 1))
def test_ppoem_posteriors_match_enumeration_and_sum_to_one(shape, seed):
    T, O = shape
    rng = np.random.default_rng(seed)
    # two episodes back to back in one rollout: [0, T) ends with done, then [T, 2T)
    p = rng.random((2 * T, O, O)) * rng.dirichlet(np.ones(O), size=(2 * T, O))
    done = np.zeros(2 * T, bool)
    done[T - 1] = done[2 * T - 1] = True
    q = _posteriors(jnp.asarray(p, jnp.float32), jnp.asarray(done))
    np.testing.assert_allclose(q.sum((-2, -1)), 1.0, rtol=1e-5)
    np.testing.assert_allclose(q[:T], _brute_force_posteriors(p[:T], O), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(q[T:], _brute_force_posteriors(p[T:], O), rtol=1e-4, atol=1e-6)
    # the marginals q_t(i) = zeta_t(i) beta_t(i) chain: sum_i q_{t+1}(i, .) = sum_i q_t(., i)
    np.testing.assert_allclose(q[1:T].sum(-1), q[: T - 1].sum(-2), rtol=1e-4, atol=1e-6)
    cond = conditional_posterior(q)
    np.testing.assert_allclose(cond.sum(-1), 1.0, rtol=1e-5)


def test_ppoem_rollout_cut_gives_forward_only_posterior():
    """beta = 1 at the end of a rollout that cuts an episode: q_T-1 = zeta p / alpha."""
    zeta, p, alpha = _hand_episode()
    beta_next = option_backward(p, alpha, jnp.asarray([False, False]))
    np.testing.assert_allclose(beta_next[-1], 1.0)
    q = option_posteriors(zeta, p, alpha, beta_next)
    np.testing.assert_allclose(q[-1], zeta[-1][:, None] * p[-1] / alpha[-1], rtol=1e-6)
    # by hand: beta_1 = p_1 1 / alpha_1 = (.25, .5) * 3 = (.75, 1.5)
    np.testing.assert_allclose(beta_next[0], [0.75, 1.5], rtol=1e-5)


def _posterior_objective_inputs(log_pi_old, log_pi_new, seed=0):
    """One step's PPOEM objective inputs, 3 options, from per-option log pi(a|s,i): the
    quotient form's r = p / p_old and q = zeta p_old beta / alpha, and the log form's."""
    rng = np.random.default_rng(seed)
    O = len(log_pi_old)
    zeta, beta = rng.dirichlet(np.ones(O)), rng.random(O) + 0.5
    trans_old, trans_new = rng.dirichlet(np.ones(O), size=O), rng.dirichlet(np.ones(O), size=O)
    log_p_old = np.asarray(log_pi_old)[:, None] + np.log(trans_old)
    log_p_new = np.asarray(log_pi_new)[:, None] + np.log(trans_new)
    p_old = np.exp(log_p_old)  # float64: no underflow at these log-probs
    alpha = float((zeta[:, None] * p_old).sum())
    q = zeta[:, None] * p_old * beta[None, :] / alpha
    log_weight = np.log(zeta)[:, None] + np.log(beta)[None, :] - np.log(alpha)
    adv = rng.standard_normal((O, O))
    return log_p_old, log_p_new, q, log_weight, adv


def _quotient_objective(log_p, log_p_old, q, adv, clip):
    """PPOEM's objective as written: sum_ij q_ij min(r A, clip(r, 1 - eps, 1 + eps) A)."""
    ratio = jnp.exp(log_p) / jnp.exp(log_p_old)
    return jnp.sum(q * jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip, 1 + clip) * adv))


@pytest.mark.parametrize("shift", [-0.5, -0.1, 0.0, 0.05, 0.3])
def test_ppoem_objective_equals_the_quotient_form_with_its_gradient(shift):
    """Where no density underflows, the log-space objective and its gradient in log p are
    the quotient form's, inside and outside the clip range."""
    log_p_old, _, q, log_weight, adv = _posterior_objective_inputs([-3.0, -7.0, -12.0], [0, 0, 0], seed=1)
    rng = np.random.default_rng(2)
    log_p = log_p_old + shift + 0.05 * rng.standard_normal(log_p_old.shape)
    args = [jnp.asarray(x, jnp.float32) for x in (log_p_old, q, log_weight, adv)]
    new = lambda lp: posterior_clip_objective(lp, args[0], args[1], args[2], args[3], 0.2)  # noqa: E731
    old = lambda lp: _quotient_objective(lp, args[0], args[1], args[3], 0.2)  # noqa: E731
    lp = jnp.asarray(log_p, jnp.float32)
    np.testing.assert_allclose(new(lp), old(lp), rtol=1e-5)
    np.testing.assert_allclose(jax.grad(new)(lp), jax.grad(old)(lp), rtol=1e-4, atol=1e-8)


def test_ppoem_objective_is_finite_where_an_option_density_underflows():
    """An 8-dimensional Gaussian action far from two options' means: log pi = -120 and -300
    there, so p_old = 0 in float32 and the quotient form is 0 / 0 (NaN loss at zero weight);
    the log form's value and gradient stay finite, and the options that hold the action
    (log pi = -9) keep the quotient form's value and gradient."""
    log_pi_old, log_pi_new = [-9.0, -120.0, -300.0], [-8.9, -110.0, -310.0]
    log_p_old, log_p_new, q, log_weight, adv = _posterior_objective_inputs(log_pi_old, log_pi_new, seed=3)
    f32 = [jnp.asarray(x, jnp.float32) for x in (log_p_new, log_p_old, q, log_weight, adv)]
    assert np.all(np.exp(f32[1][1:]) == 0.0)  # the regime: p_old underflows
    assert np.isnan(_quotient_objective(f32[0], f32[1], f32[2], f32[4], 0.2))

    new = lambda lp: posterior_clip_objective(lp, f32[1], f32[2], f32[3], f32[4], 0.2)  # noqa: E731
    value, grad = jax.value_and_grad(new)(f32[0])
    assert np.isfinite(value) and np.all(np.isfinite(grad))
    # option 0's rows carry all the weight; the quotient form restricted to them agrees
    held = lambda lp: _quotient_objective(lp[:1], f32[1][:1], f32[2][:1], f32[4][:1], 0.2)  # noqa: E731
    np.testing.assert_allclose(value, held(f32[0]), rtol=1e-5)
    np.testing.assert_allclose(grad[:1], jax.grad(held)(f32[0])[:1], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(grad[1:], 0.0, atol=1e-30)


def test_ppoem_joint_log_prob_is_the_log_of_the_joint_policy():
    rng = np.random.default_rng(4)
    log_pi, trans = rng.normal(-5, 2, size=(2, 3)), rng.dirichlet(np.ones(3), size=(2, 3))
    np.testing.assert_allclose(np.exp(joint_log_prob(jnp.asarray(log_pi), jnp.asarray(trans))),
                               np.exp(log_pi)[..., :, None] * trans, rtol=1e-5)
