"""PPO without memory (Schulman et al. 2017), SB3's MlpPolicy: the memoryless baseline.

Separate policy and value MLPs (2 x 64, tanh) on the flattened observation; policy head
Linear(64 -> A) (orthogonal gain 0.01), value head Linear(64 -> 1) (gain 1).
Loss = -mean min(r A, clip(r) A) + vf_coef mean (R - V)^2 - ent_coef mean H, with the
advantages A normalised per minibatch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.config import TrainConfig
from jaxplan.agents.core import Algorithm, Transition, normalize, ppo_clip_objective, trajectory_gae
from jaxplan.agents.networks import ActionSpec, Params


def actor_critic_init(key: jax.Array, obs_dim: int, spec: ActionSpec, config: TrainConfig) -> Params:
    k_pi, k_vf, k_head, k_value = jax.random.split(key, 4)
    width = config.hidden[-1]
    return {
        "pi": nn.mlp_init(k_pi, obs_dim, config.hidden),
        "vf": nn.mlp_init(k_vf, obs_dim, config.hidden),
        "head": nn.head_init(k_head, width, spec, 1, gain=0.01),
        "value": nn.dense_init(k_value, width, 1, gain=1.0),
    }


def policy_dist(params: Params, obs: jax.Array, spec: ActionSpec) -> jax.Array:
    """Action distribution parameters, shape (..., 1, n)."""
    return nn.head_apply(params["head"], nn.mlp(params["pi"], obs), spec, 1)


def state_value(params: Params, obs: jax.Array) -> jax.Array:
    return nn.dense(params["value"], nn.mlp(params["vf"], obs))[..., 0]


class PPO(Algorithm):
    name = "ppo"

    def init_params(self, key, obs_dim, spec, config):
        return actor_critic_init(key, obs_dim, spec, config)

    def act(self, params, memory, obs, key, config, spec, greedy):
        dist = policy_dist(params, obs, spec)
        head = jnp.zeros((), jnp.int32)
        action = nn.mode_head(dist, head, spec) if greedy else nn.sample_head(key, params["head"], dist, head, spec)
        logp = nn.log_prob(params["head"], dist, action, spec)[0]
        return action, memory, {"value": state_value(params, obs), "logp": logp}

    def value(self, params, memory, obs, config, spec):
        return state_value(params, obs)

    def prepare(self, traj: Transition, next_values, config):
        adv, ret = trajectory_gae(traj, next_values, config)
        return {"obs": traj.obs, "action": traj.action, "logp": traj.record["logp"], "adv": adv, "ret": ret}

    def loss(self, params, batch, config, spec, clip):
        dist = policy_dist(params, batch["obs"], spec)
        logp = nn.log_prob(params["head"], dist, batch["action"], spec)[..., 0]
        ratio = jnp.exp(logp - batch["logp"])
        policy_loss = -ppo_clip_objective(ratio, normalize(batch["adv"]), clip).mean()
        value_loss = jnp.mean((batch["ret"] - state_value(params, batch["obs"])) ** 2)
        ent = nn.entropy(params["head"], dist, spec)[..., 0].mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * ent
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent}
