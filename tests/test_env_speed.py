"""benchmarks.env_speed: the two measured programs step the same environments."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.env_speed import DRAW_BLOCK, draw_random_policy, make_rollout
from envs.core import Environment, EnvParams
from envs.registry import make
from envs.spaces import Box, Discrete
from envs.wrappers import wrap


@pytest.mark.slow
@pytest.mark.parametrize("name", ["Maze-v0", "MazePartial-v0"])
def test_dropping_the_observation_keeps_the_same_steps(name: str) -> None:
    """With and without the observation checksum the rollout takes the same steps (same
    rewards and episode ends), so the two steps/s figures time the same trajectories; the
    checksum is of real maps (walls and target: positive), the dropped one is zero."""
    env, params = make(name)
    env = wrap(env)
    kept = jax.jit(make_rollout(env, params, 8, 60))(jax.random.key(2))
    dropped = jax.jit(make_rollout(env, params, 8, 60, consume_obs=False))(jax.random.key(2))
    assert int(kept["episodes"]) > 0
    np.testing.assert_array_equal(kept["episodes"], dropped["episodes"])
    np.testing.assert_array_equal(kept["reward_sum"], dropped["reward_sum"])
    assert float(kept["observation_checksum"]) > 8 * 60 and float(dropped["observation_checksum"]) == 0.0


def test_options_take_the_settings_sub_table_and_refuse_other_tables() -> None:
    from benchmarks.env_speed import options_for
    from jaxplan.errors import ConfigError
    from jaxplan.runner.api import Configuration

    options = {"steps": 2000, "repeats": 9, "maze-embodied": {"steps": 500}}
    embodied = Configuration("env-speed", "cpu", "random", "maze-embodied", "batch-64", (0,), options, None)
    corridor = Configuration("env-speed", "cpu", "random", "corridor-10", "batch-64", (0,), options, None)
    assert options_for(embodied) == {"steps": 500, "repeats": 9}
    assert options_for(corridor) == {"steps": 2000, "repeats": 9}
    bad = Configuration("env-speed", "cpu", "random", "corridor-10", "batch-64", (0,), {"mazes": {"steps": 1}}, None)
    with pytest.raises(ConfigError, match=r"option table \[mazes\] must be named after a setting"):
        options_for(bad)



class _Tally(Environment):
    """Test env: reward = the action taken (Discrete(5)); the episode ends every 7 steps."""

    @property
    def default_params(self) -> EnvParams:
        return EnvParams(max_steps=7)

    def reset(self, key, params):
        return jnp.zeros(()), jnp.zeros((), jnp.int32)

    def step(self, key, state, action, params):
        t = state + 1
        return jnp.zeros(()), t, action.astype(jnp.float32), t >= 7, jnp.zeros((), bool), {}

    def action_space(self, params):
        return Discrete(5)


@pytest.mark.parametrize("steps", [3, DRAW_BLOCK, pytest.param(2 * DRAW_BLOCK + 9, marks=pytest.mark.slow)])
def test_rollout_takes_every_step_once(steps: int) -> None:
    """With the draws made DRAW_BLOCK steps at a time (and a last partial block), every
    step of every env is taken once: one episode end per 7 steps of each env, and the
    rewards (the actions) average the uniform policy's 2."""
    env = _Tally()
    batch = 64
    out = jax.jit(make_rollout(wrap(env), env.default_params, batch, steps, consume_obs=False))(jax.random.key(0))
    assert int(out["episodes"]) == batch * (steps // 7)
    assert abs(float(out["reward_sum"]) / (batch * steps) - 2.0) < 0.25


def test_random_policy_draws_are_uniform_and_keys_distinct() -> None:
    actions, keys = draw_random_policy(Discrete(5), jax.random.key(1), 30, 40)
    assert actions.shape == (30, 40) and keys.shape == (30, 40)
    counts = np.bincount(np.asarray(actions).ravel(), minlength=5)
    assert counts.min() > 0.8 * 1200 / 5 and counts.max() < 1.2 * 1200 / 5
    data = np.asarray(jax.random.key_data(keys)).reshape(1200, -1)
    assert len({tuple(row) for row in data}) == 1200
    box_actions, _ = draw_random_policy(Box(-1.0, 1.0, (3,)), jax.random.key(2), 4, 6)
    assert box_actions.shape == (4, 6, 3)
    flat = np.asarray(box_actions).reshape(-1, 3)
    assert np.all(np.abs(flat) <= 1.0) and len(np.unique(flat[:, 0])) == 24


def test_miniworld_that_cannot_run_is_a_note_not_a_number(monkeypatch) -> None:
    """Without MiniWorld (as on CI) the comparison says why and how to install it; the
    frames/s of our maze are still measured."""
    import sys

    from benchmarks import env_speed

    monkeypatch.setitem(sys.modules, "miniworld", None)  # import miniworld raises ImportError
    env_speed.miniworld_frames_per_second.cache_clear()
    try:
        out = env_speed.miniworld_frames_per_second(3, 80, 60, 300, 10)
    finally:
        env_speed.miniworld_frames_per_second.cache_clear()
    assert isinstance(out, str) and "requirements-miniworld.txt" in out and "ModuleNotFoundError" in out


def test_table_compares_with_miniworld_where_measured() -> None:
    from benchmarks import env_speed

    class Suite:
        description = "d"

    records = [
        {"setting": "maze3d-3", "variant": f"batch-{b}", "compile_seconds": 1.0,
         "metrics": {"steps_per_second": 100.0 * b, "miniworld_frames_per_second": 200.0,
                     "ratio_to_miniworld": 100.0 * b / 200.0}}
        for b in (1, 64)
    ]
    table = env_speed.format_table(records, Suite(), "maze3d")
    assert "| maze3d-3 | 200 | 0.5 | 32.0 |" in table


def test_table_gives_the_xla_renderer_baseline_where_timed() -> None:
    from benchmarks import env_speed

    class Suite:
        description = "d"

    records = [
        {"setting": "maze3d-8", "variant": f"batch-{b}", "compile_seconds": 1.0,
         "metrics": {"steps_per_second": 100.0 * b, "steps_per_second_xla_renderer": 40.0 * b,
                     "ratio_to_xla_renderer": 2.5}}
        for b in (1, 64)
    ]
    table = env_speed.format_table(records, Suite(), "maze3d")
    assert "| maze3d-8 | 40 (2.5x) | 2.56k (2.5x) |" in table and "JAXPLAN_NATIVE=0" in table


def test_a_bad_count_fails_before_any_configuration_runs(tmp_path) -> None:
    import subprocess
    import sys

    from conftest import cli_env

    r = subprocess.run([sys.executable, "-m", "jaxplan", "bench", "env-speed", "--preset", "smoke", "--set", "repeats=0",
                        "--out", str(tmp_path)], capture_output=True, text=True, env=cli_env(), timeout=300)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "repeats must be >= 1, got 0" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_table_gives_the_c_backends_callback_baseline_where_timed() -> None:
    from benchmarks import env_speed

    class Suite:
        description = "d"

    records = [
        {"setting": "c-reacher", "variant": f"batch-{b}", "compile_seconds": 1.0,
         "metrics": {"steps_per_second": 9000.0 * b, "steps_per_second_callback": 1000.0 * b, "ratio_to_callback": 9.0,
                     "gymnasium_steps_per_second": 5000.0, "ratio_to_gymnasium": 1.8 * b}}
        for b in (1, 16)
    ]
    table = env_speed.format_table(records, Suite(), "c-mujoco")
    assert "| c-reacher | 1k (9.0x) | 16k (9.0x) |" in table and "Python callback" in table
    assert "| c-reacher | 5000 | 1.80 | 28.80 |" in table
