"""DAC: Double Actor-Critic (Zhang and Whiteson 2019; thesis sec. "Double Actor-Critic").

Same networks and option choice as PPOC. The option framework is read as two MDPs and
both are optimised with PPO in one update:

* high MDP, state (s_t, z_{t-1}), action z_t, policy P(z_t | s_t, z_{t-1}) (termination
  and policy over options together); its value V_H(s_t, z_{t-1}) = sum_z P(z|s_t, z_{t-1}) Q(s_t, z);
* low MDP, state (s_t, z_t), action a_t, policy pi(a_t | s_t, z_t); its value Q(s_t, z_t).

Each gets its own GAE (the record's value is the pair [V_H, Q]); the loss is the sum of
the two clipped surrogates (each advantage normalised per minibatch) plus vf_coef * MSE
on Q(s_t, z_t) towards the low-level returns.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.core import Transition, gae, normalize, ppo_clip_objective
from jaxplan.agents.ppoc import OptionCriticAgent, _pick, option_choice_probs, option_critic_forward


class DAC(OptionCriticAgent):
    name = "dac"

    def act(self, params, memory, obs, key, config, spec, greedy):
        action, memory_next, record, probs, q = self._choose(params, memory, obs, key, config, spec, greedy)
        record["value"] = jnp.stack([jnp.sum(probs * q), q[record["option"]]])  # [V_H, Q(s, z_t)]
        return action, memory_next, record

    def value(self, params, memory, obs, config, spec):
        v_high = super().value(params, memory, obs, config, spec)
        return jnp.stack([v_high, v_high])  # z_t not drawn yet: Q's expectation for both

    def prepare(self, traj: Transition, next_values, config):
        adv, ret = gae(traj.reward, traj.record["value"], next_values, traj.terminated, traj.done,
                       config.gamma, config.gae_lambda)
        rec = traj.record
        return {"obs": traj.obs, "action": traj.action, "logp": rec["logp"], "option_logp": rec["option_logp"],
                "option": rec["option"], "prev_option": rec["prev_option"], "start": rec["start"],
                "adv_high": adv[..., 0], "adv_low": adv[..., 1], "ret": ret[..., 1]}

    def loss(self, params, batch, config, spec, clip):
        dist, option_logits, termination, q = option_critic_forward(params, batch["obs"], spec, config.n_options)
        option = batch["option"]
        logp = _pick(nn.log_prob(params["head"], dist, batch["action"], spec), option)
        low_loss = -ppo_clip_objective(jnp.exp(logp - batch["logp"]), normalize(batch["adv_low"]), clip).mean()
        probs = option_choice_probs(termination, jax.nn.softmax(option_logits, axis=-1),
                                    batch["prev_option"], batch["start"])
        option_logp = jnp.log(_pick(probs, option))
        high_ratio = jnp.exp(option_logp - batch["option_logp"])
        high_loss = -ppo_clip_objective(high_ratio, normalize(batch["adv_high"]), clip).mean()
        value_loss = jnp.mean((batch["ret"] - _pick(q, option)) ** 2)
        ent = _pick(nn.entropy(params["head"], dist, spec), option).mean()
        loss = low_loss + high_loss + config.vf_coef * value_loss - config.ent_coef * ent
        return loss, {"policy_loss": low_loss, "option_loss": high_loss, "value_loss": value_loss, "entropy": ent}
