"""PPOC: the Option-Critic architecture trained with PPO (Klissarov et al. 2017; thesis
sec. "Option-Critic architecture"; docs/reference.md#option-agents).

Heads on a policy MLP (2 x 64 tanh): intra-option policies pi(a|s,z) (Linear(-> O A)),
the policy over options pi_Omega(z|s) and terminations beta(s,z) = sigmoid(.); the value
MLP gives Q(s, .) (Linear(-> O)). Option choice at step t (``option_choice_probs``):

    b = beta(s_t, z_{t-1}) (b = 1 at an episode start),
    P(z | s_t, z_{t-1}) = (1 - b) onehot(z_{t-1}) + b pi_Omega(z | s_t);  z_t ~ P,  a_t ~ pi(.|s_t, z_t).

GAE runs on the sampled option's Q(s_t, z_t). Loss: PPO clip on log pi(a|s, z_t),
vf_coef * MSE on Q(s_t, z_t), option-policy loss -log pi_Omega(z_t|s_t) A, option entropy
bonus 0.01, and the termination loss beta(s_t, z_{t-1}) * [Q(s_t, z_{t-1}) - V_Omega(s_t) + 0.01]
with the bracket (the termination advantage) detached.

``PPOCAuthors`` (variant "authors") is PPOC as the thesis authors' repository trains it
(its docstring lists how that differs), to compare with the thesis' PPOC numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplan.agents import networks as nn
from jaxplan.agents.core import Algorithm, Transition, expand_like, normalize, ppo_clip_objective, trajectory_gae
from jaxplan.agents.networks import ActionSpec, Params
from jaxplan.agents.soap import option_gae


def option_critic_init(key: jax.Array, obs_dim: int, spec: ActionSpec, config,
                       option_network: bool = False, option_gain: float = 0.01) -> Params:
    """Policy and value MLPs (``config.hidden``, tanh); intra-option heads Linear(-> O A) (gain
    0.01) and, unless ``option_network``, pi_Omega Linear(-> O) and terminations Linear(-> O)
    (gain ``option_gain``) on the policy MLP; Q(s, .) Linear(-> O) (gain 1) on the value MLP.
    ``option_network``: pi_Omega and the terminations sit on a third MLP ("trans") of their
    own instead (DAC, as the thesis authors build it)."""
    O, width = config.n_options, config.hidden[-1]
    k_pi, k_vf, *ks = jax.random.split(key, 7 if option_network else 6)
    params = {"pi": nn.torso_init(k_pi, obs_dim, config), "vf": nn.torso_init(k_vf, obs_dim, config)}
    if option_network:
        k_trans, *ks = ks
        params["trans"] = nn.torso_init(k_trans, obs_dim, config)
    k_head, k_option, k_termination, k_q = ks
    gain = lambda g: nn.layer_gain(config, g)  # noqa: E731
    return {
        **params,
        "head": nn.head_init(k_head, width, spec, O, gain=gain(0.01), log_std_init=config.log_std_init),
        "option": nn.dense_init(k_option, width, O, gain=gain(option_gain)),
        "termination": nn.dense_init(k_termination, width, O, gain=gain(option_gain)),
        "q": nn.dense_init(k_q, width, O, gain=gain(1.0)),
    }


def option_critic_forward(params: Params, obs: jax.Array, spec: ActionSpec, n_options: int, activation: str = "tanh"):
    """(action dists (..., O, n), option logits (..., O), termination probs (..., O), Q (..., O)).
    The option heads read the "trans" MLP where the parameters have one, else the policy MLP."""
    latent = nn.mlp(params["pi"], obs, activation)
    dist = nn.head_apply(params["head"], latent, spec, n_options)
    option_latent = nn.mlp(params["trans"], obs, activation) if "trans" in params else latent
    option_logits = nn.dense(params["option"], option_latent)
    termination = jax.nn.sigmoid(nn.dense(params["termination"], option_latent))
    q = nn.dense(params["q"], nn.mlp(params["vf"], obs, activation))
    return dist, option_logits, termination, q


def _pick(x: jax.Array, index: jax.Array) -> jax.Array:
    """x[..., index] for a batch of indices."""
    return jnp.take_along_axis(x, index[..., None].astype(jnp.int32), axis=-1)[..., 0]


def option_choice_probs(termination: jax.Array, option_policy: jax.Array, prev_option: jax.Array, start: jax.Array) -> jax.Array:
    """P(z | s, z_prev) = (1 - b) onehot(z_prev) + b pi_Omega(z | s), b = beta(s, z_prev), 1 at a start."""
    b = jnp.where(start, 1.0, _pick(termination, prev_option))[..., None]
    stay = jax.nn.one_hot(prev_option, option_policy.shape[-1], dtype=option_policy.dtype)
    return (1.0 - b) * stay + b * option_policy


def option_memory(option: jax.Array, start: bool) -> dict[str, jax.Array]:
    """The memory of an agent that carries one sampled option: the option carried into
    the next step and whether that step starts an episode (then the option is not used)."""
    return {"option": jnp.asarray(option, jnp.int32), "start": jnp.asarray(start, bool)}


def termination_advantage(q: jax.Array, option_policy: jax.Array, prev_option: jax.Array, margin: float | jax.Array) -> jax.Array:
    """Detached Q(s, z_prev) - sum_z pi_Omega(z|s) Q(s, z) + margin (no gradient to Q or pi_Omega)."""
    advantage = _pick(q, prev_option) - jnp.sum(option_policy * q, axis=-1) + margin
    return jax.lax.stop_gradient(advantage)


def termination_loss(params: Params, obs: jax.Array, prev_option: jax.Array, start: jax.Array,
                     spec: ActionSpec, n_options: int, margin: float | jax.Array, activation: str = "tanh") -> jax.Array:
    """mean over non-start steps of beta(s_t, z_{t-1}) * termination_advantage (to minimise)."""
    _, option_logits, termination, q = option_critic_forward(params, obs, spec, n_options, activation)
    adv = termination_advantage(q, jax.nn.softmax(option_logits, axis=-1), prev_option, margin)
    mask = 1.0 - start.astype(jnp.float32)
    return jnp.sum(mask * _pick(termination, prev_option) * adv) / jnp.maximum(mask.sum(), 1.0)


class OptionCriticAgent(Algorithm):
    """Rollout shared by PPOC and DAC: sample z_t from P(.|s_t, z_{t-1}), then a_t."""

    def init_params(self, key, obs_dim, spec, config):
        return option_critic_init(key, obs_dim, spec, config)

    def initial_memory(self, config, spec):
        return option_memory(0, True)

    def _forward(self, params, memory, obs, config, spec):
        """(action dists, P(. | s, z_prev), Q(s, .)) for one env."""
        dist, option_logits, termination, q = option_critic_forward(params, obs, spec, config.n_options, config.activation)
        probs = option_choice_probs(termination, jax.nn.softmax(option_logits), memory["option"], memory["start"])
        return dist, probs, q

    def _choose(self, params, memory, obs, key, config, spec, greedy):
        dist, probs, q = self._forward(params, memory, obs, config, spec)
        k_option, k_action = jax.random.split(key)
        if greedy:
            option = jnp.argmax(probs).astype(jnp.int32)
            action = nn.mode_head(dist, option, spec)
        else:
            option = jax.random.categorical(k_option, jnp.log(probs)).astype(jnp.int32)
            action = nn.sample_head(k_action, params["head"], dist, option, spec)
        logp = nn.log_prob(params["head"], dist, action, spec)[option]
        record = {"logp": logp, "option": option, "prev_option": memory["option"], "start": memory["start"],
                  "option_logp": jnp.log(probs[option])}
        return action, option_memory(option, False), record, probs, q

    def act(self, params, memory, obs, key, config, spec, greedy):
        action, memory_next, record, _, q = self._choose(params, memory, obs, key, config, spec, greedy)
        record["value"] = q[record["option"]]
        return action, memory_next, record

    def value(self, params, memory, obs, config, spec):
        """E_{z ~ P(.|s, z_prev)} Q(s, z): the value before the option is drawn."""
        _, probs, q = self._forward(params, memory, obs, config, spec)
        return jnp.sum(probs * q)


class PPOC(OptionCriticAgent):
    name = "ppoc"

    def prepare(self, traj: Transition, next_values, config):
        adv, ret = trajectory_gae(traj, next_values, config)
        rec = traj.record
        return {"obs": traj.obs, "action": traj.action, "logp": rec["logp"], "option": rec["option"],
                "prev_option": rec["prev_option"], "start": rec["start"], "adv": adv, "ret": ret}

    def loss(self, params, batch, config, spec, clip):
        O = config.n_options
        dist, option_logits, _, q = option_critic_forward(params, batch["obs"], spec, O, config.activation)
        option = batch["option"]
        logp = _pick(nn.log_prob(params["head"], dist, batch["action"], spec), option)
        adv = normalize(batch["adv"])
        policy_loss = -ppo_clip_objective(jnp.exp(logp - batch["logp"]), adv, clip).mean()
        value_loss = jnp.mean((batch["ret"] - _pick(q, option)) ** 2)
        log_option_policy = jax.nn.log_softmax(option_logits, axis=-1)
        option_loss = -jnp.mean(_pick(log_option_policy, option) * adv)
        option_entropy = -jnp.mean(jnp.sum(jnp.exp(log_option_policy) * log_option_policy, axis=-1))
        term_loss = termination_loss(params, batch["obs"], batch["prev_option"], batch["start"], spec, O,
                                     config.termination_reg, config.activation)
        ent = _pick(nn.entropy(params["head"], dist, spec), option).mean()
        loss = (policy_loss + config.vf_coef * value_loss - config.ent_coef * ent + option_loss
                - config.option_ent_coef * option_entropy + term_loss)
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent,
                      "option_loss": option_loss, "termination_loss": term_loss}


# --- the thesis authors' PPOC (their repository's form, variant "authors") ----------------

def authors_init(key: jax.Array, obs_dim: int, spec: ActionSpec, config) -> Params:
    """Policy, value and a third "option" MLP (``config.hidden``, 2 x 64 tanh by default); on the option MLP the
    policy over options Linear(-> O) and one switch unit Linear(-> 1) (orthogonal gain 1),
    on the policy MLP the intra-option heads Linear(-> O A) (gain 0.01), on the value MLP
    Q(s, .) Linear(-> O) (gain 1)."""
    O, width = config.n_options, config.hidden[-1]
    ks = jax.random.split(key, 7)
    gain = lambda g: nn.layer_gain(config, g)  # noqa: E731
    return {
        "pi": nn.torso_init(ks[0], obs_dim, config),
        "vf": nn.torso_init(ks[1], obs_dim, config),
        "trans": nn.torso_init(ks[2], obs_dim, config),
        "head": nn.head_init(ks[3], width, spec, O, gain=gain(0.01), log_std_init=config.log_std_init),
        "option": nn.dense_init(ks[4], width, O, gain=gain(1.0)),
        "switch": nn.dense_init(ks[5], width, 1, gain=gain(1.0)),
        "q": nn.dense_init(ks[6], width, O, gain=gain(1.0)),
    }


def authors_forward(params: Params, obs: jax.Array, spec: ActionSpec, n_options: int, activation: str = "tanh"):
    """(action dists (..., O, n), log pi_Omega(.|s) (..., O), switch probability (...), Q (..., O))."""
    dist = nn.head_apply(params["head"], nn.mlp(params["pi"], obs, activation), spec, n_options)
    latent = nn.mlp(params["trans"], obs, activation)
    log_option_policy = jax.nn.log_softmax(nn.dense(params["option"], latent), axis=-1)
    switch = jax.nn.sigmoid(nn.dense(params["switch"], latent))[..., 0]
    q = nn.dense(params["q"], nn.mlp(params["vf"], obs, activation))
    return dist, log_option_policy, switch, q


def switch_mixed_gae(
    rewards: jax.Array,
    q: jax.Array,
    next_q: jax.Array,
    switch: jax.Array,
    option_policy: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: float | jax.Array,
    gae_lambda: float | jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Per-option GAE through the authors' option switch, backwards over time (axis 0):

    y_t(j) = r_t + gamma (1 - term_t) Q(s_{t+1}, j) + gamma lambda (1 - done_t) A_{t+1}(j)
    A_t(i) = (1 - b_t) y_t(i) + b_t sum_j pi_Omega(j|s_t) y_t(j) - Q(s_t, i),   A_T = 0,

    b_t the switch probability after step t (1 at an episode start), with which the next
    option is redrawn from pi_Omega(.|s_t). This is SOAP's per-option GAE
    (``soap.option_gae``) with the option transition P(j|i) = (1 - b) [i = j] + b pi_Omega(j),
    whose rows sum to one. Shapes: q/next_q/option_policy (T, *B, O), the others (T, *B).
    Returns (A, A + Q), both (T, *B, O).
    """
    b = expand_like(switch, q)[..., None]
    transition = (1.0 - b) * jnp.eye(q.shape[-1], dtype=q.dtype) + b * option_policy[..., None, :]
    adv, ret, _ = option_gae(rewards, q, next_q, transition, terminated, done, gamma, gae_lambda)
    return adv, ret


class PPOCAuthors(Algorithm):
    """PPOC as the SOAP authors' public repository trains it (its ``ppoc`` package), which
    departs from the Option-Critic form of ``PPOC`` above (docs/reference.md#option-agents)
    in four ways:

    - one switch probability b(s_t) per state, not a termination per option, applied after
      acting: z_{t+1} = z_t with probability 1 - b(s_t), else z_{t+1} ~ pi_Omega(.|s_t);
      at an episode start z_0 ~ pi_Omega(.|s_0) and b is 1;
    - b and pi_Omega sit on a third MLP of their own;
    - advantages are per option through the switch (``switch_mixed_gae``), and the sampled
      option's, normalised per minibatch (A), drive every loss;
    - the switch loss is mean b(s_t) A (no Q-based termination advantage, no margin), the
      option loss -mean log pi_Omega(z_t|s_t) A, with no option entropy bonus.

    Greedy evaluation takes the most likely option and action and switches when b >= 1/2.
    """

    name = "ppoc"

    def init_params(self, key, obs_dim, spec, config):
        return authors_init(key, obs_dim, spec, config)

    def initial_memory(self, config, spec):
        return option_memory(0, True)

    def act(self, params, memory, obs, key, config, spec, greedy):
        dist, log_option_policy, switch, q = authors_forward(params, obs, spec, config.n_options, config.activation)
        k_first, k_action, k_switch, k_next = jax.random.split(key, 4)

        def draw(k):
            return (jnp.argmax(log_option_policy) if greedy else jax.random.categorical(k, log_option_policy)).astype(jnp.int32)

        start = memory["start"]
        option = jnp.where(start, draw(k_first), memory["option"])
        action = nn.mode_head(dist, option, spec) if greedy else nn.sample_head(k_action, params["head"], dist, option, spec)
        logp = nn.log_prob(params["head"], dist, action, spec)[option]
        b = jnp.where(start, 1.0, switch)
        switched = (b >= 0.5) if greedy else jax.random.bernoulli(k_switch, b)
        option_next = jnp.where(switched, draw(k_next), option)
        record = {"value": q, "logp": logp, "option": option, "switch": b,
                  "option_policy": jnp.exp(log_option_policy)}
        return action, option_memory(option_next, False), record

    def value(self, params, memory, obs, config, spec):
        return authors_forward(params, obs, spec, config.n_options, config.activation)[3]

    def prepare(self, traj: Transition, next_values, config):
        rec = traj.record
        adv, ret = switch_mixed_gae(traj.reward, rec["value"], next_values, rec["switch"], rec["option_policy"],
                                    traj.terminated, traj.done, config.gamma, config.gae_lambda)
        return {"obs": traj.obs, "action": traj.action, "logp": rec["logp"], "option": rec["option"],
                "adv": _pick(adv, rec["option"]), "ret": _pick(ret, rec["option"])}

    def loss(self, params, batch, config, spec, clip):
        dist, log_option_policy, switch, q = authors_forward(params, batch["obs"], spec, config.n_options, config.activation)
        option = batch["option"]
        logp = _pick(nn.log_prob(params["head"], dist, batch["action"], spec), option)
        adv = normalize(batch["adv"])
        policy_loss = -ppo_clip_objective(jnp.exp(logp - batch["logp"]), adv, clip).mean()
        value_loss = jnp.mean((batch["ret"] - _pick(q, option)) ** 2)
        switch_loss = jnp.mean(switch * adv)
        option_loss = -jnp.mean(_pick(log_option_policy, option) * adv)
        ent = _pick(nn.entropy(params["head"], dist, spec), option).mean()
        loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * ent + switch_loss + option_loss
        return loss, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": ent,
                      "option_loss": option_loss, "termination_loss": switch_loss}
