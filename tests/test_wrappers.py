"""AutoReset, EpisodeStatistics, wrap: resets, statistics, no level generation, copying."""

from __future__ import annotations

import copy
import pickle
import types
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from envs.core import EnvParams, Environment
from envs.corridor import COLOURS, Corridor
from envs.spaces import Box, Discrete
from envs.testing import check_env
from envs.wrappers import AutoReset, EpisodeStatistics, Wrapper, wrap

BLUE, RED, WHITE, YELLOW, GREY = range(5)
assert COLOURS[BLUE] == "blue" and COLOURS[GREY] == "grey"

# ----------------------------------------------------------------------------- a bank env

GENERATOR_CALLS = {"count": 0}


def generate_levels(key: jax.Array, num_levels: int) -> tuple[jax.Array, jax.Array]:
    """An (expensive, in real envs) level generator: episode lengths 1..6 and reward scales.

    The counter counts Python calls, which include every trace of it under jit.
    """
    GENERATOR_CALLS["count"] += 1
    length_key, scale_key = jax.random.split(key)
    lengths = jax.random.randint(length_key, (num_levels,), 1, 7)
    scales = jax.random.uniform(scale_key, (num_levels,), minval=0.5, maxval=2.0)
    return lengths, scales


@struct.dataclass
class BankParams(EnvParams):
    lengths: jax.Array = None  # (N,) int32 episode lengths of the pre-generated levels
    scales: jax.Array = None  # (N,) float32 reward scales


@struct.dataclass
class BankState:
    level: jax.Array
    time: jax.Array


class BankEnv(Environment):
    """Resets by drawing a level index into a bank held in params (as the maze env does).

    Reward ``scale * (action + 1)`` each step; terminates after the level's length;
    truncates at ``max_steps`` (4), so levels of length 5 and 6 are truncated.
    """

    def make_params(self, key: jax.Array, num_levels: int = 16) -> BankParams:
        lengths, scales = generate_levels(key, num_levels)
        return BankParams(max_steps=4, lengths=lengths, scales=scales)

    @property
    def default_params(self) -> BankParams:
        return self.make_params(jax.random.key(0))

    def reset(self, key, params):
        level = jax.random.randint(key, (), 0, params.lengths.shape[0])
        state = BankState(level=level, time=jnp.int32(0))
        return self._obs(state, params), state

    def step(self, key, state, action, params):
        time = state.time + 1
        reward = (params.scales[state.level] * (action + 1)).astype(jnp.float32)
        terminated = time >= params.lengths[state.level]
        truncated = (time >= params.max_steps) & ~terminated
        state = BankState(level=state.level, time=time)
        return self._obs(state, params), state, reward, terminated, truncated, {"level": state.level}

    def _obs(self, state, params):
        return jnp.stack([state.level, state.time]).astype(jnp.float32)

    def observation_space(self, params):
        return Box(low=0.0, high=float(params.lengths.shape[0]), shape=(2,), dtype=jnp.float32)

    def action_space(self, params):
        return Discrete(3)


def scan_rollout(env: Environment, params: Any, key: jax.Array, num_steps: int):
    """Random actions for ``num_steps`` under jit; returns all step outputs, stacked."""

    def run(key):
        reset_key, scan_key = jax.random.split(key)
        obs0, state0 = env.reset(reset_key, params)

        def one_step(state, step_key):
            action_key, env_key = jax.random.split(step_key)
            action = env.action_space(params).sample(action_key)
            obs, state, reward, terminated, truncated, info = env.step(env_key, state, action, params)
            return state, (action, obs, state, reward, terminated, truncated, info)

        _, outputs = jax.lax.scan(one_step, state0, jax.random.split(scan_key, num_steps))
        return obs0, state0, outputs

    return jax.device_get(jax.jit(run)(key))


# ----------------------------------------------------------------------------- AutoReset


def test_auto_reset_starts_fresh_episodes_on_the_corridor() -> None:
    length = 2
    env = AutoReset(Corridor(length))
    params = env.default_params
    obs0, state0, (_, obs, state, reward, terminated, truncated, info) = scan_rollout(
        env, params, jax.random.key(3), num_steps=30 * (length + 1)
    )
    done = terminated | truncated
    # Episodes end every L + 1 steps.
    np.testing.assert_array_equal(np.flatnonzero(done) % (length + 1), length)
    final = info["final_observation"].argmax(-1)
    shown = obs.argmax(-1)
    # At an episode end: the final obs is an end cell, the returned obs a fresh cell 0.
    assert np.isin(final[done], [YELLOW, GREY]).all()
    assert np.isin(shown[done], [BLUE, RED]).all()
    assert (state.position[done] == 0).all() and (state.time[done] == 0).all()
    # The reward sign agrees with the final colour (yellow = goal reached).
    np.testing.assert_array_equal(reward[done], np.where(final[done] == YELLOW, 1.0, -1.0))
    # Elsewhere the final observation is just the observation.
    np.testing.assert_array_equal(info["final_observation"][~done], obs[~done])
    # Every reset draws a fresh goal: both sides over 30 episodes (not one saved state).
    goals = state.goal_up[done]
    assert goals.any() and not goals.all()


@pytest.mark.slow
def test_stepping_never_generates_levels_and_lazy_agrees() -> None:
    GENERATOR_CALLS["count"] = 0
    env = BankEnv()
    params = env.make_params(jax.random.key(1))
    assert GENERATOR_CALLS["count"] == 1
    eager = scan_rollout(AutoReset(env, lazy=False), params, jax.random.key(2), num_steps=200)
    lazy = scan_rollout(AutoReset(env, lazy=True), params, jax.random.key(2), num_steps=200)
    done = eager[2][4] | eager[2][5]
    assert done.sum() > 40  # many auto-resets happened inside the jitted scans
    # Neither tracing nor running the auto-resetting steps called the generator.
    assert GENERATOR_CALLS["count"] == 1
    # The lazy (lax.cond) reset gives exactly the eager (select) results.
    for x, y in zip(jax.tree.leaves(eager), jax.tree.leaves(lazy)):
        np.testing.assert_array_equal(x, y)


def _select_path(env: Environment) -> Environment:
    """The same environment with ``observation_from_state`` switched off on the instance, so
    AutoReset builds both observations and selects (its generic path)."""
    clone = copy.copy(env)
    clone.observation_from_state = False
    return clone


@pytest.mark.parametrize(
    "name, kwargs",
    [
        pytest.param("Maze-v0", {}, marks=pytest.mark.slow),
        pytest.param("MazePartial-v0", {}, marks=pytest.mark.slow),
        pytest.param("MazeEmbodied-v0", {}, marks=pytest.mark.slow),  # its view is the partial maze's, above
        ("Corridor-v0", {"length": 3}),
        ("CartPole-v1", {}),
    ],
)
def test_auto_reset_observation_from_state_equals_the_select_path(name: str, kwargs: dict) -> None:
    """AutoReset over an env with ``get_obs`` (one observation, from the kept state) gives
    exactly the outputs of the select-between-two-observations path, final observations
    included, across many auto-resets."""
    from envs.registry import make

    env, params = make(name, **kwargs)
    assert env.observation_from_state
    assert not AutoReset(env).observation_from_state  # a wrapper does not inherit it
    fast = scan_rollout(AutoReset(env), params, jax.random.key(3), num_steps=300)
    slow = scan_rollout(AutoReset(_select_path(env)), params, jax.random.key(3), num_steps=300)
    done = fast[2][4] | fast[2][5]
    assert done.sum() >= 5  # auto-resets happened
    for x, y in zip(jax.tree.leaves(fast), jax.tree.leaves(slow), strict=True):
        np.testing.assert_array_equal(x, y)


def test_maze_auto_reset_never_generates_levels(monkeypatch) -> None:
    """The real maze env with a level bank in params: auto-resetting steps generate nothing."""
    from envs import datasets, maze, navigation

    calls: list[str] = []
    for module, name in [(maze, "wilson_maze"), (maze, "obstacle_map"), (datasets, "sample_tasks"), (datasets, "make_dataset")]:
        original = getattr(module, name)

        def counted(*args, _original=original, _name=name, **kwargs):
            calls.append(_name)
            return _original(*args, **kwargs)

        monkeypatch.setattr(module, name, counted)
    # A small hand-made bank (3 open 5x5 rooms, different starts): no generator involved.
    walls = np.ones((3, 5, 5), bool)
    walls[:, 1:4, 1:4] = False
    levels = types.SimpleNamespace(
        walls=walls, start=np.array([[1, 1], [2, 1], [3, 2]]), target=np.array([[3, 3], [1, 3], [1, 1]])
    )
    env = navigation.NavigationEnv("fully-observable")
    params = env.make_params(levels)
    outputs = scan_rollout(AutoReset(env), params, jax.random.key(0), num_steps=200)
    done = outputs[2][4] | outputs[2][5]
    assert done.sum() >= 10  # random moves end episodes often (illegal moves, loops)
    assert set(np.unique(outputs[2][2].level[done])) == {0, 1, 2}  # resets draw from the bank
    assert calls == []


class KeyEcho(Environment):
    """Every step ends the episode; the state is the key data its reset was given."""

    def reset(self, key, params):
        data = jax.random.key_data(key)
        return data, data

    def step(self, key, state, action, params):
        return state, state, jnp.float32(0.0), jnp.bool_(True), jnp.bool_(False), {}


@pytest.mark.parametrize("uses_key", [True, False])
def test_auto_reset_splits_the_key_only_for_steps_that_use_it(uses_key: bool) -> None:
    """A step that declares ``step_uses_key = False`` leaves the whole key to the reset;
    otherwise the reset gets the second half of a split, so step and reset draw apart."""
    env = KeyEcho()
    env.step_uses_key = uses_key
    key = jax.random.key(5)
    _, first = env.reset(jax.random.key(0), None)
    _, state, *_ = AutoReset(env).step(key, first, 0, None)
    expected = jax.random.split(key)[1] if uses_key else key
    np.testing.assert_array_equal(np.asarray(state), np.asarray(jax.random.key_data(expected)))
    assert not np.array_equal(np.asarray(jax.random.key_data(jax.random.split(key)[1])),
                              np.asarray(jax.random.key_data(key)))


def test_auto_reset_resets_are_fresh_levels() -> None:
    env = AutoReset(BankEnv())
    params = env.default_params
    _, _, (_, _, state, _, terminated, truncated, _) = scan_rollout(env, params, jax.random.key(9), 300)
    done = terminated | truncated
    assert (state.time[done] == 0).all()
    assert len(np.unique(state.level[done])) > 8  # of 16 levels


# ----------------------------------------------------------------------------- EpisodeStatistics


def python_episode_statistics(rewards: np.ndarray, done: np.ndarray):
    """Returns and lengths of finished episodes, and the held values after every step."""
    returns, lengths, held = [], [], []
    running_return, running_length, last = 0.0, 0, (0.0, 0)
    for reward, finished in zip(rewards.tolist(), done.tolist()):
        running_return += reward
        running_length += 1
        if finished:
            returns.append(running_return)
            lengths.append(running_length)
            last = (running_return, running_length)
            running_return, running_length = 0.0, 0
        held.append(last)
    return returns, lengths, held


def test_episode_statistics_match_a_python_loop() -> None:
    env = wrap(BankEnv())
    params = env.default_params
    _, _, (_, _, _, reward, terminated, truncated, info) = scan_rollout(env, params, jax.random.key(4), 150)
    done = terminated | truncated
    assert terminated.any() and truncated.any()
    returns, lengths, held = python_episode_statistics(reward.astype(np.float64), done)
    np.testing.assert_array_equal(info["returned_episode"], done)
    np.testing.assert_allclose(info["episode_return"][done], returns, rtol=1e-5)
    np.testing.assert_array_equal(info["episode_length"][done], lengths)
    np.testing.assert_allclose(info["episode_return"], [r for r, _ in held], rtol=1e-5)
    np.testing.assert_array_equal(info["episode_length"], [n for _, n in held])
    # Truncated levels (length 5, 6) stop at max_steps = 4; none is longer.
    assert max(lengths) == 4
    # The inner infos pass through.
    assert "level" in info and "final_observation" in info


def test_episode_statistics_on_the_corridor() -> None:
    length = 3
    env = wrap(Corridor(length))
    _, _, (_, _, _, reward, _, _, info) = scan_rollout(env, env.default_params, jax.random.key(0), 40)
    returned = info["returned_episode"]
    assert returned.sum() == 40 // (length + 1)
    assert (info["episode_length"][returned] == length + 1).all()
    assert np.isin(info["episode_return"][returned], [-1.0, 1.0]).all()
    np.testing.assert_array_equal(info["episode_return"][returned], reward[returned])


# ----------------------------------------------------------------------------- copying, proxying


def test_wrap_stacks_statistics_outside_auto_reset() -> None:
    env = wrap(Corridor(3))
    assert isinstance(env, EpisodeStatistics) and isinstance(env.env, AutoReset)
    assert isinstance(env.unwrapped, Corridor)
    assert isinstance(wrap(Corridor(3), episode_statistics=False), AutoReset)
    assert isinstance(wrap(Corridor(3), auto_reset=False).env, Corridor)
    assert wrap(Corridor(3), lazy_reset=True).env.lazy


@pytest.fixture(scope="module")
def corridor_reference():
    env = wrap(Corridor(4))
    return env, scan_rollout(env, env.default_params, jax.random.key(8), 12)


@pytest.mark.parametrize("clone", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))], ids=["deepcopy", "pickle"])
def test_wrapped_envs_copy_and_pickle(clone, corridor_reference) -> None:
    env, expected = corridor_reference
    twin = clone(env)
    assert type(twin) is type(env) and type(twin.env) is AutoReset and twin is not env
    assert twin.length == 4 and twin.unwrapped.max_steps == 5
    got = scan_rollout(twin, twin.default_params, jax.random.key(8), 12)
    for x, y in zip(jax.tree.leaves(expected), jax.tree.leaves(got)):
        np.testing.assert_array_equal(x, y)


def test_proxy_is_safe_before_init_and_for_dunders() -> None:
    env = AutoReset(Corridor(2))
    assert env.length == 2  # falls through to the corridor
    assert env.name == "Corridor"
    with pytest.raises(AttributeError):
        env.no_such_attribute
    blank = Wrapper.__new__(Wrapper)  # what unpickling sees before __setstate__
    assert not hasattr(blank, "anything")
    assert not hasattr(blank, "__setstate_custom__")
    with pytest.raises(AttributeError):
        blank.env


@pytest.mark.slow
def test_reset_reusing_reaches_the_environment_through_wrappers_that_keep_its_reset() -> None:
    """A wrapper that keeps the inner ``reset`` (so the inner state) forwards
    ``reset_reusing``, so buffer reuse survives it under ``AutoReset``; one with its own
    state (``EpisodeStatistics``) resets through its ``reset``."""
    calls = []

    class SpyCorridor(Corridor):
        def reset_reusing(self, key, state, params):
            calls.append(state)
            return self.reset(key, params)

    class DoubleReward(Wrapper):  # overrides step only: its state is the corridor's
        def step(self, key, state, action, params):
            obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
            return obs, state, 2 * reward, terminated, truncated, info

    env = SpyCorridor(length=2)
    params = env.default_params
    _, state = env.reset(jax.random.key(0), params)
    for wrapped in (Wrapper(env), DoubleReward(env), AutoReset(DoubleReward(env))):
        calls.clear()
        obs, got = wrapped.reset_reusing(jax.random.key(1), state, params)
        assert len(calls) == 1 and calls[0] is state
        expected = env.reset(jax.random.key(1), params)
        for a, b in zip(jax.tree.leaves((obs, got)), jax.tree.leaves(expected), strict=True):
            np.testing.assert_array_equal(a, b)
    calls.clear()
    stats = EpisodeStatistics(env)
    _, stats_state = stats.reset(jax.random.key(0), params)
    _, got = stats.reset_reusing(jax.random.key(1), stats_state, params)
    assert calls == [] and type(got) is type(stats_state)
    # AutoReset over the step-only wrapper resets through the corridor's reset_reusing
    auto = AutoReset(DoubleReward(env))
    calls.clear()
    jax.jit(lambda k, s: auto.step(k, s, jnp.int32(0), params))(jax.random.key(2), state)
    assert len(calls) == 1
    check_env(DoubleReward(env), params, num_steps=12, batch=2)  # its reset_reusing is checked too


def test_shared_env_check_on_wrapped_envs() -> None:
    env = wrap(BankEnv())
    report = check_env(env, env.default_params, num_steps=12, batch=2)
    assert report.episodes_ended > 0


# ----------------------------------------------------------------------------- reward scaling

def test_normalize_reward_is_vecnormalize_reward_scaling():
    """NormalizeReward against a NumPy transcription of SB3 VecNormalize's reward path over a
    vmapped batch (pooled): R = gamma R + r; moments of R updated with the batch; reward
    r / sqrt(var + 1e-8), clipped; R zeroed at episode ends. EpisodeStatistics inside it
    keeps the raw episode returns."""
    from envs.cartpole import CartPole
    from envs.normalize import INITIAL_COUNT, NormalizeReward

    batch, steps, gamma = 4, 15, 0.9
    env = NormalizeReward(EpisodeStatistics(AutoReset(CartPole(max_steps=5))), gamma, axis_name="envs")
    params = CartPole(max_steps=5).default_params

    def program(key):
        _, state = jax.vmap(env.reset, in_axes=(0, None), axis_name="envs")(jax.random.split(key, batch), params)

        def one(state, k):
            ka, ks = jax.random.split(k)
            actions = jax.random.randint(ka, (batch,), 0, 2)
            _, state, reward, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, None), axis_name="envs")(
                jax.random.split(ks, batch), state, actions, params)
            return state, (reward, term | trunc, info["returned_episode"], info["episode_return"], info["episode_length"])

        return jax.lax.scan(one, state, jax.random.split(key, steps))[1]

    scaled, done, finished, ep_return, ep_length = map(np.asarray, jax.jit(program)(jax.random.key(0)))
    assert done.any()
    # CartPole pays 1 a step: raw episode returns equal episode lengths
    np.testing.assert_array_equal(ep_return[finished], ep_length[finished].astype(np.float32))
    returns, mean, var, count = np.zeros(batch), 0.0, 1.0, INITIAL_COUNT
    for t in range(steps):
        returns = returns * gamma + 1.0
        b_mean, b_var, n = returns.mean(), returns.var(), batch
        delta, total = b_mean - mean, count + n
        mean, var = mean + delta * n / total, (var * count + b_var * n + delta**2 * count * n / total) / total
        count = total
        np.testing.assert_allclose(scaled[t], np.clip(1.0 / np.sqrt(var + 1e-8), -10, 10), rtol=1e-5)
        returns[done[t]] = 0.0


def test_check_env_catches_a_step_that_reads_the_key_it_says_it_ignores() -> None:
    class NoisyCorridor(Corridor):
        step_uses_key = False  # wrongly: the reward below reads the key

        def step(self, key, state, action, params):
            obs, state, reward, terminated, truncated, info = super().step(key, state, action, params)
            return obs, state, reward + jax.random.uniform(key), terminated, truncated, info

    env = NoisyCorridor(length=3)
    with pytest.raises(AssertionError, match="step_uses_key"):
        check_env(env, env.default_params, num_steps=5, batch=2)


@pytest.mark.slow
def test_check_env_catches_a_reset_reusing_that_keeps_what_the_episode_reads() -> None:
    class StickyCorridor(Corridor):
        def reset_reusing(self, key, state, params):  # wrongly keeps the goal side
            obs, fresh = self.reset(key, params)
            fresh = fresh.replace(goal_up=state.goal_up)
            return self.get_obs(fresh, params), fresh

    env = StickyCorridor(length=2)
    with pytest.raises(AssertionError, match="reset_reusing"):
        check_env(env, env.default_params, num_steps=24, batch=4)

    class HonestCorridor(Corridor):
        def reset_reusing(self, key, state, params):
            return self.reset(key, params)

    check_env(HonestCorridor(length=2), HonestCorridor(length=2).default_params, num_steps=24, batch=4)
