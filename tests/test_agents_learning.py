""""It learns": short CPU trainings that must clear a reward threshold (Brax's pattern).

SOAP must solve the corridor of length 3 in the thesis' 8k steps (it needs the option
memory: a memoryless policy scores 0); PPO must solve CartPole-v1.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxplan.agents import make_train, setting_config

# The smoke presets of soap-corridor (SOAP solves L = 3, PPO does not) and soap-classic (PPO on
# CartPole) check the same claims at smaller budgets in ``make test``; these are the stronger forms.
pytestmark = pytest.mark.slow


def _train(algorithm: str, setting: str, seeds: int, **overrides):
    config = setting_config(algorithm, setting, **overrides)
    keys = jax.vmap(jax.random.key)(np.arange(seeds))
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(make_train(config)))(keys))


def test_soap_solves_the_corridor_of_length_3():
    out = _train("soap", "corridor-3", seeds=2)
    assert np.all(out["return"] >= 0.8), out["return"]  # thesis: 0.99
    assert np.all(out["greedy_return"] >= 0.9), out["greedy_return"]
    assert np.all(out["episodes"] == 8000 // 4)  # every episode is L + 1 = 4 steps
    # the learning curve starts near chance and ends solved
    assert np.all(out["curve_return"][:, 0] < 0.6) and np.all(out["curve_return"][:, -1] >= 0.8)


def test_ppo_solves_cartpole():
    out = _train("ppo", "cartpole", seeds=2, total_steps=60_000)
    assert np.all(out["return"] >= 400), out["return"]  # thesis (1e5 steps): 499.65
    assert np.all(out["greedy_return"] >= 400), out["greedy_return"]
