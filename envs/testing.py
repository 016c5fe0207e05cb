"""One shared "does not smoke" check for environments (Jumanji's ``testing`` idea).

Every environment's tests call ``check_env(env, params)``. It asserts that

* ``reset``/``step`` run under ``jax.jit``, and under ``jax.vmap`` over keys (auto-reset
  through ``envs.wrappers.AutoReset``, as training uses them);
* observations lie in ``observation_space(params)`` with its dtype, both for the JAX
  space and for its ``to_gymnasium()`` conversion; actions are sampled from
  ``action_space(params)`` and accepted;
* ``reward`` is a finite float32 scalar, ``terminated`` / ``truncated`` bool scalars
  (batch shape under vmap); the info structure does not change between steps;
* no recompilation across steps (a trace counter in each jitted function stays at 1);
* the same keys give the same trajectories (the vmapped ``lax.scan`` rollout, run twice);
* where the environment declares ``observation_from_state``, ``get_obs(state, params)``
  equals the observation that ``reset`` and ``step`` return with that state;
* where it declares ``step_uses_key = False``, ``step`` with another key gives the same
  outputs (``envs.wrappers.AutoReset`` relies on it to give the reset the whole key);
* where it overrides ``reset_reusing``, the auto-reset rollout (which resets through it)
  gives the same trajectories as ``AutoReset(env, lazy=True)``, which resets through
  ``reset``;
* optionally ``render`` gives a uint8 RGB image.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

from envs.core import Environment
from envs.spaces import Box, Dict, Discrete, Space
from envs.wrappers import AutoReset


@dataclass(frozen=True)
class CheckReport:
    """What ``check_env`` saw (for tests that want to assert more)."""

    steps: int
    episodes_ended: int  # in the single-env run
    batch_episodes_ended: int  # summed over the vmapped batch
    traces: dict[str, int]


def _assert_in_space(space: Space, gym_space: Any, value: Any, where: str) -> None:
    """Membership plus dtype (``Space.contains`` checks values and shapes only), for the
    JAX space and for its Gymnasium conversion ``gym_space``."""
    if isinstance(space, Dict):
        assert isinstance(value, dict) and set(value) == set(space.spaces), (
            f"{where}: keys {sorted(value) if isinstance(value, dict) else type(value)} "
            f"!= {sorted(space.spaces)}"
        )
        for k, s in space.spaces.items():
            _assert_in_space(s, gym_space.spaces[k], value[k], f"{where}[{k!r}]")
        return
    array = np.asarray(value)
    if isinstance(space, (Box, Discrete)):
        assert array.dtype == np.dtype(space.dtype), f"{where}: dtype {array.dtype} != {np.dtype(space.dtype)}"
    assert space.contains(array), f"{where}: {array!r} not in {space}"
    assert gym_space.contains(array), f"{where}: {array!r} not in the Gymnasium space {gym_space}"


def _assert_scalar_outputs(reward: Any, terminated: Any, truncated: Any, shape: tuple, where: str) -> None:
    reward, terminated, truncated = map(np.asarray, (reward, terminated, truncated))
    assert reward.shape == shape and reward.dtype == np.float32, f"{where}: reward {reward.dtype}{reward.shape}"
    assert terminated.shape == shape and terminated.dtype == np.bool_, (
        f"{where}: terminated {terminated.dtype}{terminated.shape}"
    )
    assert truncated.shape == shape and truncated.dtype == np.bool_, (
        f"{where}: truncated {truncated.dtype}{truncated.shape}"
    )
    assert np.all(np.isfinite(reward)), f"{where}: non-finite reward {reward}"


def _counted_jit(fn: Any, counts: dict[str, int], name: str) -> Any:
    counts[name] = 0

    def traced(*args: Any) -> Any:
        counts[name] += 1  # runs once per trace, never on a cached call
        return fn(*args)

    return jax.jit(traced)


def _unbatch(tree: Any, i: int) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


def check_env(
    env: Environment,
    params: Any,
    num_steps: int = 20,
    batch: int = 4,
    seed: int = 0,
    check_render: bool = False,
) -> CheckReport:
    """Run ``env`` for ``num_steps`` steps single and batched; assert the API contract."""
    counts: dict[str, int] = {}
    obs_space = env.observation_space(params)
    gym_obs_space = obs_space.to_gymnasium()
    action_space = env.action_space(params)
    key = jax.random.key(seed)  # the one eager op

    # ---- one environment under jit (resets done here, outside jit, when an episode ends).
    # Key splitting and action sampling happen inside the jitted functions, so the whole
    # check compiles three programs (eager ops would each compile one more).
    def reset_single(key: jax.Array) -> Any:
        key, reset_key = jax.random.split(key)
        return (key, *env.reset(reset_key, params))

    def step_single(key: jax.Array, state: Any) -> Any:
        key, action_key, step_key = jax.random.split(key, 3)
        action = action_space.sample(action_key)
        return (key, action, *env.step(step_key, state, action, params))

    reset = _counted_jit(reset_single, counts, "reset")
    step = _counted_jit(step_single, counts, "step")
    if env.observation_from_state:
        get_obs = _counted_jit(lambda state: env.get_obs(state, params), counts, "get_obs")

    if not env.step_uses_key:
        step_keyed = _counted_jit(lambda k, state, action: env.step(k, state, action, params), counts, "step_other_key")

    def assert_obs_of_state(obs: Any, state: Any, where: str) -> None:
        """``get_obs(state)`` is the observation returned (environments that declare it)."""
        if env.observation_from_state:
            for a, b in zip(jax.tree.leaves(get_obs(state)), jax.tree.leaves(obs), strict=True):
                np.testing.assert_array_equal(a, b, err_msg=f"{where}: get_obs(state) differs from the observation")

    key, obs, state = reset(key)
    _assert_in_space(obs_space, gym_obs_space, obs, "reset obs")
    assert_obs_of_state(obs, state, "reset")
    info_structure = None
    episodes_ended = 0
    for t in range(num_steps):
        before = state
        key, action, obs, state, reward, terminated, truncated, info = step(key, state)
        where = f"step {t}"
        if not env.step_uses_key:
            other = step_keyed(jax.random.fold_in(key, t), before, action)
            for a, b in zip(jax.tree.leaves(other), jax.tree.leaves((obs, state, reward, terminated, truncated, info)), strict=True):
                np.testing.assert_array_equal(a, b, err_msg=f"{where}: step_uses_key is False, but another key changed the step")
        assert action_space.contains(action), f"{where}: sampled action {action} not in {action_space}"
        _assert_in_space(obs_space, gym_obs_space, obs, f"{where} obs")
        assert_obs_of_state(obs, state, where)
        _assert_scalar_outputs(reward, terminated, truncated, (), where)
        assert isinstance(info, dict), f"{where}: info is {type(info)}, not a dict"
        structure = jax.tree.structure(info)
        assert info_structure is None or info_structure == structure, (
            f"{where}: info structure changed to {structure}"
        )
        info_structure = structure
        if bool(terminated) or bool(truncated):
            episodes_ended += 1
            key, obs, state = reset(key)
            _assert_in_space(obs_space, gym_obs_space, obs, f"{where} reset obs")
            assert_obs_of_state(obs, state, f"{where} reset")

    # ---- a batch: a lax.scan rollout with auto-reset, vmapped over keys, jitted once
    def rollout(rollout_key: jax.Array, auto: AutoReset) -> Any:
        reset_key, scan_key = jax.random.split(rollout_key)
        first_obs, first_state = auto.reset(reset_key, params)

        def one_step(state: Any, step_key: jax.Array) -> tuple[Any, Any]:
            action_key, env_key = jax.random.split(step_key)
            action = action_space.sample(action_key)
            obs, state, reward, terminated, truncated, _ = auto.step(env_key, state, action, params)
            return state, (action, obs, reward, terminated, truncated)

        last_state, outputs = jax.lax.scan(one_step, first_state, jax.random.split(scan_key, num_steps))
        return first_obs, last_state, outputs

    def batch_rollout_from_key(batch_key: jax.Array, lazy: bool = False) -> Any:
        auto = AutoReset(env, lazy=lazy)
        return jax.vmap(lambda k: rollout(k, auto))(jax.random.split(batch_key, batch))

    batch_rollout = _counted_jit(batch_rollout_from_key, counts, "batch_rollout")
    first_obs, last_state, outputs = jax.device_get(batch_rollout(key))
    actions, step_obs, rewards, terminated, truncated = outputs
    # The scan stacks steps first: (batch, num_steps, ...).
    _assert_scalar_outputs(rewards, terminated, truncated, (batch, num_steps), "batch rollout")
    for i in range(batch):
        _assert_in_space(obs_space, gym_obs_space, _unbatch(first_obs, i), f"batch reset obs[{i}]")
        for t in range(num_steps):
            assert action_space.contains(_unbatch(_unbatch(actions, i), t)), f"batch action [{i}, {t}]"
            _assert_in_space(obs_space, gym_obs_space, _unbatch(_unbatch(step_obs, i), t), f"batch obs[{i}, {t}]")
    batch_episodes_ended = int(np.sum(terminated | truncated))

    # ---- a reset that keeps buffers of the finished episode behaves as a fresh one
    if type(env).reset_reusing is not Environment.reset_reusing:
        fresh = jax.device_get(jax.jit(lambda k: batch_rollout_from_key(k, lazy=True))(key))
        for a, b in zip(jax.tree.leaves((first_obs, outputs)), jax.tree.leaves((fresh[0], fresh[2])), strict=True):
            np.testing.assert_array_equal(a, b, err_msg="reset_reusing: the auto-reset rollout differs from one through reset")

    # ---- determinism: the same keys give the same trajectories (no recompilation either)
    again = jax.device_get(batch_rollout(key))
    for a, b in zip(jax.tree.leaves((first_obs, outputs)), jax.tree.leaves((again[0], again[2]))):
        np.testing.assert_array_equal(a, b, err_msg="same key, different trajectory")
    # The jitted single steps and the scan agree on the observations' dtypes.
    for scan_leaf, single_leaf in zip(jax.tree.leaves(step_obs), jax.tree.leaves(obs)):
        assert np.asarray(scan_leaf).dtype == np.asarray(single_leaf).dtype

    for name, count in counts.items():
        assert count == 1, f"{name} was traced {count} times (recompilation across calls)"

    if check_render:
        image = np.asarray(env.render(_unbatch(last_state, 0), params))
        assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3, (
            f"render gave {image.dtype}{image.shape}, expected uint8 (H, W, 3)"
        )

    return CheckReport(
        steps=num_steps,
        episodes_ended=episodes_ended,
        batch_episodes_ended=batch_episodes_ended,
        traces=dict(counts),
    )


__all__ = ["CheckReport", "check_env"]
