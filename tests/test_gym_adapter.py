"""Registry, Gymnasium adapter (env checker, gymnasium.make), vector env (parity with SyncVectorEnv)."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from flax import struct
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, SyncVectorEnv

from envs import registry
from envs.corridor import Corridor
from envs.gym_adapter import GymnasiumEnv, GymnasiumVectorEnv, register_gymnasium_envs  # registers jaxplan/ ids
from envs.wrappers import EpisodeStatistics
from jaxplan.errors import UserError

BLUE, RED, WHITE, YELLOW, GREY = range(5)

# ----------------------------------------------------------------------------- registry


def test_registry_names_and_unknown_name() -> None:
    assert {"Maze-v0", "MazePartial-v0", "MazeEmbodied-v0", "Corridor-v0", "CartPole-v1"} <= set(
        registry.names()
    )
    with pytest.raises(UserError, match="allowed: .*Corridor-v0"):
        registry.make("Coridor-v0")


def test_registry_make_corridor() -> None:
    env, params = registry.make("Corridor-v0")
    assert isinstance(env, Corridor) and params.length == 10 and params.max_steps == 11
    _, params = registry.make("Corridor-v0", length=3, max_steps=2)
    assert (params.length, params.max_steps) == (3, 2)
    with pytest.raises(UserError, match="allowed keywords: .*length"):
        registry.make("Corridor-v0", lenght=3)


@struct.dataclass
class _ToyParams:
    gain: float = 1.0
    size: int = struct.field(pytree_node=False, default=3)


class _ToyEnv:
    def __init__(self, mode: str = "a") -> None:
        self.mode = mode

    @property
    def default_params(self) -> _ToyParams:
        return _ToyParams()


def test_registry_routes_keywords_to_factory_or_params(monkeypatch) -> None:
    monkeypatch.setitem(registry._REGISTRY, "Toy-v0", registry._Entry(_ToyEnv, {"mode": "b"}))
    env, params = registry.make("Toy-v0", gain=2.5, size=7)
    assert env.mode == "b" and params == _ToyParams(gain=2.5, size=7)
    env, _ = registry.make("Toy-v0", mode="c")
    assert env.mode == "c"
    with pytest.raises(UserError, match="gain, mode, size"):
        registry.make("Toy-v0", colour="red")
    with pytest.raises(ValueError, match="already registered"):
        registry.register("Toy-v0", _ToyEnv)


def test_registry_missing_module_is_a_user_error(monkeypatch) -> None:
    monkeypatch.setitem(registry._REGISTRY, "Nowhere-v0", registry._Entry("envs.no_such_module:Env"))
    with pytest.raises(UserError, match="envs.no_such_module"):
        registry.make("Nowhere-v0")


def test_importing_the_registry_is_cheap() -> None:
    code = (
        "import sys, envs.registry as r; r.names(); "
        "heavy = [m for m in ('jax', 'envs.corridor', 'envs.navigation', 'envs.cartpole', 'gymnasium') "
        "if m in sys.modules]; print(heavy); assert not heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(_repo_root()))


def _repo_root():
    import pathlib

    return pathlib.Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- single env


def test_every_registry_name_is_registered_with_gymnasium() -> None:
    ids = register_gymnasium_envs()  # idempotent
    assert set(ids) == {f"jaxplan/{name}" for name in registry.names()}
    assert all(env_id in gymnasium.registry for env_id in ids)
    spec = gymnasium.spec("jaxplan/Corridor-v0")
    assert spec.kwargs == {"env_name": "Corridor-v0"}
    assert spec.vector_entry_point == "envs.gym_adapter:GymnasiumVectorEnv"


# Unbounded Box observations (CartPole's velocities) draw this warning for Gymnasium's own
# CartPole too; it describes the space, not the adapter.
_EXPECTED_WARNINGS = ("value is infinity", "value is -infinity")


def _checked_without_warnings(env_id: str, **kwargs) -> None:
    env = gymnasium.make(env_id, **kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gymnasium_check_env(env.unwrapped)
    messages = [
        f"{w.filename}: {w.message}"
        for w in caught
        if not any(expected in str(w.message) for expected in _EXPECTED_WARNINGS)
    ]
    assert not messages, messages
    env.close()


@pytest.mark.parametrize("kwargs", [{}, {"length": 1}])
def test_gymnasium_env_checker_corridor(kwargs) -> None:
    _checked_without_warnings("jaxplan/Corridor-v0", **kwargs)


def test_gymnasium_env_checker_maze() -> None:
    _checked_without_warnings("jaxplan/Maze-v0", default_num_levels=4)  # a small level bank


def test_gymnasium_env_checker_cartpole() -> None:
    _checked_without_warnings("jaxplan/CartPole-v1")


def test_gymnasium_make_corridor_episode() -> None:
    env = gymnasium.make("jaxplan/Corridor-v0", length=3)
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        assert info == {} and obs.dtype == np.float32 and obs.argmax() in (BLUE, RED)
        action = 0 if obs.argmax() == BLUE else 1  # remember the first cell
        rewards, steps = [], 0
        terminated = truncated = False
        while not (terminated or truncated):
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(reward)
            steps += 1
        assert steps == 4 and rewards == [0.0, 0.0, 0.0, 1.0] and terminated and not truncated
        assert obs.argmax() == YELLOW
    env.close()


def test_gymnasium_env_seeding_and_render() -> None:
    env = gymnasium.make("jaxplan/Corridor-v0", length=3, render_mode="rgb_array")
    first = [env.reset(seed=11)[0].argmax() for _ in range(2)]
    assert first[0] == first[1]
    goals = {env.reset(seed=s)[0].argmax() for s in range(20)}
    assert goals == {BLUE, RED}
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (72, 72, 3)
    env.close()


@pytest.mark.slow
def test_module_prefixed_id_needs_no_import() -> None:
    code = (
        "import gymnasium; e = gymnasium.make('envs.gym_adapter:jaxplan/Corridor-v0', length=2); "
        "o, _ = e.reset(seed=0); assert o.shape == (5,)"
    )
    subprocess.run(
        [sys.executable, "-c", code], check=True, cwd=str(_repo_root()),
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )


# ----------------------------------------------------------------------------- vector env


def _stats_corridor(length: int = 2):
    env = EpisodeStatistics(Corridor(length))  # an env whose info is not empty
    return env, env.default_params


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_matches_sync_vector_env(mode) -> None:
    """Same seeds and actions: the vmapped env returns what SyncVectorEnv over GymnasiumEnvs returns."""
    env, params = _stats_corridor()
    num_envs = 3
    ours = GymnasiumVectorEnv(env=env, params=params, num_envs=num_envs, autoreset_mode=mode)
    sync = SyncVectorEnv(
        [lambda: GymnasiumEnv(env=env, params=params) for _ in range(num_envs)], autoreset_mode=mode
    )
    assert ours.observation_space == sync.observation_space
    assert ours.action_space == sync.action_space
    assert ours.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"] == mode
    rng = np.random.default_rng(0)
    # seed=None after a seeded reset continues each env's key chain, on both sides.
    for seed in (5, None, [7, None, 8]):
        obs_a, info_a = ours.reset(seed=seed)
        obs_b, info_b = sync.reset(seed=seed)
        assert data_equivalence((obs_a, info_a), (obs_b, info_b), exact=True)
        for t in range(11):
            actions = rng.integers(0, 2, size=num_envs)
            out_a, out_b = ours.step(actions), sync.step(actions)
            for name, a, b in zip(("obs", "reward", "terminated", "truncated", "info"), out_a, out_b):
                assert data_equivalence(a, b, exact=True), (mode, t, name, a, b)
    ours.close()
    sync.close()


def test_same_step_final_observation() -> None:
    vec = GymnasiumVectorEnv("Corridor-v0", num_envs=4, length=1, autoreset_mode="SameStep")
    vec.reset(seed=0)
    vec.step(np.zeros(4, np.int64))
    obs, reward, terminated, _, info = vec.step(np.zeros(4, np.int64))
    assert terminated.all() and np.isin(reward, [-1.0, 1.0]).all()
    assert info["_final_obs"].all()
    finals = np.stack(list(info["final_obs"]))
    np.testing.assert_array_equal(finals.argmax(-1), np.where(reward > 0, YELLOW, GREY))
    assert np.isin(obs.argmax(-1), [BLUE, RED]).all()  # already reset


def test_disabled_autoreset_needs_masked_reset() -> None:
    vec = GymnasiumVectorEnv("Corridor-v0", num_envs=3, length=1, autoreset_mode=AutoresetMode.DISABLED)
    vec.reset(seed=1)
    vec.step(np.zeros(3, np.int64))
    _, _, terminated, _, _ = vec.step(np.zeros(3, np.int64))
    assert terminated.all()
    with pytest.raises(gymnasium.error.ResetNeeded):
        vec.step(np.zeros(3, np.int64))
    mask = np.array([True, False, True])
    obs, _ = vec.reset(options={"reset_mask": mask})
    assert np.isin(obs[mask].argmax(-1), [BLUE, RED]).all()
    assert np.isin(obs[~mask].argmax(-1), [YELLOW, GREY]).all()
    with pytest.raises(gymnasium.error.ResetNeeded):  # env 1 is still finished
        vec.step(np.zeros(3, np.int64))
    vec.reset(options={"reset_mask": ~mask})
    _, reward, _, _, _ = vec.step(np.zeros(3, np.int64))
    np.testing.assert_array_equal(reward, 0.0)


def test_make_vec_uses_the_vector_entry_point() -> None:
    vec = gymnasium.make_vec("jaxplan/Corridor-v0", num_envs=5, length=3, render_mode="rgb_array")
    assert isinstance(vec.unwrapped, GymnasiumVectorEnv) and vec.num_envs == 5
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, _ = vec.reset(seed=3)
    assert obs.shape == (5, 5) and obs in vec.observation_space
    rewards, ends = [], []
    for _ in range(12):  # next-step autoreset: 4 steps per episode, then 1 reset step
        obs, reward, terminated, truncated, _ = vec.step(vec.action_space.sample())
        assert obs in vec.observation_space and not truncated.any()
        rewards.append(reward)
        ends.append(terminated)
    rewards, ends = np.array(rewards), np.array(ends)
    np.testing.assert_array_equal(np.flatnonzero(ends.all(axis=1)), [3, 8])
    assert not ends[[0, 1, 2, 4, 5, 6, 7, 9, 10, 11]].any()
    assert np.isin(rewards[[3, 8]], [-1.0, 1.0]).all() and not rewards[[4, 9]].any()
    frames = vec.render()
    assert len(frames) == 5 and all(f.shape == (72, 72, 3) and f.dtype == np.uint8 for f in frames)
    vec.close()
