"""Parity of envs.mjx with Gymnasium's v5 MuJoCo tasks (C MuJoCo, float64), both backends.

The C backend (envs/mjx/c_physics.py) is Gymnasium's engine on Gymnasium's numbers: from
the same state and actions its integration state stays bit for bit Gymnasium's, and the
observations, rewards and info entries (computed in float32 from float32 fields) agree to
float32 rounding (``test_c_backend_is_gymnasium_bit_for_bit``). So the MJX tolerances
below are also those between the two backends.

The MJX backend (float32):
For every task, ``gymnasium.make("<Task>-v5", max_episode_steps=LIMIT, **kwargs)`` and
``make_task("<Task>", max_steps=LIMIT, **kwargs)`` start from the same state (Gymnasium's
seeded reset, perturbed so the tasks with healthy ranges leave them during the run) and
receive the same uniformly random actions for STEPS steps. One compiled ``env.step`` per
task (fast-compile XLA options) serves every comparison and case:

* one-step ("synced"): before each step the MJX state is set to Gymnasium's
  (``mjx.put_data`` of the C data, rounded to float32), so each comparison measures the
  error of one step: the observation, the reward, every ``info`` entry (the same keys as
  Gymnasium's), ``terminated`` and ``truncated`` (exactly).
* free-running: MJX's own trajectory from the same start state, compared at every step.
  Rounding differences grow along a trajectory, fastest through contacts.

Errors are ``|mjx - gym| <= atol + rtol |gym|`` per entry. Measured maxima on this machine
(mujoco 3.17.0 + mujoco-mjx 3.17.0), one-step / free-running, relative to ``1 + |gym|``:

============  ===========  ============  =====================================================
task          one-step     free, 20 st.  note
============  ===========  ============  =====================================================
Reacher       2e-7         3e-7          no contacts
Swimmer       2e-6         2e-6          viscous fluid forces, no contacts
Hopper        2e-6         2e-6          (tolerance 2e-5 / 1e-4)
Walker2d      4e-5         3e-5          foot contacts (tolerance 2e-4 / 3e-4)
HalfCheetah   4e-5         up to 1.3     contacts: a free trajectory (seed 1) parts at step
                                         ~12; one-step asserted (2e-4), free reported only
Humanoid      5e-5         2e-4          MJX Newton vs C PGS (MJX has no PGS); one-step 5e-4,
                                         free 1e-4 in the air, reported only on the floor
Ant (air)     2e-6         1e-5          no contacts, falling from 6 m (2e-5 / 1e-4)
Ant (ground)  qpos 4e-3    7e-2          qvel up to 0.25, clipped contact forces up to 1,
              reward 3e-2                reward 3e-2: contact frames differ (below)
============  ===========  ============  =====================================================

Ant on the ground: MJX's plane-capsule collider picks the contact's first tangent along
the capsule axis only when the axis projected on the plane is at least 0.5 long, and
otherwise a fixed world axis; C MuJoCo always uses the projected axis. Ant's lower legs
often stand steeper than 60 degrees, and with Gymnasium's pyramidal friction cone a
rotated tangent frame is a different friction cone, so one step from the same state can
differ by ~5e-2 in qvel and by O(1) in the clipped contact forces of the observation (this
holds in float64 too; see google-deepmind/mujoco issue #2774 on that fallback). The
ground case therefore asserts only the qpos part of the one-step observation, the rewards
and the info entries, to 5e-2; the air case checks every formula tightly.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs.mjx import make_task
from envs.mjx.base import FAST_COMPILE, MjxState

warnings.filterwarnings("ignore", message=".*settotalmass.*")
STEPS = 20
LIMIT = 12  # time limit, so that truncation happens within the run
REPORT = bool(os.environ.get("MJX_PARITY_REPORT"))  # print the measured errors


@dataclass(frozen=True)
class Case:
    """One start state and keyword set; tolerances are (rtol, atol)."""

    name: str
    seed: int = 0
    kwargs: dict[str, Any] = field(default_factory=dict)
    qpos_set: dict[int, float] = field(default_factory=dict)  # start-state overrides
    qvel_set: dict[int, float] = field(default_factory=dict)
    synced: tuple[float, float] = (1e-5, 1e-5)
    free: tuple[float, float] | None = (1e-5, 1e-5)  # None: free-running not asserted
    reward: tuple[float, float] = (1e-5, 1e-5)
    obs_stop: int | None = None  # only obs[:obs_stop] is asserted
    expect_termination: bool = False


# Kwargs are non-default pytree leaves (the compiled step is reused across a task's cases).
CASES: dict[str, list[Case]] = {
    "Reacher": [
        Case("default"),
        Case("weights", seed=1, kwargs={"reward_dist_weight": 2.0, "reward_control_weight": 0.3}),
    ],
    "Swimmer": [
        Case("default", synced=(2e-5, 2e-5), free=(2e-5, 2e-5)),
        Case("weights", seed=1, kwargs={"forward_reward_weight": 2.0, "ctrl_cost_weight": 0.01},
             synced=(2e-5, 2e-5), free=(2e-5, 2e-5)),
    ],
    "Hopper": [
        # tipping over: the angle leaves (-0.2, 0.2) after a few steps
        Case("default", qvel_set={2: 6.0}, synced=(2e-5, 2e-5), free=(1e-4, 1e-4), expect_termination=True),
        Case("ranges", seed=1, synced=(2e-5, 2e-5), free=(1e-4, 1e-4), kwargs={
            "healthy_angle_range": (-0.5, 0.5), "ctrl_cost_weight": 0.1, "healthy_reward": 2.0}),
    ],
    "Walker2d": [
        Case("default", qvel_set={2: 10.0}, synced=(2e-4, 2e-4), free=(3e-4, 3e-4), expect_termination=True),
        Case("weights", seed=1, synced=(2e-4, 2e-4), free=(3e-4, 3e-4), kwargs={
            "forward_reward_weight": 3.0, "terminate_when_unhealthy": False}),
    ],
    "HalfCheetah": [
        # free-running trajectories part within the run (contacts): reported, not asserted
        Case("default", synced=(2e-4, 2e-4), free=None, reward=(1e-4, 1e-4)),
        Case("weights", seed=1, synced=(2e-4, 2e-4), free=None, reward=(1e-4, 1e-4),
             kwargs={"forward_reward_weight": 0.5, "ctrl_cost_weight": 0.3}),
    ],
    "Humanoid": [
        # jumping: z leaves (1, 2) after a few steps (no contacts)
        Case("default", qvel_set={2: 6.0}, synced=(5e-4, 5e-4), free=(1e-4, 1e-4), reward=(1e-4, 1e-4),
             expect_termination=True),
        # standing on the floor (foot contacts); free-running reported, not asserted
        Case("weights", seed=1, synced=(5e-4, 5e-4), free=None, reward=(1e-4, 1e-4), kwargs={
            "contact_cost_weight": 5e-5, "ctrl_cost_weight": 0.2, "healthy_z_range": (0.8, 2.1)}),
    ],
    "Ant": [
        # in the air: no contacts, every formula tight; unhealthy (too high) for the first steps
        Case("air", qpos_set={2: 6.0}, kwargs={"healthy_z_range": (0.2, 5.5)},
             synced=(2e-5, 2e-5), free=(1e-4, 1e-4), expect_termination=True),
        # on the ground (module docstring): loose, and only the qpos part of the observation
        Case("ground", synced=(5e-2, 5e-2), free=None, reward=(5e-2, 5e-2), obs_stop=13),
    ],
}


def _close(got: np.ndarray, expected: np.ndarray, tol: tuple[float, float]) -> float:
    """Largest excess of |got - expected| over atol + rtol |expected| (<= 0: within)."""
    rtol, atol = tol
    got, expected = np.asarray(got, np.float64), np.asarray(expected, np.float64)
    return float(np.max(np.abs(got - expected) - (atol + rtol * np.abs(expected)), initial=-np.inf))


def _relative_error(got: Any, expected: Any) -> float:
    got, expected = np.asarray(got, np.float64), np.asarray(expected, np.float64)
    return float(np.max(np.abs(got - expected) / (1.0 + np.abs(expected)), initial=0.0))


def _start(task: str, case: Case):
    gym = gymnasium.make(f"{task}-v5", max_episode_steps=LIMIT, **case.kwargs)
    gym.reset(seed=case.seed)
    unwrapped = gym.unwrapped
    qpos, qvel = unwrapped.data.qpos.copy(), unwrapped.data.qvel.copy()
    for i, v in case.qpos_set.items():
        qpos[i] = v
    for i, v in case.qvel_set.items():
        qvel[i] = v
    unwrapped.set_state(qpos, qvel)
    return gym, unwrapped


def _mjx_state(unwrapped, time: int) -> MjxState:
    return MjxState(mjx.put_data(unwrapped.model, unwrapped.data, impl="jax"), jnp.asarray(time, jnp.int32))


# ``make test`` checks one task (the cheapest to compile); ``make test-all`` every task.
QUICK_TASK = "HalfCheetah"


@pytest.mark.parametrize("task", [t if t == QUICK_TASK else pytest.param(t, marks=pytest.mark.slow) for t in sorted(CASES)])
def test_parity_with_gymnasium(task: str) -> None:
    env, _ = make_task(task, max_steps=LIMIT, backend="mjx")
    step = None
    for case in CASES[task]:
        _, params = make_task(task, max_steps=LIMIT, backend="mjx", **case.kwargs)
        gym, unwrapped = _start(task, case)
        if step is None:  # compiled once per task; the cases only change pytree leaves
            step = jax.jit(env.step).lower(
                jax.random.key(0), _mjx_state(unwrapped, 0), jnp.zeros(env.nu, jnp.float32), params
            ).compile(FAST_COMPILE)
        # the start observation from the same C state (cfrc_ext is zero after a reset)
        obs0 = np.asarray(jax.jit(env.get_obs)(_mjx_state(unwrapped, 0).data, params))
        assert _close(obs0[: case.obs_stop], unwrapped._get_obs()[: case.obs_stop], (1e-6, 1e-6)) <= 0
        rng = np.random.default_rng(case.seed)
        free_state = _mjx_state(unwrapped, 0)
        errors = {"synced": 0.0, "free": 0.0, "reward": 0.0}
        terminations = 0
        for t in range(STEPS):
            action = rng.uniform(gym.action_space.low, gym.action_space.high).astype(np.float32)
            synced_state = _mjx_state(unwrapped, t)
            gym_obs, gym_reward, gym_terminated, gym_truncated, gym_info = gym.step(action)
            out = step(jax.random.key(0), synced_state, action, params)
            obs, _, reward, terminated, truncated, info = out
            where = f"{task}/{case.name} step {t}"
            assert set(info) == set(gym_info), where
            assert bool(terminated) == gym_terminated and bool(truncated) == gym_truncated, where
            assert truncated.dtype == jnp.bool_ and reward.dtype == jnp.float32, where
            terminations += gym_terminated
            part = slice(case.obs_stop)
            assert _close(np.asarray(obs)[part], gym_obs[part], case.synced) <= 0, (where, "obs")
            assert _close(reward, gym_reward, case.reward) <= 0, (where, "reward", float(reward), gym_reward)
            for key, value in gym_info.items():
                tolerance = case.reward if key.startswith("reward_") else case.synced
                assert _close(info[key], value, tolerance) <= 0, (where, key, np.asarray(info[key]), value)
            errors["synced"] = max(errors["synced"], _relative_error(np.asarray(obs)[part], gym_obs[part]))
            errors["reward"] = max(errors["reward"], _relative_error(reward, gym_reward))
            free_obs, free_state, *_ = step(jax.random.key(0), free_state, action, params)
            errors["free"] = max(errors["free"], _relative_error(np.asarray(free_obs)[part], gym_obs[part]))
            if case.free is not None:
                assert _close(np.asarray(free_obs)[part], gym_obs[part], case.free) <= 0, (where, "free obs")
        assert (terminations > 0) == case.expect_termination, (task, case.name, terminations)
        if REPORT:
            print(f"\n{task}/{case.name}: " + ", ".join(f"{k} {v:.1e}" for k, v in errors.items()))


C_QUICK_TASK = "Humanoid"  # the MJCF's PGS solver, contacts, cfrc_ext and tendons


@pytest.mark.parametrize("task", [t if t == C_QUICK_TASK else pytest.param(t, marks=pytest.mark.slow) for t in sorted(CASES)])
def test_c_backend_is_gymnasium_bit_for_bit(task: str) -> None:
    """Free-running from Gymnasium's start state of every case: after every step the C
    backend's integration state equals Gymnasium's ``mj_getState`` exactly; observation,
    reward and info agree to float32 rounding; termination and truncation exactly."""
    import mujoco

    from envs.mjx.c_physics import STATE_SPEC

    env, _ = make_task(task, max_steps=LIMIT, backend="c")
    step = jax.jit(env.step)
    for case in CASES[task]:
        _, params = make_task(task, max_steps=LIMIT, backend="c", **case.kwargs)
        gym, unwrapped = _start(task, case)
        state = MjxState(env.c_physics.from_mjdata(unwrapped.data), jnp.zeros((), jnp.int32))
        obs0 = np.asarray(jax.jit(env.get_obs)(state.data, params))
        assert _close(obs0, unwrapped._get_obs(), (1e-6, 1e-6)) <= 0
        gym_state = np.empty(mujoco.mj_stateSize(unwrapped.model, STATE_SPEC))
        rng = np.random.default_rng(case.seed)
        terminations = 0
        for t in range(STEPS):
            action = rng.uniform(gym.action_space.low, gym.action_space.high).astype(np.float32)
            gym_obs, gym_reward, gym_terminated, gym_truncated, gym_info = gym.step(action)
            obs, state, reward, terminated, truncated, info = step(jax.random.key(0), state, action, params)
            where = f"{task}/{case.name} step {t}"
            mujoco.mj_getState(unwrapped.model, unwrapped.data, gym_state, STATE_SPEC)
            np.testing.assert_array_equal(np.asarray(state.data.state).view(np.float64), gym_state, err_msg=where)
            assert bool(terminated) == gym_terminated and bool(truncated) == gym_truncated, where
            assert set(info) == set(gym_info), where
            assert _close(obs, gym_obs, (1e-5, 1e-5)) <= 0, (where, "obs")
            assert _close(reward, gym_reward, (1e-5, 1e-5)) <= 0, (where, "reward", float(reward), gym_reward)
            for key, value in gym_info.items():
                assert _close(info[key], value, (1e-5, 1e-5)) <= 0, (where, key, np.asarray(info[key]), value)
            terminations += gym_terminated
        assert (terminations > 0) == case.expect_termination, (task, case.name, terminations)
