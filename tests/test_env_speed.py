"""benchmarks.env_speed: the two measured programs step the same environments."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from benchmarks.env_speed import make_rollout
from envs.registry import make
from envs.wrappers import wrap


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
