"""DAC: Double Actor-Critic (Zhang and Whiteson 2019; thesis sec. "Double Actor-Critic").

The option framework read as two MDPs, both optimised with PPO in one update:

* high MDP, state (s_t, z_{t-1}), action z_t, policy P(z_t | s_t, z_{t-1}) (termination
  and policy over options together, ``ppoc.option_choice_probs``); its value
  V_H(s_t, z_{t-1}) = sum_z P(z | s_t, z_{t-1}) Q(s_t, z);
* low MDP, state (s_t, z_t), action a_t, policy pi(a_t | s_t, z_t); its value Q(s_t, z_t).

Each gets its own GAE (the record's value is the pair [V_H, Q]). As the thesis authors'
DAC (their repository's ``dac`` package) builds and trains it:

* networks: policy and value MLPs as PPOC's, and a third MLP (as wide, same activation) of its own
  under the policy over options Linear(-> O) and the terminations sigmoid(Linear(-> O)),
  both with orthogonal gain 1 (``ppoc.option_critic_init(..., option_network=True)``; the
  intra-option heads keep gain 0.01);
* loss = clip(low) + clip(high) (each advantage normalised per minibatch)
  + vf_coef [MSE(R_low, Q(s, z_t)) + MSE(R_high, sum_z P_old(z) Q(s, z))]
  - option_ent_coef H(P(. | s, z_{t-1})) - ent_coef H(pi(. | s, z_t)).

On the corridor at L = 3 (8k steps, 40 seeds) the gain-0.01 option heads of PPOC's
``option_critic_init`` on the policy MLP scored 0.71; this form scores 0.91 (thesis 0.90),
and 0.41 / 0.27 at L = 10 / 20 (thesis 0.60 / 0.34; results/soap-corridor/seed_spread_dac_*).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.core import Transition, normalize, ppo_clip_objective, trajectory_gae
from jaxplan.agents.ppoc import OptionCriticAgent, _pick, option_choice_probs, option_critic_forward, option_critic_init


class DAC(OptionCriticAgent):
    name = "dac"

    def init_params(self, key, obs_dim, spec, config):
        return option_critic_init(key, obs_dim, spec, config, option_network=True, option_gain=1.0)

    def act(self, params, memory, obs, key, config, spec, greedy):
        action, memory_next, record, probs, q = self._choose(params, memory, obs, key, config, spec, greedy)
        record["value"] = jnp.stack([jnp.sum(probs * q), q[record["option"]]])  # [V_H, Q(s, z_t)]
        record["option_probs"] = probs  # P_old(. | s_t, z_{t-1}): V_H's weights in the value loss
        return action, memory_next, record

    def value(self, params, memory, obs, config, spec):
        v_high = super().value(params, memory, obs, config, spec)
        return jnp.stack([v_high, v_high])  # z_t not drawn yet: Q's expectation for both

    def prepare(self, traj: Transition, next_values, config):
        adv, ret = trajectory_gae(traj, next_values, config)
        rec = traj.record
        return {"obs": traj.obs, "action": traj.action, "logp": rec["logp"], "option_logp": rec["option_logp"],
                "option": rec["option"], "prev_option": rec["prev_option"], "start": rec["start"],
                "option_probs": rec["option_probs"], "adv_high": adv[..., 0], "adv_low": adv[..., 1],
                "ret_high": ret[..., 0], "ret_low": ret[..., 1]}

    def loss(self, params, batch, config, spec, clip):
        dist, option_logits, termination, q = option_critic_forward(params, batch["obs"], spec, config.n_options, config.activation)
        option = batch["option"]
        logp = _pick(nn.log_prob(params["head"], dist, batch["action"], spec), option)
        low_loss = -ppo_clip_objective(jnp.exp(logp - batch["logp"]), normalize(batch["adv_low"]), clip).mean()
        probs = option_choice_probs(termination, jax.nn.softmax(option_logits, axis=-1),
                                    batch["prev_option"], batch["start"])
        high_ratio = jnp.exp(jnp.log(_pick(probs, option)) - batch["option_logp"])
        high_loss = -ppo_clip_objective(high_ratio, normalize(batch["adv_high"]), clip).mean()
        low_value_loss = jnp.mean((batch["ret_low"] - _pick(q, option)) ** 2)
        high_value_loss = jnp.mean((batch["ret_high"] - jnp.sum(batch["option_probs"] * q, axis=-1)) ** 2)
        option_entropy = -jnp.sum(probs * jnp.log(jnp.maximum(probs, 1e-30)), axis=-1).mean()
        ent = _pick(nn.entropy(params["head"], dist, spec), option).mean()
        loss = (low_loss + high_loss + config.vf_coef * (low_value_loss + high_value_loss)
                - config.option_ent_coef * option_entropy - config.ent_coef * ent)
        return loss, {"policy_loss": low_loss, "option_loss": high_loss, "value_loss": low_value_loss,
                      "option_value_loss": high_value_loss, "option_entropy": option_entropy, "entropy": ent}
