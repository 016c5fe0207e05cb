""""It learns" for PPOEM and PPO-LSTM on the corridor of length 3 (thesis: 0.99 each), and
end-to-end runs of PPOC and DAC (finite metrics, returns in range, curves recorded)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxplan.agents import make_train, setting_config



def _train(algorithm: str, seeds: int, **overrides):
    config = setting_config(algorithm, "corridor-3", **overrides)
    keys = jax.vmap(jax.random.key)(np.arange(seeds))
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(make_train(config)))(keys))


@pytest.mark.parametrize("algorithm", ["ppoem", "ppo-lstm"])
def test_memory_agents_solve_the_corridor_of_length_3(algorithm):
    out = _train(algorithm, seeds=2)
    assert np.all(out["return"] >= 0.8), out["return"]
    assert np.all(out["greedy_return"] >= 0.9), out["greedy_return"]


@pytest.mark.parametrize("algorithm", ["ppoc", "dac"])
def test_option_critic_agents_run_end_to_end(algorithm):
    out = _train(algorithm, seeds=2, total_steps=1280)
    for name, value in out.items():
        assert np.all(np.isfinite(value)), name
    assert np.all(np.abs(out["return"]) <= 1.0) and np.all(np.abs(out["greedy_return"]) <= 1.0)
    assert np.all(out["episodes"] == 1280 // 4)
    assert out["curve_return"].shape == (2, 20)
    assert np.all(out["final_option_loss"] != 0.0)
