"""PPO-LSTM: recurrent PPO (sb3-contrib RecurrentPPO's MlpLstmPolicy, as the thesis' runs
configure it: ``lstm_hidden_size=64, enable_critic_lstm=True, net_arch=dict(pi=[64],
vf=[64]), activation_fn=ReLU, ortho_init=False``; docs/reference.md#option-agents).

Separate actor and critic LSTMs (64 each) on the flattened observation, each followed by
one 64-unit ReLU layer and a linear head (PyTorch default init; ``config.activation`` and
``config.ortho_init`` do not apply, ``config.log_std_init`` does). The hidden states reset
to zero at episode starts. Training replays whole stored rollout sequences: each env's
rollout is re-run from the LSTM state it started with, resetting where episodes began,
so the gradient flows through time (truncated at the rollout boundary).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.core import Algorithm, Transition, normalize, ppo_clip_objective, trajectory_gae
from jaxplan.agents.networks import Params


def _zeros_carry(hidden: int, batch: tuple[int, ...] = ()) -> tuple[jax.Array, jax.Array]:
    return jnp.zeros(batch + (hidden,), jnp.float32), jnp.zeros(batch + (hidden,), jnp.float32)


def _heads(params: Params, h_actor: jax.Array, h_critic: jax.Array, spec):
    latent_pi = jax.nn.relu(nn.dense(params["pi_fc"], h_actor))
    latent_vf = jax.nn.relu(nn.dense(params["vf_fc"], h_critic))
    dist = nn.head_apply(params["head"], latent_pi, spec, 1)
    return dist, nn.dense(params["value"], latent_vf)[..., 0]


class PPOLSTM(Algorithm):
    name = "ppo-lstm"
    sequence_minibatches = True

    def init_params(self, key, obs_dim, spec, config):
        H, width = config.lstm_hidden, config.hidden[-1]
        ks = jax.random.split(key, 6)
        return {
            "actor_lstm": nn.lstm_init(ks[0], obs_dim, H),
            "critic_lstm": nn.lstm_init(ks[1], obs_dim, H),
            "pi_fc": nn.dense_init(ks[2], H, width, gain=None),
            "vf_fc": nn.dense_init(ks[3], H, width, gain=None),
            "head": nn.head_init(ks[4], width, spec, 1, gain=None, log_std_init=config.log_std_init),
            "value": nn.dense_init(ks[5], width, 1, gain=None),
        }

    def initial_memory(self, config, spec):
        return {"actor": _zeros_carry(config.lstm_hidden), "critic": _zeros_carry(config.lstm_hidden)}

    def act(self, params, memory, obs, key, config, spec, greedy):
        actor = nn.lstm_step(params["actor_lstm"], memory["actor"], obs)
        critic = nn.lstm_step(params["critic_lstm"], memory["critic"], obs)
        dist, value = _heads(params, actor[0], critic[0], spec)
        head = jnp.zeros((), jnp.int32)
        action = nn.mode_head(dist, head, spec) if greedy else nn.sample_head(key, params["head"], dist, head, spec)
        logp = nn.log_prob(params["head"], dist, action, spec)[0]
        return action, {"actor": actor, "critic": critic}, {"value": value, "logp": logp}

    def value(self, params, memory, obs, config, spec):
        h, _ = nn.lstm_step(params["critic_lstm"], memory["critic"], obs)
        return nn.dense(params["value"], jax.nn.relu(nn.dense(params["vf_fc"], h)))[0]

    def prepare(self, traj: Transition, next_values, config):
        adv, ret = trajectory_gae(traj, next_values, config)
        return {"obs": traj.obs, "action": traj.action, "logp": traj.record["logp"], "adv": adv, "ret": ret,
                "first": traj.first, "memory": traj.memory}

    def loss(self, params, batch, config, spec, clip):
        """``batch`` leaves are (T, envs, ...): sequences in time order (whole rollouts, or
        chunks of one), each started from the memory stored at its first step."""
        start = jax.tree.map(lambda x: x[0], batch["memory"])

        def step(carry, inputs):
            obs, first = inputs
            reset = first[:, None]
            carry = jax.tree.map(lambda c: jnp.where(reset, 0.0, c), carry)
            actor = nn.lstm_step(params["actor_lstm"], carry["actor"], obs)
            critic = nn.lstm_step(params["critic_lstm"], carry["critic"], obs)
            return {"actor": actor, "critic": critic}, (actor[0], critic[0])

        _, (h_actor, h_critic) = jax.lax.scan(step, start, (batch["obs"], batch["first"]))
        dist, values = _heads(params, h_actor, h_critic, spec)
        logp = nn.log_prob(params["head"], dist, batch["action"], spec)[..., 0]
        ratio = jnp.exp(logp - batch["logp"])
        policy_loss = -ppo_clip_objective(ratio, normalize(batch["adv"]), clip).mean()
        value_loss = jnp.mean((batch["ret"] - values) ** 2)
        ent = nn.entropy(params["head"], dist, spec)[..., 0].mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * ent
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent}
