"""SOAP: Sequential Option Advantage Propagation (thesis ch. "Option discovery via EM and
Policy Gradients", sec. "Sequential Option Advantage Propagation"; docs/reference.md#option-agents).

The agent keeps a belief zeta_t(z) = p(z_t | s_0:t, a_0:t-1) over O options instead of a
sampled option. With the joint option policy p_ij = pi(a_t | s_t, i) T(j | i, s_t, a_t):

    alpha_t = sum_ij zeta_t(i) p_ij                         (action probability)
    zeta_{t+1}(j) = sum_i zeta_t(i) p_ij / alpha_t          (forward recursion)

Training needs no sequences: per-option GAE and the generalised option advantage (GOA)
are computed once per rollout by reverse scans, then every minibatch is single steps.

Networks (shared with PPOEM, ``option_networks_init``): policy, value and transition
MLPs (``config.hidden``, ``config.activation``; 2 x 64 tanh by default); policy head Linear(64 -> O A) (gain 0.01), value head
Linear(64 -> O) (gain 1); the transition T(z'|z, s, a) mixes [latent, embed(a)] in a
2-layer feature mixer (128, tanh), M = Linear(-> O O) softmaxed over z',
sw = sigmoid(Linear(-> 1) - 1), T = (1 - sw) I + sw softmax(M), T = (1 - 1e-8) T + 1e-8 / O.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.config import TrainConfig
from jaxplan.agents.core import Algorithm, Transition, complement_like, expand_like, normalize
from jaxplan.agents.networks import ActionSpec, Params

TRANSITION_EPS = 1e-8
SWITCH_BIAS = -1.0


# --- networks ----------------------------------------------------------------------------

def option_networks_init(key: jax.Array, obs_dim: int, spec: ActionSpec, config: TrainConfig) -> Params:
    O, width, mix = config.n_options, config.hidden[-1], config.mixer_dim
    ks = jax.random.split(key, 9)
    mixer_in = width + spec.embed_dim
    gain = lambda g: nn.layer_gain(config, g)  # noqa: E731
    return {
        "pi": nn.torso_init(ks[0], obs_dim, config),
        "vf": nn.torso_init(ks[1], obs_dim, config),
        "trans": nn.torso_init(ks[2], obs_dim, config),
        "head": nn.head_init(ks[3], width, spec, O, gain=gain(0.01), log_std_init=config.log_std_init),
        "value": nn.dense_init(ks[4], width, O, gain=gain(1.0)),
        "mix0": nn.dense_init(ks[5], mixer_in, mix, gain=gain(1.0)),
        "mix1": nn.dense_init(ks[6], mixer_in + mix, mix, gain=gain(1.0)),
        "matrix": nn.dense_init(ks[7], mixer_in + mix, O * O, gain=gain(1.0)),
        "switch": nn.dense_init(ks[8], mixer_in + mix, 1, gain=gain(1.0)),
    }


def option_values(params: Params, obs: jax.Array, activation: str = "tanh") -> jax.Array:
    """V(s, z) for every option: (..., O)."""
    return nn.dense(params["value"], nn.mlp(params["vf"], obs, activation))


def option_policies(params: Params, obs: jax.Array, spec: ActionSpec, n_options: int, activation: str = "tanh") -> jax.Array:
    """Per-option action distribution parameters: (..., O, n)."""
    return nn.head_apply(params["head"], nn.mlp(params["pi"], obs, activation), spec, n_options)


def option_transition(params: Params, obs: jax.Array, action_embedding: jax.Array, n_options: int,
                      activation: str = "tanh") -> jax.Array:
    """T(z' | z, s, a): (..., O, O), rows (z) sum to one. The feature mixer is tanh whatever
    the MLPs' ``activation``."""
    x = jnp.concatenate([nn.mlp(params["trans"], obs, activation), action_embedding], axis=-1)
    h = jnp.tanh(nn.dense(params["mix0"], x))
    h = jnp.tanh(nn.dense(params["mix1"], jnp.concatenate([x, h], axis=-1)))
    features = jnp.concatenate([x, h], axis=-1)
    matrix = nn.dense(params["matrix"], features).reshape(features.shape[:-1] + (n_options, n_options))
    switch = jax.nn.sigmoid(nn.dense(params["switch"], features) + SWITCH_BIAS)[..., None]
    transition = (1.0 - switch) * jnp.eye(n_options) + switch * jax.nn.softmax(matrix, axis=-1)
    return (1.0 - TRANSITION_EPS) * transition + TRANSITION_EPS / n_options


def joint_option_policy(params: Params, obs: jax.Array, action: jax.Array, spec: ActionSpec, n_options: int,
                        activation: str = "tanh"):
    """(p_ij, log pi(a|s,i), T, per-option action dists) for the taken action."""
    dist = option_policies(params, obs, spec, n_options, activation)
    log_action_prob = nn.log_prob(params["head"], dist, action, spec)
    transition = option_transition(params, obs, spec.embed(action), n_options, activation)
    return jnp.exp(log_action_prob)[..., :, None] * transition, log_action_prob, transition, dist


# --- the recursions (module-level, tested on their own) ----------------------------------

def option_forward(zeta: jax.Array, action_prob: jax.Array, transition: jax.Array):
    """One forward step: p_ij = pi(a|s,i) T(j|i,s,a); alpha = sum_ij zeta_i p_ij;
    zeta'_j = sum_i zeta_i p_ij / alpha. Returns (p, alpha, zeta')."""
    p = action_prob[..., :, None] * transition
    joint = zeta[..., :, None] * p
    alpha = joint.sum(axis=(-2, -1))
    return p, alpha, joint.sum(axis=-2) / alpha[..., None]


def option_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    option_transition: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: float | jax.Array,
    gae_lambda: float | jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per-option GAE, backwards over time (axis 0):

    delta_t(i,j) = r_t + gamma (1 - term_t) V(s_{t+1}, j) + gamma lambda (1 - done_t) A_{t+1}(j) - V(s_t, i)
    A_t(i) = sum_j P_t(j|i) delta_t(i,j),  A_T = 0;   value target R_t(i) = A_t(i) + V(s_t, i).

    ``option_transition`` P_t (T, *B, O, O) is T_old(j|i, s_t, a_t) for SOAP and the
    posterior p(j|i, tau) for PPOEM. Returns (A (T,*B,O), R, delta (T,*B,O,O)).
    """
    r = expand_like(rewards, values)
    not_term = complement_like(terminated, values)
    not_done = complement_like(done, values)
    bootstrap = r + gamma * not_term * next_values  # (T, *B, O) over j

    def backward(next_adv, inputs):
        base, v, trans, nd = inputs
        target = base + gamma * gae_lambda * nd * next_adv  # (*B, O_j)
        delta = target[..., None, :] - v[..., :, None]  # (*B, O_i, O_j)
        adv = jnp.sum(trans * delta, axis=-1)
        return adv, (adv, delta)

    _, (adv, delta) = jax.lax.scan(
        backward, jnp.zeros_like(values[0]), (bootstrap, values, option_transition, not_done), reverse=True
    )
    return adv, adv + values, delta


def generalised_option_advantage(
    advantages: jax.Array, zeta: jax.Array, p: jax.Array, alpha: jax.Array, done: jax.Array
) -> jax.Array:
    """GOA, backwards over time (axis 0), cut at episode ends, no gamma or lambda:

    G_t(j) = sum_i zeta_t(i) A_t(i) + (1 - done_t) Utilde_{t+1}(j)
    U_t(i) = sum_j p_t(i,j) G_t(j) / alpha_t
    Utilde_t(i) = U_t(i) - sum_i zeta_t(i) U_t(i),    Utilde_T = 0 at the rollout's end.

    Shapes: advantages/zeta (T,*B,O), p (T,*B,O,O), alpha/done (T,*B). Returns G (T,*B,O).
    """
    not_done = complement_like(done, advantages)

    def backward(next_utility, inputs):
        a, z, pm, al, nd = inputs
        g = jnp.sum(z * a, axis=-1, keepdims=True) + nd * next_utility
        u = jnp.einsum("...ij,...j->...i", pm, g) / al[..., None]
        return u - jnp.sum(z * u, axis=-1, keepdims=True), g

    _, goa = jax.lax.scan(
        backward, jnp.zeros_like(advantages[0]), (advantages, zeta, p, alpha, not_done), reverse=True
    )
    return goa


def soap_policy_loss(
    p: jax.Array, p_old: jax.Array, zeta: jax.Array, alpha: jax.Array, goa: jax.Array, clip: float | jax.Array
) -> jax.Array:
    """-mean_t sum_ij [zeta_t(i) / alpha_t] min(G_j p_ij, G_j clip(p_ij, (1-eps) p_old,ij, (1+eps) p_old,ij)).

    The clip acts on p itself (the objective is in terms of grad p, not grad log p).
    ``goa`` should already be normalised over the minibatch.
    """
    g = goa[..., None, :]
    clipped = jnp.clip(p, (1.0 - clip) * p_old, (1.0 + clip) * p_old)
    surrogate = jnp.minimum(g * p, g * clipped)
    weight = zeta / alpha[..., None]
    return -jnp.mean(jnp.einsum("...i,...ij->...", weight, surrogate))


# --- the agent -----------------------------------------------------------------------------

class OptionBeliefAgent(Algorithm):
    """Rollout shared by SOAP and PPOEM: act from the option belief zeta, update it."""

    def init_params(self, key, obs_dim, spec, config):
        return option_networks_init(key, obs_dim, spec, config)

    def initial_memory(self, config, spec):
        return jnp.full((config.n_options,), 1.0 / config.n_options, jnp.float32)  # zeta_0 uniform

    def act(self, params, memory, obs, key, config, spec, greedy):
        O, zeta = config.n_options, memory
        dist = option_policies(params, obs, spec, O, config.activation)
        if spec.discrete:  # sample from the mixture sum_z zeta(z) pi(.|s, z)
            mixture = jnp.log(jnp.einsum("z,za->a", zeta, jax.nn.softmax(dist, axis=-1)))
            action = (jnp.argmax(mixture) if greedy else jax.random.categorical(key, mixture)).astype(jnp.int32)
        else:  # z ~ zeta, then a ~ pi(.|s, z)
            k_option, k_action = jax.random.split(key)
            option = jnp.argmax(zeta) if greedy else jax.random.categorical(k_option, jnp.log(zeta))
            action = nn.mode_head(dist, option, spec) if greedy else nn.sample_head(k_action, params["head"], dist, option, spec)
        log_action_prob = nn.log_prob(params["head"], dist, action, spec)
        transition = option_transition(params, obs, spec.embed(action), O, config.activation)
        p, alpha, zeta_next = option_forward(zeta, jnp.exp(log_action_prob), transition)
        record = {"value": option_values(params, obs, config.activation), "zeta": zeta, "p": p, "alpha": alpha,
                  "transition": transition, "log_action_prob": log_action_prob}
        return action, zeta_next, record

    def value(self, params, memory, obs, config, spec):
        return option_values(params, obs, config.activation)


class SOAP(OptionBeliefAgent):
    name = "soap"

    def prepare(self, traj: Transition, next_values, config):
        rec = traj.record
        adv, ret, _ = option_gae(traj.reward, rec["value"], next_values, rec["transition"],
                                 traj.terminated, traj.done, config.gamma, config.gae_lambda)
        goa = generalised_option_advantage(adv, rec["zeta"], rec["p"], rec["alpha"], traj.done)
        return {"obs": traj.obs, "action": traj.action, "zeta": rec["zeta"], "alpha": rec["alpha"],
                "p": rec["p"], "goa": goa, "ret": ret}

    def loss(self, params, batch, config, spec, clip):
        p, _, _, dist = joint_option_policy(params, batch["obs"], batch["action"], spec, config.n_options, config.activation)
        policy_loss = soap_policy_loss(p, batch["p"], batch["zeta"], batch["alpha"], normalize(batch["goa"]), clip)
        values = option_values(params, batch["obs"], config.activation)
        value_loss = jnp.mean(jnp.sum(batch["zeta"] * (batch["ret"] - values) ** 2, axis=-1))
        ent = nn.entropy(params["head"], dist, spec).mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * ent
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent}
