"""The one PPO core every agent shares (Stable Baselines 3 semantics;
docs/reference.md#option-agents).

A whole run is ``train(key, config, algorithm) -> metrics``, nested ``lax.scan``s:

    update (n_updates) -> rollout (n_steps, envs batched) -> bootstrap -> algorithm.prepare
                       -> epochs (n_epochs) -> minibatches -> Adam (or RMSprop) step

so ``jax.jit(jax.vmap(lambda k: train(k, config, algorithm)))(keys)`` trains all seeds in
one program. The core owns everything the agents share: the rollout with auto-reset,
episode statistics, value bootstrapping (only on truncation that is not termination),
learning-rate and clip schedules, shuffled minibatch epochs, gradient-norm clipping and
Adam (eps 1e-5) or RMSprop (``config.optimizer``), the observation preprocessing of the
chosen network (``config.network``: flattened, or a CNN's image) and the greedy
evaluation. An ``Algorithm`` adds only what differs: its networks, its per-step memory
(option belief, sampled option, LSTM state), what it records per step, how it turns a
rollout into training targets, its loss, and whether it trains on minibatch epochs (the
PPO family) or takes one step on the whole rollout (A2C: ``minibatches = False``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from envs import registry
from envs.normalize import NormalizeObservation, NormalizeReward, NormalizeState, find_state, stats_of
from envs.wrappers import AutoReset, EpisodeStatistics, tree_select
from jaxplan.agents.config import TrainConfig
from jaxplan.agents.networks import ActionSpec, Params, observation_input
from jaxplan.runner import progress

PyTree = Any


# --- shared pure functions ---------------------------------------------------------------

def expand_like(x: jax.Array, like: jax.Array) -> jax.Array:
    x = jnp.asarray(x)
    return x.reshape(x.shape + (1,) * (like.ndim - x.ndim))


def complement_like(flag: jax.Array, like: jax.Array) -> jax.Array:
    """1 - ``flag`` in ``like``'s dtype, broadcast against ``like`` (e.g. not-done masks)."""
    return 1.0 - expand_like(flag, like).astype(like.dtype)


def gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: float | jax.Array,
    gae_lambda: float | jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation (Schulman et al. 2016) as a reverse scan over time.

    delta_t = r_t + gamma (1 - terminated_t) V'_t - V_t,
    A_t = delta_t + gamma lambda (1 - done_t) A_{t+1},   A_T = 0;  returns (A, A + V).

    ``V'_t`` is the value of the observation that step t led to (the final observation
    when the episode ended, so a truncated episode is bootstrapped and a terminated one is
    not). Time is axis 0; ``rewards``/``terminated``/``done`` have shape (T, *B) and
    ``values``/``next_values`` (T, *B, *E): trailing value axes broadcast.
    """
    r = expand_like(rewards, values)
    not_term = complement_like(terminated, values)
    not_done = complement_like(done, values)
    delta = r + gamma * not_term * next_values - values

    def backward(next_adv, inputs):
        d, nd = inputs
        adv = d + gamma * gae_lambda * nd * next_adv
        return adv, adv

    _, adv = jax.lax.scan(backward, jnp.zeros_like(values[0]), (delta, not_done), reverse=True)
    return adv, adv + values


def normalize(x: jax.Array, eps: float = 1e-8) -> jax.Array:
    """SB3's per-minibatch advantage normalisation over all entries (unbiased std)."""
    return (x - x.mean()) / (jnp.std(x, ddof=1) + eps)


def ppo_clip_objective(ratio: jax.Array, advantage: jax.Array, clip: float | jax.Array) -> jax.Array:
    """PPO's clipped surrogate min(r A, clip(r, 1 - eps, 1 + eps) A) (to be maximised)."""
    return jnp.minimum(ratio * advantage, jnp.clip(ratio, 1.0 - clip, 1.0 + clip) * advantage)


def progress_remaining(update_index: jax.Array, config: TrainConfig) -> jax.Array:
    """SB3's progress after the rollout of update k: 1 - steps so far / total (>= 0)."""
    done_steps = (update_index + 1) * config.rollout_size
    return jnp.maximum(1.0 - done_steps / config.total_steps, 0.0)


# --- the algorithm interface -------------------------------------------------------------

@struct.dataclass
class Transition:
    """One rollout step of every env (leaves (N, ...); stacked over time by the scan)."""

    obs: jax.Array  # s_t as the network reads it (observation_input): flat float32, or a CNN's image
    action: jax.Array
    reward: jax.Array
    terminated: jax.Array
    done: jax.Array  # terminated | truncated
    first: jax.Array  # s_t is the first observation of its episode
    final_obs: jax.Array  # the observation step t led to, before any auto-reset
    memory: PyTree  # the agent's memory when it acted at t (after any reset)
    memory_next: PyTree  # the memory after step t, before any reset
    record: dict[str, jax.Array]  # what the algorithm stored; record["value"] is V(s_t)


def trajectory_gae(traj: Transition, next_values: jax.Array, config: TrainConfig) -> tuple[jax.Array, jax.Array]:
    """``gae`` of a rollout on its recorded values: (advantages, returns)."""
    return gae(traj.reward, traj.record["value"], next_values, traj.terminated, traj.done,
               config.gamma, config.gae_lambda)


class Algorithm:
    """What one agent adds to the core. All methods are pure; ``act`` sees one env."""

    name: str = ""
    # True: minibatches are whole (n_steps-long) env sequences (recurrent policies).
    sequence_minibatches: bool = False
    # False: one gradient step per rollout on the whole (n_steps * n_envs) batch, with no
    # epochs or minibatches (n_epochs and batch_size unused): A2C.
    minibatches: bool = True

    def init_params(self, key: jax.Array, obs_dim: int | tuple[int, int, int], spec: ActionSpec,
                    config: TrainConfig) -> Params:
        """``obs_dim``: the flat observation's size, or the (H, W, C) image shape where
        ``config.network`` is "cnn" (``networks.observation_input``)."""
        raise NotImplementedError

    def initial_memory(self, config: TrainConfig, spec: ActionSpec) -> PyTree:
        """The memory at every episode start (one env)."""
        return ()

    def act(
        self, params: Params, memory: PyTree, obs: jax.Array, key: jax.Array,
        config: TrainConfig, spec: ActionSpec, greedy: bool,
    ) -> tuple[jax.Array, PyTree, dict[str, jax.Array]]:
        """(action, memory after this step, record); record["value"] is V(s_t)."""
        raise NotImplementedError

    def value(self, params: Params, memory: PyTree, obs: jax.Array, config: TrainConfig, spec: ActionSpec) -> jax.Array:
        """The value (same shape as record["value"]) of ``obs`` seen with ``memory``."""
        raise NotImplementedError

    def prepare(self, traj: Transition, next_values: jax.Array, config: TrainConfig) -> dict[str, jax.Array]:
        """Training targets from a rollout (leaves (T, N, ...))."""
        raise NotImplementedError

    def loss(
        self, params: Params, batch: dict[str, jax.Array], config: TrainConfig,
        spec: ActionSpec, clip: jax.Array,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """(loss to minimise, scalars to log) on one minibatch."""
        raise NotImplementedError


# --- episode statistics ------------------------------------------------------------------

@struct.dataclass
class EpisodeBuffer:
    """Ring buffer of the last ``window`` finished episodes' returns (SB3's ep_info_buffer)."""

    returns: jax.Array  # (window,)
    count: jax.Array  # int32: episodes finished so far

    @staticmethod
    def create(window: int) -> "EpisodeBuffer":
        return EpisodeBuffer(jnp.zeros((window,), jnp.float32), jnp.zeros((), jnp.int32))

    def add(self, finished: jax.Array, episode_return: jax.Array) -> "EpisodeBuffer":
        """Append the returns of the envs with ``finished`` set, in env order."""
        window = self.returns.shape[0]
        finished = finished.astype(jnp.int32)
        slot = (self.count + jnp.cumsum(finished) - 1) % window
        slot = jnp.where(finished > 0, slot, window)  # out of range: dropped
        returns = self.returns.at[slot].set(episode_return.astype(jnp.float32), mode="drop")
        return EpisodeBuffer(returns, self.count + finished.sum())

    def mean(self) -> jax.Array:
        """Mean return of the buffered episodes (NaN before the first one ends)."""
        window = self.returns.shape[0]
        n = jnp.minimum(self.count, window)
        valid = jnp.arange(window) < n
        return jnp.where(n > 0, jnp.sum(jnp.where(valid, self.returns, 0.0)) / jnp.maximum(n, 1), jnp.nan)


# --- training ----------------------------------------------------------------------------

ENV_AXIS = "envs"  # name of the vmap axis over a run's environments (pooled normalisation)


def make_env(config: TrainConfig) -> tuple[Any, Any]:
    """The environment and its params. Built eagerly although ``train`` calls this while
    being traced: an environment that caches params computed with jnp (Maze3D's level
    bank) would otherwise keep this trace's tracers and leak them into the next program
    (envs/mjx/base.device_model guards itself the same way)."""
    with jax.ensure_compile_time_eval():
        return registry.make(config.env, **dict(config.env_kwargs))


def optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Gradient-norm clipping to ``max_grad_norm``, then the step direction the core scales
    by -lr: Adam (eps ``adam_eps``), or with ``optimizer = "rmsprop"`` torch's RMSprop as
    SB3's A2C uses it, v <- alpha v + (1 - alpha) g^2 from v = 0, step g / (sqrt(v) + eps)
    (``rmsprop_alpha``, ``rmsprop_eps``; no momentum, not centred)."""
    if config.optimizer == "rmsprop":
        scale = optax.scale_by_rms(decay=config.rmsprop_alpha, eps=config.rmsprop_eps, eps_in_sqrt=False)
    else:
        scale = optax.scale_by_adam(eps=config.adam_eps)
    return optax.chain(optax.clip_by_global_norm(config.max_grad_norm), scale)


def training_env(base_env: Any, config: TrainConfig) -> Any:
    """The training stack: ``EpisodeStatistics(AutoReset(env))``, with observation
    normalisation (running moments pooled over the ``ENV_AXIS`` batch, as one SB3
    ``VecNormalize`` over the run's envs) between the two when ``config.normalize_obs``, and
    reward scaling by the running std of the discounted return (``envs.normalize.NormalizeReward``,
    gamma = ``config.gamma``, pooled the same way) outside them when ``config.normalize_reward``,
    so the episode statistics stay raw."""
    env = AutoReset(base_env)
    if config.normalize_obs:
        env = NormalizeObservation(env, axis_name=ENV_AXIS)
    env = EpisodeStatistics(env)
    if config.normalize_reward:
        env = NormalizeReward(env, config.gamma, axis_name=ENV_AXIS)
    return env


def observation_stats(env_state: Any, config: TrainConfig) -> Any:
    """The observation statistics in a batched training-env state (None without)."""
    if not config.normalize_obs:
        return None
    return stats_of(find_state(env_state, NormalizeState))


class UpdateCarry(NamedTuple):
    """What one update passes to the next (env leaves batched over the N envs)."""

    params: Params
    opt_state: Any
    env_state: Any
    obs: PyTree  # the observation the next rollout step acts on
    memory: PyTree  # the agent's memory for that observation
    first: jax.Array  # (N,) bool: ``obs`` starts an episode
    episodes: EpisodeBuffer
    key: jax.Array


def _batched(tree: PyTree, n: int) -> PyTree:
    return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), tree)


def _minibatches(batch: PyTree, key: jax.Array, config: TrainConfig, sequences: bool) -> PyTree:
    """Shuffle and split a (T, N, ...) batch into (n_minibatches, ...) minibatches."""
    T, N = config.n_steps, config.n_envs
    size = min(config.batch_size, T * N)
    n_mb = (T * N) // size
    if sequences and N < n_mb:
        # Fewer envs than minibatches (MuJoCo's one env): each env's rollout is cut into
        # chunks of T / (n_mb / N) steps, shuffled, one chunk sequence per minibatch, as
        # sb3-contrib's recurrent buffer does; each chunk starts from its stored memory
        # (the recurrent loss reads it at the chunk's first step).
        chunks = n_mb // N
        length = T // chunks
        perm = jax.random.permutation(key, chunks * N)

        def split(x):
            x = x[: chunks * length].reshape((chunks, length, N) + x.shape[2:])
            x = jnp.moveaxis(x, 2, 1).reshape((chunks * N, length, 1) + x.shape[3:])
            return jnp.take(x, perm, axis=0)
    elif sequences:  # whole sequences: shuffle envs, keep time order
        perm = jax.random.permutation(key, N)
        per = N // n_mb

        def split(x):
            x = jnp.take(x, perm, axis=1)
            x = x.reshape((T, n_mb, per) + x.shape[2:])
            return jnp.moveaxis(x, 1, 0)
    else:
        perm = jax.random.permutation(key, T * N)

        def split(x):
            x = x.reshape((T * N,) + x.shape[2:])
            return jnp.take(x, perm, axis=0).reshape((n_mb, size) + x.shape[1:])

    return jax.tree.map(split, batch)


def train(key: jax.Array, config: TrainConfig, algorithm: Algorithm) -> dict[str, jax.Array]:
    """Train one agent from ``key``; returns per-run metrics (jit/vmap friendly).

    Metrics: ``return`` (mean return of the last 100 training episodes, the thesis'
    metric), ``greedy_return`` (mean return of ``eval_envs`` greedy episodes after
    training), ``episodes`` (training episodes finished), and the learning curve
    ``curve_steps`` / ``curve_return`` (the running last-100 mean after each kept update).
    """
    base_env, env_params = make_env(config)
    env = training_env(base_env, config)  # EpisodeStatistics([NormalizeObservation](AutoReset(env)))
    spec = ActionSpec.from_space(base_env.action_space(env_params))
    preprocess, obs_dim = observation_input(base_env.observation_space(env_params), config.network)
    N, T = config.n_envs, config.n_steps
    n_updates = config.n_updates

    key, k_init, k_reset = jax.random.split(key, 3)
    params = algorithm.init_params(k_init, obs_dim, spec, config)
    tx = optimizer(config)
    opt_state = tx.init(params)
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None), axis_name=ENV_AXIS)(jax.random.split(k_reset, N), env_params)
    memory0 = _batched(algorithm.initial_memory(config, spec), N)
    act = jax.vmap(
        lambda p, m, o, k: algorithm.act(p, m, o, k, config, spec, False), in_axes=(None, 0, 0, 0)
    )
    value = jax.vmap(lambda p, m, o: algorithm.value(p, m, o, config, spec), in_axes=(None, 0, 0))
    env_step = jax.vmap(env.step, in_axes=(0, 0, 0, None), axis_name=ENV_AXIS)
    flat = jax.vmap(preprocess)

    def rollout_step(carry, step_key):
        params, env_state, obs, memory, first, episodes = carry
        k_act, k_env = jax.random.split(step_key)
        obs_f = flat(obs)
        action, memory_next, record = act(params, memory, obs_f, jax.random.split(k_act, N))
        next_obs, env_state, reward, terminated, truncated, info = env_step(
            jax.random.split(k_env, N), env_state, jax.vmap(spec.to_env)(action), env_params
        )
        done = jnp.logical_or(terminated, truncated)
        episodes = episodes.add(info["returned_episode"], info["episode_return"])
        transition = Transition(
            obs=obs_f, action=action, reward=reward.astype(jnp.float32), terminated=terminated,
            done=done, first=first, final_obs=flat(info["final_observation"]), memory=memory,
            memory_next=memory_next, record=record,
        )
        memory = tree_select(done, memory0, memory_next)
        return (params, env_state, next_obs, memory, done, episodes), transition

    def optimise(params, opt_state, batch, key, lr, clip):
        def minibatch_step(carry, mb):
            params, opt_state = carry
            (_, info), grads = jax.value_and_grad(algorithm.loss, has_aux=True)(params, mb, config, spec, clip)
            updates, opt_state = tx.update(grads, opt_state, params)
            params = optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates))
            return (params, opt_state), info

        if not algorithm.minibatches:
            whole = jax.tree.map(lambda x: x.reshape((T * N,) + x.shape[2:]), batch)
            (params, opt_state), info = minibatch_step((params, opt_state), whole)
            return params, opt_state, info

        def epoch(carry, k):
            mbs = _minibatches(batch, k, config, algorithm.sequence_minibatches)
            return jax.lax.scan(minibatch_step, carry, mbs)

        (params, opt_state), info = jax.lax.scan(epoch, (params, opt_state), jax.random.split(key, config.n_epochs))
        return params, opt_state, jax.tree.map(jnp.mean, info)

    def update_step(carry: UpdateCarry, update_index):
        key, k_roll, k_opt = jax.random.split(carry.key, 3)
        rollout = (carry.params, carry.env_state, carry.obs, carry.memory, carry.first, carry.episodes)
        (params, env_state, obs, memory, first, episodes), traj = jax.lax.scan(
            rollout_step, rollout, jax.random.split(k_roll, T)
        )
        values = traj.record["value"]
        last_value = value(params, memory, flat(obs))
        bootstrap = jax.vmap(value, in_axes=(None, 0, 0))(params, traj.memory_next, traj.final_obs)
        following = jnp.concatenate([values[1:], last_value[None]], axis=0)
        next_values = jnp.where(expand_like(traj.done, values), bootstrap, following)
        batch = algorithm.prepare(traj, next_values, config)
        remaining = progress_remaining(update_index, config)
        lr = config.learning_rate * (remaining if config.anneal_lr else 1.0)
        clip = config.clip_range * (remaining if config.anneal_clip else 1.0)
        params, opt_state, info = optimise(params, carry.opt_state, batch, k_opt, lr, clip)
        out = {"curve_return": episodes.mean(), **info}
        progress.update(update_index, n_updates, config.rollout_size, out["curve_return"], "training return")
        return UpdateCarry(params, opt_state, env_state, obs, memory, first, episodes, key), out

    start = UpdateCarry(params, opt_state, env_state, obs, memory0, jnp.ones((N,), bool),
                        EpisodeBuffer.create(config.return_window), key)
    final, history = jax.lax.scan(update_step, start, jnp.arange(n_updates))

    keep = np.unique(np.linspace(0, n_updates - 1, min(config.curve_points, n_updates)).round().astype(int))
    metrics = {
        "return": final.episodes.mean(),
        "greedy_return": evaluate(final.params, evaluation_key(final.key), config, algorithm,
                                  observation_stats(final.env_state, config)),
        "episodes": final.episodes.count,
        "curve_steps": jnp.asarray((keep + 1) * config.rollout_size, jnp.int32),
        "curve_return": history["curve_return"][keep],
    }
    metrics.update({f"final_{k}": v[-1] for k, v in history.items() if k != "curve_return"})
    metrics["model"] = trained_model(final, config)
    return metrics


def trained_model(final: UpdateCarry, config: TrainConfig) -> dict[str, Any]:
    """What a run keeps of its agent (``jaxplan.runner.models``): the final parameters and
    optimiser state, the observation statistics its evaluation normalises with (with
    ``config.normalize_obs``) and the key ``train`` evaluates with (``evaluation_key``)."""
    model = {"params": final.params, "opt_state": final.opt_state, "key": jax.random.key_data(final.key)}
    if config.normalize_obs:
        model["obs_stats"] = observation_stats(final.env_state, config)
    return model


def evaluation_key(key: jax.Array) -> jax.Array:
    """The key of ``train``'s greedy evaluation, from the run's final key."""
    return jax.random.fold_in(key, 1)


def evaluation_env(config: TrainConfig) -> tuple[Any, Any]:
    """(env, params) of the greedy evaluation: ``config.eval_env_kwargs``'s where set."""
    return make_env(config if config.eval_env_kwargs is None else config.replace(env_kwargs=tuple(config.eval_env_kwargs)))


def evaluate(params: Params, key: jax.Array, config: TrainConfig, algorithm: Algorithm,
             obs_stats: Any = None) -> jax.Array:
    """Mean undiscounted return of ``config.eval_envs`` greedy episodes (the first episode
    of each env, at most ``eval_steps`` steps; the agent's memory runs as in training).
    With ``config.normalize_obs`` the observations are normalised by ``obs_stats``, the
    training run's final statistics, frozen. The environment is ``config.eval_env_kwargs``'s
    where set (e.g. levels not trained on)."""
    return greedy_episodes(params, key, config, algorithm, obs_stats)[0].mean()


def greedy_episodes(params: Params, key: jax.Array, config: TrainConfig, algorithm: Algorithm,
                    obs_stats: Any = None, envs: int | None = None) -> tuple[jax.Array, Any, jax.Array]:
    """``evaluate``'s episodes, ``envs`` of them (default ``config.eval_envs``): (return
    (E,), the states of ``evaluation_env`` before each step (steps, E, ...), alive (steps,
    E): the episode had not ended before that step)."""
    env, env_params = evaluation_env(config)
    spec = ActionSpec.from_space(env.action_space(env_params))
    preprocess, _ = observation_input(env.observation_space(env_params), config.network)
    E = config.eval_envs if envs is None else envs
    steps = config.eval_steps or int(env_params.max_steps)
    k_reset, k_steps = jax.random.split(key)
    if config.normalize_obs:
        env = NormalizeObservation(env, update=False)
        obs, state = jax.vmap(env.reset_with_stats, in_axes=(0, None, None))(
            jax.random.split(k_reset, E), env_params, obs_stats)
    else:
        obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, E), env_params)
    memory = _batched(algorithm.initial_memory(config, spec), E)
    act = jax.vmap(lambda m, o, k: algorithm.act(params, m, o, k, config, spec, True))
    env_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def body(carry, k):
        obs, state, memory, alive, total = carry
        before = (state.env_state if config.normalize_obs else state, alive)
        k_act, k_env = jax.random.split(k)
        action, memory, _ = act(memory, jax.vmap(preprocess)(obs), jax.random.split(k_act, E))
        obs, state, reward, terminated, truncated, _ = env_step(
            jax.random.split(k_env, E), state, jax.vmap(spec.to_env)(action), env_params
        )
        total = total + jnp.where(alive, reward, 0.0)
        alive = alive & ~(terminated | truncated)
        return (obs, state, memory, alive, total), before

    init = (obs, state, memory, jnp.ones((E,), bool), jnp.zeros((E,), jnp.float32))
    (_, _, _, _, total), (states, alive) = jax.lax.scan(body, init, jax.random.split(k_steps, steps))
    return total, states, alive
