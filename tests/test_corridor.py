"""Corridor(L): rewards, episode length, colours, memory policy, render (thesis, sec:ppoem/experiments/corridor)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.corridor import COLOUR_RGB, COLOURS, Corridor, CorridorParams
from envs.testing import check_env
from jaxplan.errors import ConfigError

BLUE, RED, WHITE, YELLOW, GREY = (COLOURS.index(c) for c in ("blue", "red", "white", "yellow", "grey"))


def reference_episode(length: int, goal_up: bool, actions: list[int]) -> list[tuple[int, float, bool]]:
    """The corridor written out step by step in plain Python, from the thesis (sec:ppoem/experiments/corridor).

    Returns (colour shown after the step, reward, terminated) per action.
    """
    place = ("cell", 0)
    out = []
    for action in actions:
        reward, terminated = 0.0, False
        if place[0] == "end":
            reward = 1.0 if place[1] == ("up" if goal_up else "down") else -1.0
            terminated = True
        elif place[1] == length - 1:
            place = ("end", "up" if action == 0 else "down")
        else:
            place = ("cell", place[1] + 1)
        if place[0] == "end":
            colour = YELLOW if place[1] == ("up" if goal_up else "down") else GREY
        elif place[1] == 0:
            colour = BLUE if goal_up else RED
        else:
            colour = WHITE
        out.append((colour, reward, terminated))
    return out


ENV = Corridor()


@jax.jit
def rollout(key: jax.Array, actions: jax.Array, params: CorridorParams):
    """Reset, then step through ``actions`` (no auto-reset)."""
    obs0, state0 = ENV.reset(key, params)

    def one_step(state, action):
        obs, state, reward, terminated, truncated, _ = ENV.step(key, state, action, params)
        return state, (obs, reward, terminated, truncated)

    _, outputs = jax.lax.scan(one_step, state0, actions)
    return obs0, state0.goal_up, outputs


@settings(deadline=None, max_examples=40)
@given(
    length=st.integers(1, 7),
    data=st.data(),
    seed=st.integers(0, 2**31 - 1),
)
def test_matches_reference_for_any_actions(length: int, data: st.DataObject, seed: int) -> None:
    actions = data.draw(st.lists(st.integers(0, 1), min_size=length + 1, max_size=length + 1))
    params = CorridorParams(length=length, max_steps=length + 1)
    obs0, goal_up, (obs, reward, terminated, truncated) = jax.device_get(
        rollout(jax.random.key(seed), jnp.asarray(actions, jnp.int32), params)
    )
    expected = reference_episode(length, bool(goal_up), actions)
    np.testing.assert_array_equal(obs0, np.eye(5, dtype=np.float32)[BLUE if goal_up else RED])
    np.testing.assert_array_equal(obs, np.eye(5, dtype=np.float32)[[c for c, _, _ in expected]])
    np.testing.assert_array_equal(reward, [r for _, r, _ in expected])
    np.testing.assert_array_equal(terminated, [t for _, _, t in expected])
    assert not truncated.any()
    # +-1 exactly at step L+1 whatever the policy; the episode ends exactly there.
    assert abs(reward[-1]) == 1.0 and not reward[:-1].any()
    assert terminated[-1] and not terminated[:-1].any()
    assert reward[-1] == (1.0 if (actions[length - 1] == 0) == bool(goal_up) else -1.0)


@pytest.mark.parametrize("length", [1, 3, 10])
def test_memory_policy_always_wins(length: int) -> None:
    """Remember cell 0 (blue -> up, red -> down): +1 in every episode; goal sides ~1/2."""
    params = Corridor(length).default_params

    def episode(key):
        obs, state = ENV.reset(key, params)
        action = jnp.where(obs[BLUE] == 1.0, 0, 1)  # memorised from the first observation

        def one_step(state, _):
            _, state, reward, terminated, _, _ = ENV.step(key, state, action, params)
            return state, (reward, terminated)

        _, (rewards, terminated) = jax.lax.scan(one_step, state, None, length=length + 1)
        return state.goal_up, rewards.sum(), terminated

    goal_up, returns, terminated = jax.device_get(
        jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(length), 256))
    )
    np.testing.assert_array_equal(returns, np.ones(256))
    assert terminated[:, -1].all() and not terminated[:, :-1].any()
    # P(outside [96, 160] of 256 fair coin flips) < 1e-4.
    assert 96 <= goal_up.sum() <= 160


def test_fixed_policy_wins_only_on_its_side() -> None:
    """Without memory "always up" gets +1 exactly when the goal is up."""
    length = 4
    params = Corridor(length).default_params
    actions = jnp.zeros(length + 1, jnp.int32)
    keys = jax.random.split(jax.random.key(7), 64)
    _, goal_up, (_, reward, _, _) = jax.device_get(
        jax.vmap(rollout, in_axes=(0, None, None))(keys, actions, params)
    )
    np.testing.assert_array_equal(reward[:, -1], np.where(goal_up, 1.0, -1.0))


def test_truncation_before_the_end() -> None:
    params = CorridorParams(length=5, max_steps=3)
    _, _, (_, reward, terminated, truncated) = jax.device_get(
        rollout(jax.random.key(0), jnp.zeros(4, jnp.int32), params)
    )
    np.testing.assert_array_equal(truncated, [False, False, True, True])
    assert not terminated.any() and not reward.any()


def test_default_params_never_truncate() -> None:
    env = Corridor(length=6)
    assert env.default_params == CorridorParams(length=6, max_steps=7)


@pytest.mark.parametrize("length", [1, pytest.param(3, marks=pytest.mark.slow)])
def test_shared_env_check(length: int) -> None:
    env = Corridor(length)
    report = check_env(env, env.default_params, num_steps=4 * (length + 1), batch=3, check_render=True)
    # Every episode is exactly L + 1 steps, whatever the (random) actions.
    assert report.episodes_ended == 4
    assert report.batch_episodes_ended == 3 * 4


def test_spaces() -> None:
    env = Corridor(3)
    params = env.default_params
    assert env.action_space(params).n == 2
    space = env.observation_space(params)
    assert space.shape == (5,) and np.dtype(space.dtype) == np.float32
    obs, _ = env.reset(jax.random.key(0), params)
    assert obs.sum() == 1.0 and space.contains(obs)


@pytest.mark.parametrize("bad", [0, -2])
def test_rejects_bad_length(bad: int) -> None:
    with pytest.raises(ConfigError):
        Corridor(bad)


def test_render_colours_and_agent() -> None:
    length, cell = 4, 24
    env = Corridor(length)
    params = env.default_params
    # Goal up; agent at cell 0, then in the down end cell.
    start = env.reset(jax.random.key(0), params)[1].replace(goal_up=jnp.bool_(True))
    image = env.render(start, params)
    assert image.shape == (3 * cell, length * cell, 3) and image.dtype == np.uint8

    def cell_pixel(img, row, column):  # a pixel inside the cell, away from the agent disc
        return tuple(img[row * cell + 4, column * cell + 4])

    rgb = [tuple(c) for c in COLOUR_RGB]
    assert cell_pixel(image, 1, 0) == rgb[BLUE]
    assert all(cell_pixel(image, 1, c) == rgb[WHITE] for c in range(1, length))
    assert cell_pixel(image, 0, length - 1) == rgb[YELLOW]  # up end cell: the goal
    assert cell_pixel(image, 2, length - 1) == rgb[GREY]
    agent = tuple(image[cell + cell // 2, cell // 2])
    assert agent not in rgb  # the agent disc covers the centre of cell 0

    at_down_end = start.replace(position=jnp.int32(length + 1))
    image = env.render(at_down_end, params)
    assert tuple(image[2 * cell + cell // 2, (length - 1) * cell + cell // 2]) == agent
    assert tuple(image[cell + cell // 2, cell // 2]) == rgb[BLUE]

    goal_down = start.replace(goal_up=jnp.bool_(False))
    image = env.render(goal_down, params)
    assert cell_pixel(image, 1, 0) == rgb[RED]
    assert cell_pixel(image, 0, length - 1) == rgb[GREY]
    assert cell_pixel(image, 2, length - 1) == rgb[YELLOW]
