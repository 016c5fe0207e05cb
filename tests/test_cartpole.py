"""CartPole-v1 parity with Gymnasium's own implementation (gymnax-style side-by-side tests)."""

from __future__ import annotations

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from envs import registry
from envs.cartpole import CartPole, CartPoleState


ENV = CartPole()
PARAMS = ENV.default_params
STEP = jax.jit(ENV.step)


def _state(values, time=0) -> CartPoleState:
    x, x_dot, theta, theta_dot = (jnp.float32(v) for v in values)
    return CartPoleState(x, x_dot, theta, theta_dot, jnp.int32(time))


def _as_array(state: CartPoleState) -> np.ndarray:
    return np.array([state.x, state.x_dot, state.theta, state.theta_dot], np.float64)


def _gym_env():
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    return env


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-0.2, 0.2), min_size=4, max_size=4),
    st.integers(0, 1),
)
def test_one_step_from_the_same_state_matches_gymnasium(values, action):
    """Same state, same action: same next state, reward and termination."""
    gym_env = _gym_env()
    start = np.array(values, np.float32).astype(np.float64)
    gym_env.unwrapped.state = start.copy()
    g_obs, g_reward, g_term, g_trunc, _ = gym_env.step(action)
    obs, state, reward, term, trunc, _ = STEP(jax.random.key(0), _state(start), jnp.int32(action), PARAMS)
    np.testing.assert_allclose(np.asarray(obs), g_obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(_as_array(state), gym_env.unwrapped.state, rtol=1e-5, atol=1e-6)
    assert float(reward) == g_reward == 1.0
    assert bool(term) == g_term and bool(trunc) == g_trunc is False


def test_episodes_with_the_same_actions_match_gymnasium():
    """Whole episodes from Gymnasium's reset state under random actions: states, rewards
    and the step the pole falls on agree (float32 here vs float64 there)."""
    rng = np.random.default_rng(0)
    for episode in range(10):
        gym_env = gym.make("CartPole-v1")
        g_obs, _ = gym_env.reset(seed=episode)
        state = _state(gym_env.unwrapped.state)
        np.testing.assert_allclose(np.asarray(ENV.get_obs(state)), g_obs, atol=1e-7)
        for t in range(500):
            action = int(rng.integers(2))
            g_obs, g_reward, g_term, g_trunc, _ = gym_env.step(action)
            obs, state, reward, term, trunc, _ = STEP(jax.random.key(0), state, jnp.int32(action), PARAMS)
            np.testing.assert_allclose(np.asarray(obs), g_obs, rtol=1e-4, atol=1e-5)
            assert float(reward) == g_reward
            assert (bool(term), bool(trunc)) == (g_term, g_trunc), f"episode {episode} step {t}"
            if g_term or g_trunc:
                break
        assert g_term or g_trunc


def test_truncates_at_500_steps_like_time_limit():
    """Step 500 of an episode truncates, as Gymnasium's TimeLimit does, and not before;
    a step that also terminates reports both flags (the learner bootstraps on neither)."""
    for elapsed in (498, 499):
        gym_env = gym.make("CartPole-v1")
        gym_env.reset(seed=0)
        gym_env.unwrapped.state = np.zeros(4)
        gym_env.get_wrapper_attr("_elapsed_steps")  # TimeLimit is in the stack
        time_limit = gym_env
        while not isinstance(time_limit, gym.wrappers.TimeLimit):
            time_limit = time_limit.env
        time_limit._elapsed_steps = elapsed
        _, _, g_term, g_trunc, _ = gym_env.step(1)
        _, state, _, term, trunc, _ = STEP(jax.random.key(0), _state(np.zeros(4), elapsed), jnp.int32(1), PARAMS)
        assert (bool(term), bool(trunc)) == (g_term, g_trunc) == (False, elapsed == 499)
        assert int(state.time) == elapsed + 1
    falling = _state([0.0, 0.0, 0.2094, 1.0], 499)
    _, _, _, term, trunc, _ = STEP(jax.random.key(0), falling, jnp.int32(1), PARAMS)
    assert bool(term) and bool(trunc)


def test_reset_distribution_and_spaces():
    keys = jax.random.split(jax.random.key(1), 2000)
    obs, state = jax.vmap(ENV.reset, in_axes=(0, None))(keys, PARAMS)
    obs = np.asarray(obs)
    assert obs.shape == (2000, 4) and obs.dtype == np.float32
    assert np.all(np.abs(obs) <= 0.05)
    # uniform on [-0.05, 0.05]: mean ~ 0, std ~ 0.1 / sqrt(12)
    np.testing.assert_allclose(obs.mean(0), 0.0, atol=0.005)
    np.testing.assert_allclose(obs.std(0), 0.1 / np.sqrt(12), rtol=0.08)
    assert np.all(np.asarray(state.time) == 0)
    gym_env = gym.make("CartPole-v1")
    g_space = ENV.observation_space(PARAMS).to_gymnasium()
    np.testing.assert_allclose(g_space.high, gym_env.observation_space.high)
    assert ENV.action_space(PARAMS).n == gym_env.action_space.n == 2


def test_registry_and_render():
    env, params = registry.make("CartPole-v1")
    assert isinstance(env, CartPole) and params.max_steps == 500
    _, state = env.reset(jax.random.key(0), params)
    image = env.render(state, params)
    assert image.shape == (400, 600, 3) and image.dtype == np.uint8
    assert (image < 255).any()
