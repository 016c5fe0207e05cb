"""PPOEM: PPO via Expectation Maximisation (thesis ch. "Option discovery via EM and Policy
Gradients", sec. "Proximal Policy Optimisation via Expectation Maximisation";
docs/reference.md#option-agents).

Same networks and rollout as SOAP (the option belief zeta and alpha_t). After the rollout
a scaled backward pass gives the option posteriors given the whole trajectory:

    beta_t(i) = sum_j p_ij beta_{t+1}(j) / alpha_t,   beta = 1 at episode ends (and at the
                                                        end of the rollout)
    q_t(i,j) = p(z_t = i, z_{t+1} = j | tau) = zeta_t(i) p_ij beta_{t+1}(j) / alpha_t

(sum_ij q_t = 1). Per-option GAE propagates through p(j|i, tau) = q_t(i,j) / sum_j q_t(i,j)
instead of T_old. Loss: ratio-clipped PPO on p_ij / p_old,ij with the advantage matrix
delta_t(i,j), weighted by q_t(i,j) (``posterior_clip_objective``, in log space); value
regression weighted by sum_j q_t(i,j).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.core import Transition, expand_like, normalize
from jaxplan.agents.soap import OptionBeliefAgent, joint_option_policy, option_gae, option_values


def option_backward(p: jax.Array, alpha: jax.Array, done: jax.Array) -> jax.Array:
    """The scaled backward messages beta_{t+1} that step t's posterior needs (axis 0 = time).

    beta_{t+1} = 1 where ``done_t`` (the episode ended) and at the rollout's end; otherwise
    beta_{t+1}(j) = sum_k p_{t+1}(j,k) beta_{t+2}(k) / alpha_{t+1}. Shapes: p (T,*B,O,O),
    alpha/done (T,*B); returns (T,*B,O).
    """
    ones = jnp.ones(p.shape[1:-1], p.dtype)  # (*B, O)

    def backward(beta_later, inputs):
        pm, al, dn = inputs
        beta_next = jnp.where(expand_like(dn, ones), 1.0, beta_later)
        beta_now = jnp.einsum("...ij,...j->...i", pm, beta_next) / al[..., None]
        return beta_now, beta_next

    _, beta_next = jax.lax.scan(backward, ones, (p, alpha, done), reverse=True)
    return beta_next


def option_posteriors(zeta: jax.Array, p: jax.Array, alpha: jax.Array, beta_next: jax.Array) -> jax.Array:
    """q_t(i,j) = zeta_t(i) p_ij beta_{t+1}(j) / alpha_t: (..., O, O), sums to one."""
    return zeta[..., :, None] * p * beta_next[..., None, :] / alpha[..., None, None]


def conditional_posterior(q: jax.Array) -> jax.Array:
    """p(j | i, tau) = q(i,j) / sum_j q(i,j) (uniform where row i has no mass)."""
    row = q.sum(axis=-1, keepdims=True)
    return jnp.where(row > 0, q / jnp.where(row > 0, row, 1.0), 1.0 / q.shape[-1])


def posterior_clip_objective(log_p: jax.Array, log_p_old: jax.Array, q: jax.Array, log_weight: jax.Array,
                             advantage: jax.Array, clip: float | jax.Array) -> jax.Array:
    """sum_ij q_ij min(r_ij A_ij, clip(r_ij, 1 - eps, 1 + eps) A_ij), r_ij = p_ij / p_old,ij
    (to be maximised), over the last two axes.

    Computed without dividing by p_old: q_ij r_ij = zeta_i p_ij beta_{t+1}(j) / alpha_t =
    exp(log_weight_ij + log p_ij) with log_weight_ij = log zeta_i + log beta_{t+1}(j) -
    log alpha_t, and clip(r) = exp(clip(log r, log(1 - eps), log(1 + eps))) (q >= 0, so the
    min may take the factor q inside). A continuous action's density under an option it is
    far from underflows float32 (p_old = 0 below log p of about -104), where the quotient
    form gives 0 / 0 and a NaN loss at zero weight; every term here stays finite.
    """
    unclipped = jnp.exp(log_weight + log_p) * advantage
    ratio = jnp.exp(jnp.clip(log_p - log_p_old, jnp.log1p(-clip), jnp.log1p(clip)))
    return jnp.sum(jnp.minimum(unclipped, q * ratio * advantage), axis=(-2, -1))


def joint_log_prob(log_action_prob: jax.Array, transition: jax.Array) -> jax.Array:
    """log p_ij = log pi(a|s,i) + log T(j|i,s,a): (..., O, O)."""
    return log_action_prob[..., :, None] + jnp.log(transition)


class PPOEM(OptionBeliefAgent):
    name = "ppoem"

    def prepare(self, traj: Transition, next_values, config):
        rec = traj.record
        beta_next = option_backward(rec["p"], rec["alpha"], traj.done)
        q = option_posteriors(rec["zeta"], rec["p"], rec["alpha"], beta_next)
        _, ret, delta = option_gae(traj.reward, rec["value"], next_values, conditional_posterior(q),
                                   traj.terminated, traj.done, config.gamma, config.gae_lambda)
        log_weight = (jnp.log(rec["zeta"])[..., :, None] + jnp.log(beta_next)[..., None, :]
                      - jnp.log(rec["alpha"])[..., None, None])
        return {"obs": traj.obs, "action": traj.action, "log_p": joint_log_prob(rec["log_action_prob"], rec["transition"]),
                "q": q, "log_weight": log_weight, "adv": delta, "ret": ret}

    def loss(self, params, batch, config, spec, clip):
        _, log_action_prob, transition, dist = joint_option_policy(
            params, batch["obs"], batch["action"], spec, config.n_options, config.activation)
        objective = posterior_clip_objective(joint_log_prob(log_action_prob, transition), batch["log_p"], batch["q"],
                                             batch["log_weight"], normalize(batch["adv"]), clip)
        policy_loss = -jnp.mean(objective)
        values = option_values(params, batch["obs"], config.activation)
        weight = batch["q"].sum(axis=-1)
        value_loss = jnp.mean(jnp.sum(weight * (batch["ret"] - values) ** 2, axis=-1))
        ent = nn.entropy(params["head"], dist, spec).mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * ent
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent}
