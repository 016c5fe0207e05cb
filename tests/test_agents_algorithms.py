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


@pytest.mark.parametrize("algorithm", ["ppoc", pytest.param("dac", marks=pytest.mark.slow)])  # DAC: it learns, below
def test_option_critic_agents_run_end_to_end(algorithm):
    out = _train(algorithm, seeds=2, total_steps=1280)
    for path, value in jax.tree_util.tree_flatten_with_path(out)[0]:  # the kept model's leaves too
        assert np.all(np.isfinite(value)), jax.tree_util.keystr(path)
    assert np.all(np.abs(out["return"]) <= 1.0) and np.all(np.abs(out["greedy_return"]) <= 1.0)
    assert np.all(out["episodes"] == 1280 // 4)
    assert out["curve_return"].shape == (2, 20)
    assert np.all(out["final_option_loss"] != 0.0)


def test_dac_solves_the_corridor_of_length_3_on_most_seeds():
    """The thesis' DAC (corridor L = 3, 8k steps): 0.90. Seeds of an option learner either
    solve the corridor or stay near 0, so the test asks 5 of 8 seeds to solve it. These 8
    seeds: 6 solve; with PPOC's gain-0.01 option heads on the policy MLP (DAC's form before)
    4 did. Over 40 seeds at the suite's width of 5: 37 against 28."""
    out = _train("dac", seeds=8)
    solved = out["return"] >= 0.8
    assert solved.sum() >= 5, out["return"]
