"""A2C, synchronous advantage actor-critic (Mnih et al. 2016), as Stable-Baselines3's ``A2C``.

The policy is PPO's (``ppo.ActorCritic``: SB3's MlpPolicy, or its CnnPolicy with
``config.network = "cnn"``); what differs is the update. Each rollout of ``n_steps`` steps
of the ``n_envs`` envs gives one gradient step on the whole batch (no epochs, no
minibatches: ``batch_size`` and ``n_epochs`` do not apply) of

    loss = -mean(log pi(a|s) A) + vf_coef mean (R - V(s))^2 - ent_coef mean H(pi(.|s)),

with no ratio and no clipping; A is GAE(gamma, lambda) on the rollout (lambda 1 by
default: n-step returns bootstrapped from V), R = A + V(s) the value targets, and A is
normalised over the batch only with ``config.normalize_advantage``. The step is
RMSprop(alpha 0.99, eps 1e-5) after clipping the gradient norm to ``max_grad_norm``
(``core.optimizer``). SB3's defaults (n_steps 5, gamma 0.99, gae_lambda 1, ent_coef 0,
vf_coef 0.5, max_grad_norm 0.5, lr 7e-4, RMSprop) are ``config.ALGORITHM_DEFAULTS["a2c"]``:
start from ``algorithm_config("a2c", ...)`` rather than ``TrainConfig(algorithm="a2c")``,
whose defaults are PPO's.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.core import Transition, normalize, trajectory_gae
from jaxplan.agents.ppo import ActorCritic, features, policy_dist, state_value


class A2C(ActorCritic):
    name = "a2c"
    minibatches = False

    def prepare(self, traj: Transition, next_values, config):
        adv, ret = trajectory_gae(traj, next_values, config)
        return {"obs": traj.obs, "action": traj.action, "adv": adv, "ret": ret}

    def loss(self, params, batch, config, spec, clip):
        x = features(params, batch["obs"])
        dist = policy_dist(params, x, spec, config.activation)
        logp = nn.log_prob(params["head"], dist, batch["action"], spec)[..., 0]
        adv = normalize(batch["adv"]) if config.normalize_advantage else batch["adv"]
        policy_loss = -jnp.mean(logp * adv)
        value_loss = jnp.mean((batch["ret"] - state_value(params, x, config.activation)) ** 2)
        ent = nn.entropy(params["head"], dist, spec)[..., 0].mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * ent
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent}
