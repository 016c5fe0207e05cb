"""Observation and reward normalisation whose running statistics are part of the environment state.

Running moments (Chan, Golub and LeVeque's parallel update of Welford's algorithm, the
update of Gymnasium's ``RunningMeanStd`` and SB3's ``VecNormalize``): with ``n`` observations
of mean ``mu`` and (population) variance ``var`` so far and a batch of ``n_b`` observations of
mean ``mu_b`` and variance ``var_b``::

    delta = mu_b - mu,   n' = n + n_b,   mu' = mu + delta n_b / n'
    var'  = (var n + var_b n_b + delta^2 n n_b / n') / n'

The statistics start at ``mu = 0, var = 1, n = 1e-4`` (Gymnasium's ``epsilon`` count), and an
observation is returned as ``clip((o - mu) / sqrt(var + 1e-8), -clip, clip)`` with the
statistics *after* the update that includes ``o`` (Gymnasium's order).

How a training loop uses it (PPO-style, a batch of ``B`` environments)::

    env = NormalizeObservation(AutoReset(mjx_env), axis_name="envs")   # outside AutoReset
    reset = jax.vmap(env.reset, in_axes=(0, None), axis_name="envs")
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None), axis_name="envs")
    obs, state = reset(keys, params)           # inside the jitted train(): rollouts update
    obs, state, reward, term, trunc, info = step(keys, state, actions, params)
    # info["final_observation"] is normalised with the same statistics.

``axis_name`` pools the update over the whole vmapped batch (``lax.psum`` over that axis):
every environment then holds the same statistics, as one ``VecNormalize`` over ``B``
environments would. Without it each environment keeps statistics of its own stream.
The wrapper must sit *outside* ``AutoReset`` so an episode end does not reset the
statistics. For evaluation, freeze them: build ``NormalizeObservation(..., update=False)``
and start from the trained statistics, ``eval_env.reset_with_stats(key, params,
stats_of(train_state))`` (``stats_of`` takes environment 0's copy of a batched state), so
evaluation neither changes nor is changed by what it sees. Save ``state.stats`` with the
policy: a policy trained on normalised observations is only usable with them.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Environment, StepResult
from envs.spaces import Box
from envs.wrappers import Wrapper

INITIAL_COUNT = 1e-4  # Gymnasium's RunningMeanStd(epsilon=1e-4)
VARIANCE_EPSILON = 1e-8


@struct.dataclass
class RunningMeanStd:
    """Running mean, population variance and (float) count of a stream of vectors."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, shape: tuple[int, ...]) -> "RunningMeanStd":
        return cls(
            mean=jnp.zeros(shape, jnp.float32),
            var=jnp.ones(shape, jnp.float32),
            count=jnp.asarray(INITIAL_COUNT, jnp.float32),
        )


def combine_moments(
    stats: RunningMeanStd, batch_mean: jax.Array, batch_var: jax.Array, batch_count: jax.Array
) -> RunningMeanStd:
    """The parallel update of ``stats`` with a batch's moments (module docstring)."""
    batch_count = jnp.asarray(batch_count, jnp.float32)
    delta = batch_mean - stats.mean
    total = stats.count + batch_count
    mean = stats.mean + delta * batch_count / total
    m2 = (
        stats.var * stats.count
        + batch_var * batch_count
        + jnp.square(delta) * stats.count * batch_count / total
    )
    return RunningMeanStd(mean=mean, var=m2 / total, count=total)


def update(stats: RunningMeanStd, batch: jax.Array) -> RunningMeanStd:
    """Update with a batch of observations ``batch`` of shape ``(n_b, *shape)``."""
    batch = jnp.asarray(batch, jnp.float32)
    return combine_moments(stats, batch.mean(0), batch.var(0), batch.shape[0])


def update_over_axis(stats: RunningMeanStd, obs: jax.Array, axis_name: str | None) -> RunningMeanStd:
    """Update with one observation per member of the vmapped axis ``axis_name`` (pooled
    with ``lax.psum``), or with this one observation when ``axis_name`` is None."""
    obs = jnp.asarray(obs, jnp.float32)
    if axis_name is None:
        return combine_moments(stats, obs, jnp.zeros_like(obs), 1.0)
    count = jax.lax.psum(jnp.ones((), jnp.float32), axis_name)
    mean = jax.lax.psum(obs, axis_name) / count
    var = jax.lax.psum(jnp.square(obs - mean), axis_name) / count
    return combine_moments(stats, mean, var, count)


def normalize(stats: RunningMeanStd, obs: jax.Array, clip: float | None = 10.0) -> jax.Array:
    """``clip((obs - mean) / sqrt(var + 1e-8), -clip, clip)`` (no clipping when ``clip`` is None)."""
    z = (jnp.asarray(obs, jnp.float32) - stats.mean) / jnp.sqrt(stats.var + VARIANCE_EPSILON)
    return z if clip is None else jnp.clip(z, -clip, clip)


@struct.dataclass
class NormalizeState:
    env_state: Any
    stats: RunningMeanStd


def stats_of(state: NormalizeState, index: int = 0) -> RunningMeanStd:
    """The statistics of environment ``index`` of a batched state (all equal when pooled);
    an unbatched state's statistics are returned as they are."""
    if jnp.ndim(state.stats.count) == 0:
        return state.stats
    return jax.tree.map(lambda x: x[index], state.stats)


class NormalizeObservation(Wrapper):
    """Normalise a flat Box observation by running statistics kept in the state.

    ``update=False`` freezes the statistics (evaluation); ``clip`` bounds the normalised
    observation (SB3's ``clip_obs=10``; None for Gymnasium's unclipped wrapper);
    ``axis_name`` names the ``jax.vmap`` axis to pool the update over (module docstring).
    """

    def __init__(
        self,
        env: Environment,
        axis_name: str | None = None,
        update: bool = True,
        clip: float | None = 10.0,
    ) -> None:
        super().__init__(env)
        self.axis_name = axis_name
        self.update = bool(update)
        self.clip = clip

    def _observe(self, stats: RunningMeanStd, obs: jax.Array) -> tuple[jax.Array, RunningMeanStd]:
        if self.update:
            stats = update_over_axis(stats, obs, self.axis_name)
        return normalize(stats, obs, self.clip), stats

    def reset_with_stats(
        self, key: jax.Array, params: Any, stats: RunningMeanStd
    ) -> tuple[jax.Array, NormalizeState]:
        """Reset, starting from the given statistics (updated unless frozen)."""
        obs, env_state = self.env.reset(key, params)
        obs, stats = self._observe(stats, obs)
        return obs, NormalizeState(env_state, stats)

    def reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, NormalizeState]:
        shape = self.env.observation_space(params).shape
        return self.reset_with_stats(key, params, RunningMeanStd.create(tuple(shape)))

    def step(self, key: jax.Array, state: NormalizeState, action: jax.Array, params: Any) -> StepResult:
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            key, state.env_state, action, params
        )
        obs, stats = self._observe(state.stats, obs)
        if "final_observation" in info:
            info = {**info, "final_observation": normalize(stats, info["final_observation"], self.clip)}
        return obs, NormalizeState(env_state, stats), reward, terminated, truncated, info

    def observation_space(self, params: Any) -> Box:
        shape = tuple(self.env.observation_space(params).shape)
        bound = np.full(shape, np.inf if self.clip is None else float(self.clip), np.float32)
        return Box(low=-bound, high=bound, shape=shape, dtype=jnp.float32)

    def render(self, state: NormalizeState, params: Any) -> np.ndarray:
        return self.env.render(state.env_state, params)

    def __repr__(self) -> str:
        return f"NormalizeObservation({self.env!r}, axis_name={self.axis_name!r}, update={self.update})"


@struct.dataclass
class NormalizeRewardState:
    env_state: Any
    returns: jax.Array  # the running discounted return R_t of the current episode
    stats: RunningMeanStd  # running moments of R_t (shape ())


class NormalizeReward(Wrapper):
    """Scale rewards as SB3's ``VecNormalize(norm_reward=True)`` does (rl-zoo's ``normalize: true``).

    With R_t = gamma R_{t-1} + r_t the running discounted return (R reset to 0 after an episode
    end) and var its running variance (the moments above, pooled over ``axis_name``), the
    reward returned is clip(r_t / sqrt(var + 1e-8), -clip, clip), var including R_t. The
    returns are not centred. Put it outside ``EpisodeStatistics`` so episode returns stay raw,
    as SB3's Monitor sits inside VecNormalize. Observations pass through unchanged.
    """

    def __init__(self, env: Environment, gamma: float | jax.Array, axis_name: str | None = None,
                 clip: float = 10.0) -> None:
        super().__init__(env)
        self.gamma = gamma
        self.axis_name = axis_name
        self.clip = clip

    def reset(self, key: jax.Array, params: Any) -> tuple[Any, NormalizeRewardState]:
        obs, env_state = self.env.reset(key, params)
        return obs, NormalizeRewardState(env_state, jnp.zeros((), jnp.float32), RunningMeanStd.create(()))

    def step(self, key: jax.Array, state: NormalizeRewardState, action: jax.Array, params: Any) -> StepResult:
        obs, env_state, reward, terminated, truncated, info = self.env.step(key, state.env_state, action, params)
        reward = jnp.asarray(reward, jnp.float32)
        returns = state.returns * self.gamma + reward
        stats = update_over_axis(state.stats, returns, self.axis_name)
        scaled = jnp.clip(reward / jnp.sqrt(stats.var + VARIANCE_EPSILON), -self.clip, self.clip)
        returns = jnp.where(jnp.logical_or(terminated, truncated), 0.0, returns)
        return obs, NormalizeRewardState(env_state, returns, stats), scaled, terminated, truncated, info

    def render(self, state: NormalizeRewardState, params: Any) -> np.ndarray:
        return self.env.render(state.env_state, params)


def find_state(state: Any, kind: type) -> Any:
    """The first state of type ``kind`` down a wrapper stack's ``env_state`` chain (None if none)."""
    while state is not None and not isinstance(state, kind):
        state = getattr(state, "env_state", None)
    return state


__all__ = [
    "NormalizeObservation",
    "NormalizeReward",
    "NormalizeRewardState",
    "NormalizeState",
    "RunningMeanStd",
    "combine_moments",
    "find_state",
    "normalize",
    "stats_of",
    "update",
    "update_over_axis",
]
