"""Gymnasium (1.x) adapters for registry environments.

* ``GymnasiumEnv(env_name, **kwargs)``: one environment as a ``gymnasium.Env`` with NumPy
  observations (spaces from ``Space.to_gymnasium()``), jitted reset/step, seeding through
  ``reset(seed=...)`` and ``render_mode="rgb_array"``.
* ``GymnasiumVectorEnv(env_name, num_envs, autoreset_mode=...)``: a ``jax.vmap``-ed batch
  as a ``gymnasium.vector.VectorEnv``, following ``SyncVectorEnv``'s conventions for every
  ``AutoresetMode`` (next-step by default), its seeding (``seed=s`` seeds env i with
  ``s + i``) and its info layout (``info[k]`` with a mask ``info["_k"]``; same-step mode
  adds ``final_obs`` / ``final_info``). For the same seeds and actions it returns what
  ``SyncVectorEnv`` over ``GymnasiumEnv``s returns.
* ``register_gymnasium_envs()`` registers ``"jaxplan/<Name>"`` for every registry name
  (run on import of this module, and idempotent), so after ``import envs.gym_adapter``::

      gymnasium.make("jaxplan/Corridor-v0", length=3)
      gymnasium.make_vec("jaxplan/Corridor-v0", num_envs=8)  # uses GymnasiumVectorEnv

  or, without importing anything first, ``gymnasium.make("envs.gym_adapter:jaxplan/Corridor-v0")``.

Randomness: a seeded reset draws a 32-bit JAX seed from ``np_random``; from then on the
environment follows one JAX key chain (every reset and step splits it), so unseeded
resets are deterministic given the last seed, as Gymnasium's checker requires.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs import registry
from envs.core import Environment
from envs.spaces import Dict as DictSpace
from envs.spaces import Space
from envs.wrappers import tree_select

NAMESPACE = "jaxplan"
_RENDER_MODES = ["rgb_array"]


# --------------------------------------------------------------------------- helpers


def _jax_seed(rng: np.random.Generator) -> np.uint32:
    """A 32-bit seed for ``jax.random.key`` drawn from a NumPy generator."""
    return np.uint32(rng.integers(0, 2**32, dtype=np.uint64))


def _hashable_items(kwargs: dict[str, Any]) -> tuple[tuple[str, Any], ...] | None:
    items = tuple(sorted(kwargs.items()))
    try:
        hash(items)
    except TypeError:
        return None
    return items


@functools.lru_cache(maxsize=64)
def _cached_make(env_name: str, items: tuple[tuple[str, Any], ...]) -> tuple[Environment, Any]:
    return registry.make(env_name, **dict(items))


def _make(env_name: str, kwargs: dict[str, Any]) -> tuple[Environment, Any]:
    """``registry.make``, shared between adapters built with the same arguments (so the
    jitted functions below, cached per env object, compile once per process)."""
    items = _hashable_items(kwargs)
    return registry.make(env_name, **kwargs) if items is None else _cached_make(env_name, items)


def _per_env(builder: Callable[[Environment], Any]) -> Callable[[Environment], Any]:
    cached = functools.lru_cache(maxsize=64)(builder)

    def get(env: Environment) -> Any:
        try:
            return cached(env)
        except TypeError:  # unhashable env object
            return builder(env)

    return get


def _split(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    next_key, subkey = jax.random.split(key)
    return next_key, subkey


@_per_env
def _single_functions(env: Environment) -> tuple[Callable, Callable]:
    def reset(key, params):
        key, subkey = _split(key)
        obs, state = env.reset(subkey, params)
        return key, obs, state

    def step(key, state, action, params):
        key, subkey = _split(key)
        return (key, *env.step(subkey, state, action, params))

    return jax.jit(reset), jax.jit(step)


@_per_env
def _vector_functions(env: Environment) -> dict[str, Callable]:
    split_all = jax.vmap(_split)
    reset_all = jax.vmap(env.reset, in_axes=(0, None))
    step_all = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def rekey(keys, seeds, use_seed):
        return jnp.where(use_seed, jax.vmap(jax.random.key)(seeds), keys)

    def reset(keys, params):
        keys, subkeys = split_all(keys)
        obs, states = reset_all(subkeys, params)
        return keys, obs, states

    def reset_masked(keys, obs, states, mask, params):
        new_keys, new_obs, new_states = reset(keys, params)
        return (
            jnp.where(mask, new_keys, keys),
            tree_select(mask, new_obs, obs),
            tree_select(mask, new_states, states),
        )

    def step_next(keys, states, actions, needs_reset, params):
        # Next-step autoreset: envs that ended last step reset now (reward 0, not done).
        keys, subkeys = split_all(keys)
        obs, next_states, reward, terminated, truncated, info = step_all(
            subkeys, states, actions, params
        )
        reset_obs, reset_states = reset_all(subkeys, params)
        return (
            keys,
            tree_select(needs_reset, reset_obs, obs),
            tree_select(needs_reset, reset_states, next_states),
            jnp.where(needs_reset, 0.0, reward),
            jnp.where(needs_reset, False, terminated),
            jnp.where(needs_reset, False, truncated),
            info,
        )

    def step_same(keys, states, actions, params):
        # Same-step autoreset: envs that end now reset now; their last obs is returned too.
        keys, subkeys = split_all(keys)
        obs, next_states, reward, terminated, truncated, info = step_all(
            subkeys, states, actions, params
        )
        done = jnp.logical_or(terminated, truncated)
        reset_keys, reset_subkeys = split_all(keys)
        reset_obs, reset_states = reset_all(reset_subkeys, params)
        return (
            jnp.where(done, reset_keys, keys),
            tree_select(done, reset_obs, obs),
            tree_select(done, reset_states, next_states),
            reward,
            terminated,
            truncated,
            info,
            obs,
        )

    def step_disabled(keys, states, actions, params):
        keys, subkeys = split_all(keys)
        return (keys, *step_all(subkeys, states, actions, params))

    return {
        "rekey": jax.jit(rekey),
        "reset": jax.jit(reset),
        "reset_masked": jax.jit(reset_masked),
        AutoresetMode.NEXT_STEP: jax.jit(step_next),
        AutoresetMode.SAME_STEP: jax.jit(step_same),
        AutoresetMode.DISABLED: jax.jit(step_disabled),
    }


def _to_space_dtype(space: gymnasium.spaces.Space, value: Any) -> Any:
    """Fresh (writable, unshared) NumPy data of the Gymnasium space's dtype."""
    if isinstance(space, gymnasium.spaces.Dict):
        return {k: _to_space_dtype(s, value[k]) for k, s in space.spaces.items()}
    return np.array(value, dtype=space.dtype)


def _action_to_jax(space: Space, action: Any) -> Any:
    if isinstance(space, DictSpace):
        return {k: _action_to_jax(s, action[k]) for k, s in space.spaces.items()}
    return jnp.asarray(np.asarray(action, dtype=np.dtype(space.dtype)))


def _info_to_numpy(info: Any) -> Any:
    return jax.tree.map(np.array, info)


def _batched_info(info: dict[str, Any], mask: np.ndarray) -> dict[str, Any]:
    """SyncVectorEnv's layout: ``out[k]`` (zero where ``mask`` is false) and ``out["_k"] = mask``."""
    out: dict[str, Any] = {}
    if not mask.any():
        return out
    for key, value in info.items():
        if isinstance(value, dict):
            out[key] = _batched_info(value, mask)
        else:
            value = np.asarray(value)
            shaped_mask = mask.reshape(mask.shape + (1,) * (value.ndim - 1))
            out[key] = np.where(shaped_mask, value, np.zeros_like(value))
        out[f"_{key}"] = mask.copy()
    return out


# --------------------------------------------------------------------------- single env


def _env_and_params(env_name: str | None, env: Environment | None, params: Any, env_kwargs: dict[str, Any]) -> tuple[Environment, Any]:
    """The adapters' environment and params: ``env`` or the registry's ``env_name`` built
    with ``env_kwargs``; ``params``, else the registry's default params (None for ``env``)."""
    if env is None:
        if env_name is None:
            raise ValueError("pass env_name (a registry name) or env")
        env, default_params = _make(env_name, env_kwargs)
        params = default_params if params is None else params
    elif env_kwargs:
        raise ValueError(f"env_kwargs {sorted(env_kwargs)} are only used with env_name")
    return env, params


def _check_render_mode(render_mode: str | None) -> None:
    if render_mode is not None and render_mode not in _RENDER_MODES:
        raise ValueError(f"render_mode must be one of {_RENDER_MODES} or None, got {render_mode!r}")


class GymnasiumEnv(gymnasium.Env):
    """A registry environment (or any ``env``/``params`` pair) as a ``gymnasium.Env``."""

    metadata = {"render_modes": _RENDER_MODES, "render_fps": 4}

    def __init__(
        self,
        env_name: str | None = None,
        render_mode: str | None = None,
        *,
        env: Environment | None = None,
        params: Any = None,
        **env_kwargs: Any,
    ) -> None:
        env, params = _env_and_params(env_name, env, params, env_kwargs)
        _check_render_mode(render_mode)
        self.env = env
        self.params = env.default_params if params is None else params
        self.render_mode = render_mode
        self._jax_action_space = env.action_space(self.params)
        self.observation_space = env.observation_space(self.params).to_gymnasium()
        self.action_space = self._jax_action_space.to_gymnasium()
        self._reset_fn, self._step_fn = _single_functions(env)
        self._key: jax.Array | None = None
        self._state: Any = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = jax.random.key(_jax_seed(self.np_random))
        self._key, obs, self._state = self._reset_fn(self._key, self.params)
        return _to_space_dtype(self.observation_space, jax.device_get(obs)), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        self._key, obs, self._state, reward, terminated, truncated, info = self._step_fn(
            self._key, self._state, _action_to_jax(self._jax_action_space, action), self.params
        )
        obs, reward, terminated, truncated, info = jax.device_get(
            (obs, reward, terminated, truncated, info)
        )
        return (
            _to_space_dtype(self.observation_space, obs),
            float(reward),
            bool(terminated),
            bool(truncated),
            _info_to_numpy(info),
        )

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self._state is None:
            raise gymnasium.error.ResetNeeded("call reset() before render()")
        return np.asarray(self.env.render(self._state, self.params), dtype=np.uint8)


# --------------------------------------------------------------------------- vector env


class GymnasiumVectorEnv(VectorEnv):
    """``num_envs`` copies of a registry environment, stepped as one vmapped, jitted call."""

    def __init__(
        self,
        env_name: str | None = None,
        num_envs: int = 1,
        *,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        env: Environment | None = None,
        params: Any = None,
        **env_kwargs: Any,
    ) -> None:
        env, params = _env_and_params(env_name, env, params, env_kwargs)
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        _check_render_mode(render_mode)
        self.env = env
        self.params = env.default_params if params is None else params
        self.num_envs = int(num_envs)
        self.autoreset_mode = (
            autoreset_mode if isinstance(autoreset_mode, AutoresetMode) else AutoresetMode(autoreset_mode)
        )
        self.metadata = {
            "render_modes": _RENDER_MODES,
            "render_fps": 4,
            "autoreset_mode": self.autoreset_mode,
        }
        self.render_mode = render_mode
        self._jax_action_space = env.action_space(self.params)
        self.single_observation_space = env.observation_space(self.params).to_gymnasium()
        self.single_action_space = self._jax_action_space.to_gymnasium()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._functions = _vector_functions(env)
        self._keys: jax.Array | None = None
        self._obs: Any = None
        self._states: Any = None
        self._autoreset_envs = np.zeros(self.num_envs, dtype=np.bool_)

    def _new_keys(self, seed: int | list[int | None] | None) -> jax.Array:
        """Env i: a fresh key from ``seed_i`` if given (as ``GymnasiumEnv.reset(seed=seed_i)``
        does), otherwise its current key chain (a fresh random key if it has none)."""
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"got {len(seeds)} seeds for num_envs={self.num_envs}")
        use_seed = np.array([s is not None or self._keys is None for s in seeds])
        jax_seeds = np.zeros(self.num_envs, np.uint32)
        for i, s in enumerate(seeds):
            if s is not None:
                jax_seeds[i] = _jax_seed(seeding.np_random(s)[0])
            elif use_seed[i]:
                jax_seeds[i] = _jax_seed(self.np_random)
        keys = self._keys
        if keys is None:
            keys = jax.vmap(jax.random.key)(jnp.zeros(self.num_envs, jnp.uint32))
        return self._functions["rekey"](keys, jax_seeds, use_seed)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))
        options = dict(options or {})
        reset_mask = options.pop("reset_mask", None)
        keys = self._new_keys(seed)
        if reset_mask is None or self._states is None:
            self._keys, self._obs, self._states = self._functions["reset"](keys, self.params)
            self._autoreset_envs = np.zeros(self.num_envs, dtype=np.bool_)
        else:
            reset_mask = np.asarray(reset_mask)
            if reset_mask.shape != (self.num_envs,) or reset_mask.dtype != np.bool_:
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},)")
            self._keys, self._obs, self._states = self._functions["reset_masked"](
                keys, self._obs, self._states, jnp.asarray(reset_mask), self.params
            )
            self._autoreset_envs = self._autoreset_envs & ~reset_mask
        return _to_space_dtype(self.observation_space, jax.device_get(self._obs)), {}

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._states is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        actions = _action_to_jax(self._jax_action_space, actions)
        mode = self.autoreset_mode
        step_fn = self._functions[mode]
        final_obs = None
        if mode == AutoresetMode.NEXT_STEP:
            needs_reset = self._autoreset_envs
            out = step_fn(self._keys, self._states, actions, jnp.asarray(needs_reset), self.params)
            self._keys, self._obs, self._states, reward, terminated, truncated, info = out
            info_mask = ~needs_reset
        elif mode == AutoresetMode.SAME_STEP:
            out = step_fn(self._keys, self._states, actions, self.params)
            self._keys, self._obs, self._states, reward, terminated, truncated, info, final_obs = out
        else:
            if self._autoreset_envs.any():
                raise gymnasium.error.ResetNeeded(
                    "autoreset_mode=DISABLED: reset the finished envs with reset(options={'reset_mask': ...})"
                )
            out = step_fn(self._keys, self._states, actions, self.params)
            self._keys, self._obs, self._states, reward, terminated, truncated, info = out
        obs, reward, terminated, truncated, info, final_obs = jax.device_get(
            (self._obs, reward, terminated, truncated, info, final_obs)
        )
        terminated = np.array(terminated, dtype=np.bool_)
        truncated = np.array(truncated, dtype=np.bool_)
        done = terminated | truncated
        infos: dict[str, Any] = {}
        if mode == AutoresetMode.SAME_STEP:
            info_mask = ~done
            if done.any():
                final = np.full(self.num_envs, None, dtype=object)
                for i in np.flatnonzero(done):
                    final[i] = _to_space_dtype(
                        self.single_observation_space, jax.tree.map(lambda x: x[i], final_obs)
                    )
                infos["final_obs"], infos["_final_obs"] = final, done.copy()
                infos["final_info"], infos["_final_info"] = _batched_info(info, done), done.copy()
        elif mode == AutoresetMode.DISABLED:
            info_mask = np.ones(self.num_envs, dtype=np.bool_)
        infos.update(_batched_info(info, info_mask))
        self._autoreset_envs = done
        return (
            _to_space_dtype(self.observation_space, obs),
            np.array(reward, dtype=np.float64),
            terminated,
            truncated,
            infos,
        )

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if self._states is None:
            raise gymnasium.error.ResetNeeded("call reset() before render()")
        states = jax.device_get(self._states)
        return tuple(
            np.asarray(self.env.render(jax.tree.map(lambda x: x[i], states), self.params), np.uint8)
            for i in range(self.num_envs)
        )


# --------------------------------------------------------------------------- registration


def register_gymnasium_envs() -> tuple[str, ...]:
    """Register ``"jaxplan/<Name>"`` with Gymnasium for every registry name (idempotent)."""
    env_ids = []
    for name in registry.names():
        env_id = f"{NAMESPACE}/{name}"
        env_ids.append(env_id)
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=f"{__name__}:GymnasiumEnv",
            vector_entry_point=f"{__name__}:GymnasiumVectorEnv",
            kwargs={"env_name": name},
        )
    return tuple(env_ids)


register_gymnasium_envs()
