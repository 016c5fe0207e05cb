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
delta_t(i,j), weighted by q_t(i,j); value regression weighted by sum_j q_t(i,j).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.core import Transition, expand_like, normalize, ppo_clip_objective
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


class PPOEM(OptionBeliefAgent):
    name = "ppoem"

    def prepare(self, traj: Transition, next_values, config):
        rec = traj.record
        beta_next = option_backward(rec["p"], rec["alpha"], traj.done)
        q = option_posteriors(rec["zeta"], rec["p"], rec["alpha"], beta_next)
        _, ret, delta = option_gae(traj.reward, rec["value"], next_values, conditional_posterior(q),
                                   traj.terminated, traj.done, config.gamma, config.gae_lambda)
        return {"obs": traj.obs, "action": traj.action, "p": rec["p"], "q": q, "adv": delta, "ret": ret}

    def loss(self, params, batch, config, spec, clip):
        p, _, _, dist = joint_option_policy(params, batch["obs"], batch["action"], spec, config.n_options, config.activation)
        ratio = p / batch["p"]
        surrogate = ppo_clip_objective(ratio, normalize(batch["adv"]), clip)
        policy_loss = -jnp.mean(jnp.sum(batch["q"] * surrogate, axis=(-2, -1)))
        values = option_values(params, batch["obs"], config.activation)
        weight = batch["q"].sum(axis=-1)
        value_loss = jnp.mean(jnp.sum(weight * (batch["ret"] - values) ** 2, axis=-1))
        ent = nn.entropy(params["head"], dist, spec).mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * ent
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent}
