"""benchmarks/ant_contact_probe: the cpu preset's Ant configuration with only the contact
terms taken out."""

from __future__ import annotations

import numpy as np

from benchmarks.ant_contact_probe import probe_config
from envs import registry
from jaxplan.agents.suite import training_config


def test_the_probe_is_the_cpu_configuration_on_ant_without_contact_forces_or_cost():
    config = probe_config("ppo", 4096)
    preset = training_config("ppo", "ant", {"eval_envs": 8, "total_steps": 4096})
    assert config.replace(env_kwargs=preset.env_kwargs) == preset  # nothing else changed
    env, params = registry.make(config.env, **dict(config.env_kwargs))
    full, full_params = registry.make(preset.env, **dict(preset.env_kwargs))
    assert env.observation_space(params).shape == (27,) and full.observation_space(full_params).shape == (105,)
    assert params.contact_cost_weight == 0.0 and full_params.contact_cost_weight > 0.0
    assert np.isclose(params.healthy_reward, full_params.healthy_reward)
