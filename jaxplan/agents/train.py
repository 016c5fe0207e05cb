"""``train(key, config) -> metrics``: the algorithm named by ``config.algorithm``."""

from __future__ import annotations

from typing import Callable

import jax

from jaxplan.agents import core
from jaxplan.agents.config import ALGORITHMS, TrainConfig, check_variant
from jaxplan.agents.a2c import A2C
from jaxplan.agents.core import Algorithm
from jaxplan.agents.dac import DAC
from jaxplan.agents.ppo import PPO
from jaxplan.agents.ppo_lstm import PPOLSTM
from jaxplan.agents.ppoc import PPOC, PPOCAuthors
from jaxplan.agents.ppoem import PPOEM
from jaxplan.agents.soap import SOAP
from jaxplan.errors import ConfigError

# (algorithm, variant) -> its class; the modules import only the core, so the table lives
# here, above them.
ALGORITHM_CLASSES: dict[tuple[str, str], type[Algorithm]] = {
    ("ppo", "default"): PPO,
    ("ppoc", "default"): PPOC,
    ("ppoc", "authors"): PPOCAuthors,
    ("soap", "default"): SOAP,
    ("ppoem", "default"): PPOEM,
    ("ppo-lstm", "default"): PPOLSTM,
    ("dac", "default"): DAC,
    ("a2c", "default"): A2C,
}


def get_algorithm(name: str, variant: str = "default") -> Algorithm:
    """The algorithm object for ``name`` (one of ``ALGORITHMS``) in form ``variant``
    (``ALGORITHM_VARIANTS``)."""
    if name not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {name!r}; allowed: {', '.join(ALGORITHMS)}")
    check_variant(name, variant)
    return ALGORITHM_CLASSES[name, variant]()


def train(key: jax.Array, config: TrainConfig) -> dict[str, jax.Array]:
    """One whole training run (nested lax.scan); ``jax.jit(jax.vmap(...))`` over keys."""
    return core.train(key, config, get_algorithm(config.algorithm, config.variant))


def make_train(config: TrainConfig) -> Callable[[jax.Array], dict[str, jax.Array]]:
    """``train`` with ``config`` checked and its algorithm bound: ``key -> metrics``."""
    config.validate()
    algorithm = get_algorithm(config.algorithm, config.variant)
    return lambda key: core.train(key, config, algorithm)
