"""envs.mjx: factory, spaces and defaults against Gymnasium's v5 classes, reset noise,
the observation layout of every static flag, one MJX env under jit + vmap with auto-reset,
and the observation-normalisation wrapper (envs/normalize.py).

Step-for-step parity of the physics with C MuJoCo is in tests/test_mjx_parity.py. Here only
Reacher's physics is compiled (once), with the fast-compile XLA options.
"""

from __future__ import annotations

import inspect
import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mujoco import mjx

from envs.cartpole import CartPole
from envs.mjx import TASKS, make_task
from envs.mjx.base import FAST_COMPILE, MjxState
from envs.normalize import (
    INITIAL_COUNT,
    NormalizeObservation,
    RunningMeanStd,
    normalize,
    stats_of,
    update,
)
from envs.wrappers import AutoReset
from jaxplan.errors import UserError

warnings.filterwarnings("ignore", message=".*settotalmass.*")
TASK_NAMES = sorted(TASKS)
# Gymnasium keywords that are not MJX params (rendering) or are checked separately.
NOT_PARAMS = {"self", "kwargs", "default_camera_config", "xml_file"}


def gym_env(task: str, **kwargs):
    return gymnasium.make(f"{task}-v5", **kwargs)


# ----------------------------------------------------------------------------- factory


@pytest.mark.parametrize("task", TASK_NAMES)
def test_defaults_spaces_and_limits_match_gymnasium(task: str) -> None:
    env, params = make_task(f"{task}-v5")
    gym = gym_env(task)
    signature = inspect.signature(type(gym.unwrapped).__init__).parameters
    for name, parameter in signature.items():
        if name in NOT_PARAMS:
            continue
        ours = getattr(params, name)
        default = parameter.default
        assert np.all(np.asarray(ours) == np.asarray(default)), (task, name, ours, default)
    assert env.xml_path.endswith(signature["xml_file"].default)
    assert params.max_steps == gym.spec.max_episode_steps
    assert float(env.dt(params)) == pytest.approx(gym.unwrapped.dt)
    assert env.observation_space(params).shape == gym.observation_space.shape
    action_space = env.action_space(params)
    np.testing.assert_array_equal(action_space.low, gym.action_space.low)
    np.testing.assert_array_equal(action_space.high, gym.action_space.high)
    assert action_space.to_gymnasium() == gym.action_space


def test_make_task_keywords() -> None:
    env, params = make_task("Ant", main_body="torso", max_episode_steps=7, healthy_z_range=[0.3, 2.0])
    assert (params.main_body, params.max_steps, params.healthy_z_range) == (1, 7, (0.3, 2.0))
    assert make_task("Hopper-v5", max_steps=9)[1].max_steps == 9
    _, params = make_task("Humanoid", forward_reward_weight=2.0, frame_skip=3)
    assert (params.forward_reward_weight, params.frame_skip) == (2.0, 3)
    with pytest.raises(UserError, match="does not take"):
        make_task("Reacher", forward_reward_weight=1.0)  # not a Reacher keyword
    with pytest.raises(UserError, match="unknown MJX task"):
        make_task("Pusher")
    with pytest.raises(UserError, match="no body named"):
        make_task("Ant", main_body="tail")
    with pytest.raises(UserError, match="allowed: mjx, c"):
        make_task("Ant", backend="warp")
    assert make_task("Reacher", backend="mjx")[1].model is not None
    assert make_task("Reacher", backend="c")[1].model is None


# Static flags change the observation's layout; each is compared with Gymnasium's
# ``_get_obs`` on the same C state (no physics is compiled: only ``get_obs``).
LAYOUTS = [
    ("Ant", {"include_cfrc_ext_in_observation": False}),
    ("Ant", {"exclude_current_positions_from_observation": False}),
    ("Humanoid", {"include_cinert_in_observation": False, "include_cvel_in_observation": False}),
    ("Humanoid", {"include_qfrc_actuator_in_observation": False, "include_cfrc_ext_in_observation": False}),
    ("Humanoid", {"exclude_current_positions_from_observation": False}),
    ("HalfCheetah", {"exclude_current_positions_from_observation": False}),
    ("Hopper", {"exclude_current_positions_from_observation": False}),
    ("Swimmer", {"exclude_current_positions_from_observation": False}),
    ("Walker2d", {"exclude_current_positions_from_observation": False}),
] + [(task, {}) for task in TASK_NAMES]


@pytest.mark.parametrize("backend", ["mjx", "c"])
@pytest.mark.parametrize("task, kwargs", LAYOUTS)
def test_observation_layout_matches_gymnasium(task: str, kwargs: dict, backend: str) -> None:
    env, params = make_task(task, backend=backend, **kwargs)
    gym = gym_env(task, **kwargs)
    gym.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(4):  # a few C steps, so contact forces and velocities are non-zero
        gym.step(rng.uniform(gym.action_space.low, gym.action_space.high))
    unwrapped = gym.unwrapped
    if backend == "mjx":
        data = mjx.put_data(unwrapped.model, unwrapped.data, impl="jax")
    else:
        data = env.c_physics.from_mjdata(unwrapped.data)
    obs = np.asarray(jax.jit(env.get_obs)(data, params))
    expected = unwrapped._get_obs()
    assert obs.shape == gym.observation_space.shape == (env.observation_size(params),)
    np.testing.assert_allclose(obs, expected, rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------- reset noise

# Gymnasium v5 reset distributions: (qvel noise kind, scale).
RESET_NOISE = {
    "Ant": ("normal", 0.1),
    "HalfCheetah": ("normal", 0.1),
    "Hopper": ("uniform", 5e-3),
    "Humanoid": ("uniform", 1e-2),
    "Swimmer": ("uniform", 0.1),
    "Walker2d": ("uniform", 5e-3),
}


@pytest.mark.parametrize("task", sorted(RESET_NOISE))
def test_reset_noise_distribution(task: str) -> None:
    """qpos = qpos0 + U(-s, s); qvel = U(-s, s) or s N(0, 1), per Gymnasium's reset_model."""
    kind, default_scale = RESET_NOISE[task]
    scale = 2.0 * default_scale  # a non-default reset_noise_scale must be honoured
    env, params = make_task(task, reset_noise_scale=scale)
    n = 4000
    qpos, qvel = jax.jit(jax.vmap(env.reset_qpos_qvel, in_axes=(0, None)))(
        jax.random.split(jax.random.key(0), n), params
    )
    qpos, qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
    qpos0 = np.asarray(env.mj_model.qpos0)
    noise = qpos - qpos0
    assert np.all(np.abs(noise) <= scale * (1 + 1e-5))
    se = scale / np.sqrt(3 * n)  # standard error of a uniform mean
    assert np.all(np.abs(noise.mean(0)) < 5 * se)
    np.testing.assert_allclose(noise.std(0), scale / np.sqrt(3), rtol=0.06)
    if kind == "uniform":
        assert np.all(np.abs(qvel) <= scale * (1 + 1e-5))
        np.testing.assert_allclose(qvel.std(0), scale / np.sqrt(3), rtol=0.06)
    else:
        np.testing.assert_allclose(qvel.std(0), scale, rtol=0.06)
        assert np.abs(qvel).max() > 2.5 * scale  # normal tails, not a uniform box
    # independent coordinates and independent environments
    assert abs(np.corrcoef(noise[:, -1], noise[:, -2])[0, 1]) < 0.08
    assert len(np.unique(qpos, axis=0)) == n


def test_reacher_reset_distribution() -> None:
    """qpos U(+-0.1) around qpos0, target uniform on the disc |g| < 0.2, qvel U(+-0.005)
    with the target's velocity 0."""
    env, params = make_task("Reacher")
    n = 4000
    qpos, qvel = jax.jit(jax.vmap(env.reset_qpos_qvel, in_axes=(0, None)))(
        jax.random.split(jax.random.key(1), n), params
    )
    qpos, qvel = np.asarray(qpos, np.float64), np.asarray(qvel, np.float64)
    assert np.all(np.abs(qpos[:, :2]) <= 0.1 + 1e-6)
    goal = qpos[:, 2:]
    radius = np.linalg.norm(goal, axis=1)
    assert np.all(radius < 0.2)
    # uniform on the disc: P(r < t) = (t / 0.2)^2; mean goal 0
    for t in (0.05, 0.1, 0.15):
        assert abs(np.mean(radius < t) - (t / 0.2) ** 2) < 0.03
    assert np.all(np.abs(goal.mean(0)) < 0.01)
    assert np.all(qvel[:, 2:] == 0.0)
    assert np.all(np.abs(qvel[:, :2]) <= 0.005 + 1e-7)
    np.testing.assert_allclose(qvel[:, :2].std(0), 0.005 / np.sqrt(3), rtol=0.06)


# ----------------------------------------------------------------------------- one env, jit + vmap


# The MJX program is the longer compile: make test-all.
@pytest.mark.parametrize("backend", ["c", pytest.param("mjx", marks=pytest.mark.slow)])
def test_reacher_under_jit_and_vmap_with_auto_reset(backend: str) -> None:
    """Reset, step and auto-reset vmapped over keys in one compiled program; truncation
    after ``max_steps``; a reset's observation is Gymnasium's for the same (qpos, qvel)."""
    max_steps, batch, steps = 4, 3, 9
    env, params = make_task("Reacher", max_steps=max_steps, backend=backend)
    auto = AutoReset(env)
    space = env.action_space(params)

    def program(key):
        reset_key, run_key = jax.random.split(key)
        obs0, state0 = jax.vmap(auto.reset, in_axes=(0, None))(jax.random.split(reset_key, batch), params)

        def one_step(state, step_key):
            action_key, env_key = jax.random.split(step_key)
            actions = jax.vmap(space.sample)(jax.random.split(action_key, batch))
            step = jax.vmap(auto.step, in_axes=(0, 0, 0, None))
            out = step(jax.random.split(env_key, batch), state, actions, params)
            obs, state, reward, terminated, truncated, info = out
            return state, (obs, reward, terminated, truncated, state.time, info)

        _, outputs = jax.lax.scan(one_step, state0, jax.random.split(run_key, steps))
        return obs0, state0, outputs

    compiled = jax.jit(program).lower(jax.random.key(0)).compile(FAST_COMPILE)
    obs0, state0, (obs, reward, terminated, truncated, time, info) = compiled(jax.random.key(0))
    gym = gym_env("Reacher")
    gym.reset(seed=0)
    for i in range(batch):  # Gymnasium's observation of each reset state (set_state + mj_forward)
        qpos, qvel = np.asarray(state0.data.qpos[i], np.float64), np.asarray(state0.data.qvel[i], np.float64)
        gym.unwrapped.set_state(qpos, qvel)
        np.testing.assert_allclose(np.asarray(obs0[i]), gym.unwrapped._get_obs(), atol=1e-6)
    time0 = state0.time
    assert obs0.shape == (batch, 10) and obs.shape == (steps, batch, 10) and obs.dtype == jnp.float32
    assert reward.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(reward)))
    assert terminated.dtype == jnp.bool_ and not np.any(np.asarray(terminated))  # Reacher never terminates
    # truncated on steps 4 and 8; the auto-reset restarts the step counter at 0
    expected_truncated = np.array([(t + 1) % max_steps == 0 for t in range(steps)])
    np.testing.assert_array_equal(np.asarray(truncated), np.repeat(expected_truncated[:, None], batch, 1))
    np.testing.assert_array_equal(np.asarray(time)[:, 0], [(t + 1) % max_steps for t in range(steps)])
    assert np.all(np.asarray(time0) == 0)
    # final_observation differs from the returned (reset) observation exactly on episode ends
    changed = np.any(np.asarray(info["final_observation"]) != np.asarray(obs), axis=-1)
    np.testing.assert_array_equal(changed, np.asarray(truncated))
    assert set(info) == {"reward_dist", "reward_ctrl", "final_observation"}
    # reward = reward_dist + reward_ctrl; the environments of the batch differ
    reward_sum = np.asarray(info["reward_dist"] + info["reward_ctrl"])
    np.testing.assert_allclose(np.asarray(reward), reward_sum, atol=1e-6)
    assert len(np.unique(np.asarray(obs0)[:, 4])) == batch
    # obs lies in the space; the same key gives the same rollout
    assert all(env.observation_space(params).contains(np.asarray(o)) for o in np.asarray(obs).reshape(-1, 10))
    again = compiled(jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(again[2][0]), np.asarray(obs))


# ----------------------------------------------------------------------------- normalisation


@settings(max_examples=25, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 7), min_size=1, max_size=5),
    seed=st.integers(0, 2**16),
)
def test_running_moments_match_gymnasium_running_mean_std(sizes: list[int], seed: int) -> None:
    """The parallel update equals Gymnasium's RunningMeanStd fed the same batches, and the
    moments of all data pooled (with the 1e-4 prior count)."""
    from gymnasium.wrappers.utils import RunningMeanStd as GymRunningMeanStd

    rng = np.random.default_rng(seed)
    batches = [rng.normal(3.0, 2.0, size=(n, 3)) for n in sizes]
    ours = RunningMeanStd.create((3,))
    reference = GymRunningMeanStd(shape=(3,))
    for batch in batches:
        ours = update(ours, jnp.asarray(batch, jnp.float32))
        reference.update(batch)
    np.testing.assert_allclose(np.asarray(ours.mean), reference.mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ours.var), reference.var, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(ours.count), reference.count, rtol=1e-6)
    data = np.concatenate(batches)
    total = INITIAL_COUNT + len(data)
    pooled_mean = data.sum(0) / total
    np.testing.assert_allclose(np.asarray(ours.mean), pooled_mean, rtol=1e-4, atol=1e-4)


def _cartpole_rollout(env, batch: int, steps: int, axis_name: str | None):
    params = CartPole(max_steps=6).default_params

    def program(key):
        reset_key, run_key = jax.random.split(key)
        obs0, state = jax.vmap(env.reset, in_axes=(0, None), axis_name=axis_name)(
            jax.random.split(reset_key, batch), params
        )

        def one_step(state, step_key):
            action_key, env_key = jax.random.split(step_key)
            actions = jax.random.randint(action_key, (batch,), 0, 2)
            obs, state, _, terminated, truncated, info = jax.vmap(
                env.step, in_axes=(0, 0, 0, None), axis_name=axis_name
            )(jax.random.split(env_key, batch), state, actions, params)
            return state, (obs, terminated | truncated, info["final_observation"])

        state, outputs = jax.lax.scan(one_step, state, jax.random.split(run_key, steps))
        return obs0, state, outputs

    return jax.jit(program)(jax.random.key(0))


@pytest.mark.slow
def test_pooled_normalisation_over_the_vmapped_batch() -> None:
    """With ``axis_name`` every environment holds the statistics of all raw observations of
    the batch so far (across episode ends), and returns them normalised with those."""
    batch, steps = 5, 14
    raw0, _, (raw, done, raw_final) = _cartpole_rollout(AutoReset(CartPole(max_steps=6)), batch, steps, None)
    wrapped = NormalizeObservation(AutoReset(CartPole(max_steps=6)), axis_name="envs", clip=None)
    obs0, state, (obs, done_w, final) = _cartpole_rollout(wrapped, batch, steps, "envs")
    np.testing.assert_array_equal(np.asarray(done), np.asarray(done_w))
    assert np.any(np.asarray(done))  # episodes ended: the statistics must survive them
    seen = np.concatenate([np.asarray(raw0)[None], np.asarray(raw)]).astype(np.float64)  # (T+1, B, 4)
    for t in range(steps + 1):
        data = seen[: t + 1].reshape(-1, 4)
        total = INITIAL_COUNT + len(data)
        mean = data.sum(0) / total
        var = (INITIAL_COUNT * (1.0 + mean**2) + ((data - mean) ** 2).sum(0)) / total
        expected = (seen[t] - mean) / np.sqrt(var + 1e-8)
        got = np.asarray(obs0) if t == 0 else np.asarray(obs[t - 1])
        np.testing.assert_allclose(got, expected, rtol=2e-4, atol=2e-4)
        if t > 0:  # the finished episode's last observation, normalised with the same statistics
            expected_final = (np.asarray(raw_final[t - 1]) - mean) / np.sqrt(var + 1e-8)
            np.testing.assert_allclose(np.asarray(final[t - 1]), expected_final, rtol=2e-4, atol=2e-4)
    counts = np.asarray(state.stats.count)
    np.testing.assert_allclose(counts, INITIAL_COUNT + batch * (steps + 1), rtol=1e-6)
    for leaf in jax.tree.leaves(state.stats):  # every environment holds the same copy
        assert np.all(np.asarray(leaf) == np.asarray(leaf)[0])


def test_per_environment_normalisation_and_frozen_evaluation() -> None:
    batch, steps = 3, 8
    raw0, _, (raw, _, _) = _cartpole_rollout(AutoReset(CartPole(max_steps=6)), batch, steps, None)
    wrapped = NormalizeObservation(AutoReset(CartPole(max_steps=6)), clip=0.5)
    obs0, state, (obs, _, _) = _cartpole_rollout(wrapped, batch, steps, None)
    # without axis_name, environment i's statistics are those of its own stream only
    seen = np.concatenate([np.asarray(raw0)[None], np.asarray(raw)]).astype(np.float64)
    total = INITIAL_COUNT + steps + 1
    for i in range(batch):
        mean = seen[:, i].sum(0) / total
        np.testing.assert_allclose(np.asarray(state.stats.mean[i]), mean, rtol=1e-4, atol=1e-5)
    assert np.all(np.abs(np.asarray(obs)) <= 0.5)  # clipped
    assert wrapped.observation_space(CartPole().default_params).high[0] == 0.5

    # frozen: the statistics given are used and never change
    trained = stats_of(state, 1)
    frozen = NormalizeObservation(AutoReset(CartPole(max_steps=6)), update=False, clip=None)
    params = CartPole(max_steps=6).default_params
    eval_obs, eval_state = frozen.reset_with_stats(jax.random.key(3), params, trained)
    raw_obs, _ = CartPole(max_steps=6).reset(jax.random.key(3), params)
    np.testing.assert_allclose(np.asarray(eval_obs), np.asarray(normalize(trained, raw_obs, None)), rtol=1e-6)
    frozen_step = jax.jit(frozen.step)
    for t in range(3):
        _, eval_state, *_ = frozen_step(jax.random.key(t), eval_state, jnp.asarray(t % 2), params)
    for a, b in zip(jax.tree.leaves(eval_state.stats), jax.tree.leaves(trained)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_normalised_mjx_state_is_the_env_state() -> None:
    """The wrapper composes with an MJX env's spaces without compiling physics."""
    env, params = make_task("Hopper")
    wrapped = NormalizeObservation(AutoReset(env))
    assert wrapped.observation_space(params).shape == env.observation_space(params).shape == (11,)
    obs, state = jax.eval_shape(wrapped.reset, jax.random.key(0), params)
    assert isinstance(state.env_state, MjxState) and state.stats.mean.shape == (11,)


def test_registry_entries() -> None:
    """envs/registry.py registers every task as "<Task>-v5"; ``make`` passes Gymnasium's
    keywords through."""
    from envs import registry

    assert {f"{t}-v5" for t in TASK_NAMES} <= set(registry.names())
    env, params = registry.make("Hopper-v5", ctrl_cost_weight=0.5, max_episode_steps=20)
    assert type(env).__name__ == "Hopper" and (params.ctrl_cost_weight, params.max_steps) == (0.5, 20)
    with pytest.raises(UserError):
        registry.make("Hopper-v5", not_a_keyword=1)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_gymnasium_make_jaxplan_task_takes_gymnasiums_keywords(task: str) -> None:
    """``gymnasium.make("jaxplan/<Task>-v5", **kw)`` swaps in for ``gymnasium.make("<Task>-v5",
    **kw)``: same keywords, same spaces (observations float32 here, float64 there)."""
    import envs.gym_adapter  # noqa: F401 (registers jaxplan/*)

    keyword = "reward_dist_weight" if task == "Reacher" else "ctrl_cost_weight"
    ours = gymnasium.make(f"jaxplan/{task}-v5", **{keyword: 0.25})
    theirs = gym_env(task, **{keyword: 0.25})
    assert getattr(ours.unwrapped.params, keyword) == 0.25
    assert ours.observation_space.shape == theirs.observation_space.shape
    assert ours.action_space == theirs.action_space
    with pytest.raises(UserError, match="allowed"):
        gymnasium.make(f"jaxplan/{task}-v5", not_a_keyword=1)


def test_model_first_built_inside_a_trace_holds_no_tracers() -> None:
    """Training programs build their environment inside ``jit``; the cached device model
    must be concrete, or the next program using it sees the first one's tracers."""
    from envs.mjx.base import device_model

    device_model.cache_clear()

    def program(x):
        _, params = make_task("Reacher", backend="mjx")
        return x + params.model.opt.timestep + jnp.sum(params.model.body_mass)

    first = jax.jit(program)(1.0)
    _, params = make_task("Reacher", backend="mjx")
    assert not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(params.model))
    assert float(jax.jit(lambda x: program(x) * 2.0)(1.0)) == pytest.approx(2.0 * float(first))
