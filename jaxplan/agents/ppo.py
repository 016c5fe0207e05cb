"""PPO without memory (Schulman et al. 2017), SB3's MlpPolicy: the memoryless baseline.

Separate policy and value MLPs (``config.hidden``, 2 x 64 tanh by default; ``config.activation``)
on the flattened observation; policy head Linear(64 -> A) (orthogonal gain 0.01), value head
Linear(64 -> 1) (gain 1); PyTorch's default init instead where ``config.ortho_init`` is off.
Loss = -mean min(r A, clip(r) A) + vf_coef mean (R - V)^2 - ent_coef mean H, with the
advantages A normalised per minibatch.

With ``config.network = "cnn"``, SB3's CnnPolicy instead: one NatureCNN features extractor
(``networks.nature_cnn``, 512 features) shared by the policy and the value (SB3's
``share_features_extractor=True``), and the two heads directly on its features (CnnPolicy's
empty ``net_arch``). The CNN reads the observation's images scaled to [0, 1]
(``networks.image_channels``): on Maze3D RGB / 255 and depth / its bound, 4 channels; the
pose is not read. ``ActorCritic`` (SB3's ActorCriticPolicy) is this policy; PPO and A2C
(``jaxplan.agents.a2c``) train it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.config import TrainConfig
from jaxplan.agents.core import Algorithm, Transition, normalize, ppo_clip_objective, trajectory_gae
from jaxplan.agents.networks import ActionSpec, Params


def actor_critic_init(key: jax.Array, obs_dim: int | tuple[int, int, int], spec: ActionSpec,
                      config: TrainConfig) -> Params:
    """MlpPolicy on ``obs_dim`` flat inputs, or CnnPolicy on (H, W, C) images (``config.network``)."""
    k_pi, k_vf, k_head, k_value = jax.random.split(key, 4)
    if config.network == "cnn":
        width = nn.NATURE_CNN_FEATURES
        torso = {"cnn": nn.nature_cnn_init(k_pi, obs_dim)}
    else:
        width = config.hidden[-1]
        torso = {"pi": nn.torso_init(k_pi, obs_dim, config), "vf": nn.torso_init(k_vf, obs_dim, config)}
    return {
        **torso,
        "head": nn.head_init(k_head, width, spec, 1, gain=nn.layer_gain(config, 0.01), log_std_init=config.log_std_init),
        "value": nn.dense_init(k_value, width, 1, gain=nn.layer_gain(config, 1.0)),
    }


def features(params: Params, obs: jax.Array) -> jax.Array:
    """SB3's features extractor: the shared CNN's features, or (MlpPolicy) the flat
    observation itself, which the policy and value MLPs read separately."""
    return nn.nature_cnn(params["cnn"], obs) if "cnn" in params else obs


def policy_dist(params: Params, x: jax.Array, spec: ActionSpec, activation: str = "tanh") -> jax.Array:
    """Action distribution parameters, shape (..., 1, n), from the features ``x``."""
    latent = nn.mlp(params["pi"], x, activation) if "pi" in params else x
    return nn.head_apply(params["head"], latent, spec, 1)


def state_value(params: Params, x: jax.Array, activation: str = "tanh") -> jax.Array:
    """V from the features ``x``."""
    latent = nn.mlp(params["vf"], x, activation) if "vf" in params else x
    return nn.dense(params["value"], latent)[..., 0]


class ActorCritic(Algorithm):
    """SB3's ActorCriticPolicy without memory: acting records V(s_t) and log pi(a_t | s_t)."""

    def init_params(self, key, obs_dim, spec, config):
        return actor_critic_init(key, obs_dim, spec, config)

    def act(self, params, memory, obs, key, config, spec, greedy):
        x = features(params, obs)
        dist = policy_dist(params, x, spec, config.activation)
        head = jnp.zeros((), jnp.int32)
        action = nn.mode_head(dist, head, spec) if greedy else nn.sample_head(key, params["head"], dist, head, spec)
        logp = nn.log_prob(params["head"], dist, action, spec)[0]
        return action, memory, {"value": state_value(params, x, config.activation), "logp": logp}

    def value(self, params, memory, obs, config, spec):
        return state_value(params, features(params, obs), config.activation)


class PPO(ActorCritic):
    name = "ppo"

    def prepare(self, traj: Transition, next_values, config):
        adv, ret = trajectory_gae(traj, next_values, config)
        return {"obs": traj.obs, "action": traj.action, "logp": traj.record["logp"], "adv": adv, "ret": ret}

    def loss(self, params, batch, config, spec, clip):
        x = features(params, batch["obs"])
        dist = policy_dist(params, x, spec, config.activation)
        logp = nn.log_prob(params["head"], dist, batch["action"], spec)[..., 0]
        ratio = jnp.exp(logp - batch["logp"])
        policy_loss = -ppo_clip_objective(ratio, normalize(batch["adv"]), clip).mean()
        value_loss = jnp.mean((batch["ret"] - state_value(params, x, config.activation)) ** 2)
        ent = nn.entropy(params["head"], dist, spec)[..., 0].mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * ent
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent}
