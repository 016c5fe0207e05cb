"""Brax-style wrappers over the functional environment API (envs.core).

Each wrapper holds an inner environment ``env`` and has the same ``reset(key, params)`` /
``step(key, state, action, params)`` API, so wrappers stack; ``wrap`` builds the usual
training stack ``EpisodeStatistics(AutoReset(env))``. Apply them *before* ``jax.vmap``:
they are written for one (unbatched) environment.

Attribute access falls through to the inner environment (``wrapped.length`` reads the
corridor's length). The fall-through refuses dunder names and works only once ``env`` is
set, so ``copy.deepcopy`` and ``pickle`` (which look up ``__setstate__`` etc. on an object
whose ``__init__`` has not run) get a clean ``AttributeError`` instead of infinite
recursion.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Environment, PyTree, StepResult
from envs.spaces import Space


def tree_select(pred: jax.Array, on_true: PyTree, on_false: PyTree) -> PyTree:
    """Leafwise ``jnp.where(pred, on_true, on_false)``, broadcasting ``pred`` over trailing axes.

    ``pred`` has the batch shape (``()`` for one environment, ``(B,)`` for a batch); every
    leaf has that shape as its leading axes.
    """
    pred = jnp.asarray(pred)

    def select(a: jax.Array, b: jax.Array) -> jax.Array:
        a, b = jnp.asarray(a), jnp.asarray(b)
        p = pred.reshape(pred.shape + (1,) * (a.ndim - pred.ndim))
        return jnp.where(p, a, b)

    return jax.tree.map(select, on_true, on_false)


class Wrapper(Environment):
    """Base wrapper: forwards everything to ``self.env``; subclasses override ``reset``/``step``."""

    def __init__(self, env: Environment) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        # Only called when normal lookup fails. Dunder lookups (``__setstate__``,
        # ``__deepcopy__``, ...) and lookups before ``__init__`` ran (unpickling) must not
        # reach ``self.env``, or ``self.env`` would recurse into ``__getattr__`` forever.
        if name.startswith("__") and name.endswith("__"):
            raise AttributeError(name)
        try:
            env = self.__dict__["env"]
        except KeyError:
            raise AttributeError(name) from None
        return getattr(env, name)

    @property
    def name(self) -> str:  # type: ignore[override]
        return self.env.name

    @property
    def unwrapped(self) -> Environment:
        env = self.env
        while isinstance(env, Wrapper):
            env = env.env
        return env

    @property
    def default_params(self) -> Any:
        return self.env.default_params

    def reset(self, key: jax.Array, params: Any) -> tuple[PyTree, Any]:
        return self.env.reset(key, params)

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any) -> StepResult:
        return self.env.step(key, state, action, params)

    def reset_reusing(self, key: jax.Array, state: Any, params: Any) -> tuple[PyTree, Any]:
        """The inner environment's ``reset_reusing`` where this wrapper keeps the inner
        ``reset`` (its state is then the inner state, as in ``AutoReset``), so buffer reuse
        survives wrappers stacked under ``AutoReset``; ``reset`` where it overrides ``reset``
        (its state is its own), as ``Environment.reset_reusing`` does."""
        if type(self).reset is Wrapper.reset:
            return self.env.reset_reusing(key, state, params)
        return super().reset_reusing(key, state, params)

    def observation_space(self, params: Any) -> Space:
        return self.env.observation_space(params)

    def action_space(self, params: Any) -> Space:
        return self.env.action_space(params)

    def render(self, state: Any, params: Any) -> np.ndarray:
        return self.env.render(state, params)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.env!r})"


class AutoReset(Wrapper):
    """Same-step auto-reset: an episode end returns the first obs/state of a fresh episode.

    On a step with ``terminated | truncated`` the returned observation and state come from
    ``env.reset(reset_key, params)`` with a fresh key (so every episode draws its own goal
    side / level, unlike a wrapper that restores one saved first state): half of a split
    of the step's key, or the whole key where the environment says its step does not read
    it (``step_uses_key = False``). The observation
    the finished episode ended on goes to ``info["final_observation"]`` (on every step, so
    the info structure is fixed; it equals the returned observation when no episode
    ended): bootstrap a truncated episode from it. ``info`` itself still describes the
    finished step, since ``reset`` returns no info, so no separate ``final_info`` is kept.

    Environments reset from data held in ``params`` (the maze env indexes a bank of
    pre-generated levels), so a reset is a gather and a few random draws, never level
    generation. Two ways to pay for it:

    * ``lazy=False`` (default): compute the reset on every step and select it with
      ``jnp.where``. Branch-free; the right choice under ``jax.vmap``, where a
      ``lax.cond`` lowers to the same select anyway. The reset is
      ``env.reset_reusing(key, stepped_state, params)``: buffers it hands back from the
      stepped state are left in place by the select (XLA folds ``where(p, x, x)`` to x).
    * ``lazy=True``: compute the reset inside ``lax.cond(any(done), ...)``, which skips it
      on steps where no episode ends when the predicate is not batched (one environment
      under jit, or this wrapper outside an already-batched env). Results are identical.

    When the environment's observation is a function of its state
    (``env.observation_from_state``, gymnax's ``get_obs``), the non-lazy path selects the
    state first and builds one observation from it, so a step builds the observation once
    instead of twice plus a select (the step's own observation is then only computed if
    ``info["final_observation"]`` is used). The outputs are the same either way.
    """

    def __init__(self, env: Environment, lazy: bool = False) -> None:
        super().__init__(env)
        self.lazy = bool(lazy)

    def step(self, key: jax.Array, state: Any, action: jax.Array, params: Any) -> StepResult:
        if self.env.step_uses_key:
            step_key, reset_key = jax.random.split(key)
        else:  # the step ignores its key, so the reset may have all of it
            step_key = reset_key = key
        obs, next_state, reward, terminated, truncated, info = self.env.step(
            step_key, state, action, params
        )
        done = jnp.logical_or(terminated, truncated)
        if self.lazy:
            reset_obs, reset_state = jax.lax.cond(
                jnp.any(done),
                lambda: self.env.reset(reset_key, params),
                lambda: (obs, next_state),
            )
        elif self.env.observation_from_state:
            _, reset_state = self.env.reset_reusing(reset_key, next_state, params)
            state = tree_select(done, reset_state, next_state)
            info = {**info, "final_observation": obs}
            return self.env.get_obs(state, params), state, reward, terminated, truncated, info
        else:
            reset_obs, reset_state = self.env.reset_reusing(reset_key, next_state, params)
        info = {**info, "final_observation": obs}
        return (
            tree_select(done, reset_obs, obs),
            tree_select(done, reset_state, next_state),
            reward,
            terminated,
            truncated,
            info,
        )


@struct.dataclass
class EpisodeStatisticsState:
    env_state: Any
    episode_return: jax.Array  # float32: return so far of the running episode
    episode_length: jax.Array  # int32: steps so far of the running episode
    returned_episode_return: jax.Array  # float32: return of the last finished episode
    returned_episode_length: jax.Array  # int32: length of the last finished episode


class EpisodeStatistics(Wrapper):
    """Running episode return and length (PureJaxRL's LogWrapper, with term/trunc split).

    ``info["episode_return"]`` / ``info["episode_length"]`` hold the return
    ``sum_t r_t`` (undiscounted) and the number of steps of the last finished episode;
    ``info["returned_episode"]`` is true on the step that finished it, so
    ``info["episode_return"][info["returned_episode"]]`` lists exactly the finished
    episodes' returns. Put it outside ``AutoReset``; the running sums restart at every
    episode end either way.
    """

    def reset(self, key: jax.Array, params: Any) -> tuple[PyTree, EpisodeStatisticsState]:
        obs, env_state = self.env.reset(key, params)
        zero_f, zero_i = jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32)
        return obs, EpisodeStatisticsState(env_state, zero_f, zero_i, zero_f, zero_i)

    def step(
        self, key: jax.Array, state: EpisodeStatisticsState, action: jax.Array, params: Any
    ) -> StepResult:
        obs, env_state, reward, terminated, truncated, info = self.env.step(
            key, state.env_state, action, params
        )
        done = jnp.logical_or(terminated, truncated)
        episode_return = state.episode_return + jnp.asarray(reward, jnp.float32)
        episode_length = state.episode_length + 1
        returned_return = jnp.where(done, episode_return, state.returned_episode_return)
        returned_length = jnp.where(done, episode_length, state.returned_episode_length)
        new_state = EpisodeStatisticsState(
            env_state=env_state,
            episode_return=jnp.where(done, 0.0, episode_return).astype(jnp.float32),
            episode_length=jnp.where(done, 0, episode_length).astype(jnp.int32),
            returned_episode_return=returned_return,
            returned_episode_length=returned_length,
        )
        info = {
            **info,
            "episode_return": returned_return,
            "episode_length": returned_length,
            "returned_episode": done,
        }
        return obs, new_state, reward, terminated, truncated, info

    def render(self, state: EpisodeStatisticsState, params: Any) -> np.ndarray:
        return self.env.render(state.env_state, params)


def wrap(
    env: Environment,
    auto_reset: bool = True,
    episode_statistics: bool = True,
    lazy_reset: bool = False,
) -> Environment:
    """The training stack: ``EpisodeStatistics(AutoReset(env))`` (either layer optional)."""
    if auto_reset:
        env = AutoReset(env, lazy=lazy_reset)
    if episode_statistics:
        env = EpisodeStatistics(env)
    return env
