"""The MuJoCo tasks' C backend in its two forms: the FFI step (jaxplan/kernels/native/
mujoco_step.cc) and the Python callback, which make the same C calls (envs/mjx/c_physics.py).
Their parity with Gymnasium itself is tests/test_mjx_parity.py's."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.mjx.c_physics import FIELDS
from envs.mjx.tasks import make_task
from jaxplan.kernels import _native

pytestmark = pytest.mark.skipif(not _native.mujoco_enabled(), reason="the native C-MuJoCo step is not built")

BATCH = 9  # three blocks of kEnvsPerTask = 4 environments, the last one short


def _rollout(env, params, keys, actions):
    """Reset, then one step per row of ``actions`` (steps, B, nu), vmapped over B: every
    step's CData."""
    _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

    def body(state, a):
        _, state, *_ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, state, a, params)
        return state, state.data

    return state.data, jax.lax.scan(body, state, actions)[1]


@pytest.mark.parametrize("task", ["Humanoid", pytest.param("Ant", marks=pytest.mark.slow)])
def test_the_ffi_step_gives_the_callbacks_bits(task: str) -> None:
    """Humanoid has tendons, PGS and contacts; Ant has no tendons (empty fields are not
    passed). Same reset and steps, same bits of the state and of every field."""
    env, params = make_task(task, backend="c")
    nu = env.c_physics.model.nu
    keys = jax.random.split(jax.random.key(3), BATCH)
    actions = jax.random.uniform(jax.random.key(4), (6, BATCH, nu), minval=-0.4, maxval=0.4)
    native = jax.jit(lambda k, a: _rollout(env, params, k, a))(keys, actions)
    with _native.turned_off():
        callback = jax.jit(lambda k, a: _rollout(env, params, k, a))(keys, actions)
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(native), jax.tree.leaves(callback)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))
    start, steps = native
    assert not np.array_equal(np.asarray(steps.state[-1]), np.asarray(start.state))  # it moved
    assert len({np.asarray(start.state[i]).tobytes() for i in range(BATCH)}) == BATCH  # envs differ


def test_any_batch_shape_and_the_switch_to_the_callback() -> None:
    env, params = make_task("Reacher", backend="c")
    physics, nu = env.c_physics, env.c_physics.model.nu
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), 6), params)
    action = jax.random.uniform(jax.random.key(1), (6, nu), minval=-1, maxval=1)
    flat = physics.step(state.data, action, params.frame_skip)
    nested = jax.vmap(jax.vmap(lambda d, a: physics.step(d, a, params.frame_skip)))(
        jax.tree.map(lambda x: x.reshape((2, 3) + x.shape[1:]), state.data), action.reshape(2, 3, nu))
    for name in ("state",) + FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(nested, name)).reshape(getattr(flat, name).shape),
                                      np.asarray(getattr(flat, name)), err_msg=name)
    one = jax.tree.map(lambda x: x[0], state.data)

    def lowered() -> str:  # a new function each time: no trace cache
        step = lambda d, a: physics.step(d, a, params.frame_skip).state
        return jax.jit(step).lower(one, action[0]).as_text()

    assert _native.MUJOCO_STEP_TARGET in lowered()
    with _native.turned_off():
        assert _native.MUJOCO_STEP_TARGET not in lowered()
    with pytest.raises(Exception):  # a wrong-sized action is refused, not read past its end
        jax.block_until_ready(_native.mujoco_step(physics.model._address, one.state[None], jnp.zeros((1, nu + 1)),
                                                  params.frame_skip, False, (0,), ((physics.model.nq,),)))
