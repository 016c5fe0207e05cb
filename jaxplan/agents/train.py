"""``train(key, config) -> metrics``: the algorithm named by ``config.algorithm``."""

from __future__ import annotations

import importlib
from typing import Callable

import jax

from jaxplan.agents import core
from jaxplan.agents.config import ALGORITHMS, TrainConfig, check_variant
from jaxplan.agents.core import Algorithm
from jaxplan.errors import ConfigError


_ALGORITHM_CLASSES = {
    "ppo": "jaxplan.agents.ppo:PPO",
    "ppoc": "jaxplan.agents.ppoc:PPOC",
    "soap": "jaxplan.agents.soap:SOAP",
    "ppoem": "jaxplan.agents.ppoem:PPOEM",
    "ppo-lstm": "jaxplan.agents.ppo_lstm:PPOLSTM",
    "dac": "jaxplan.agents.dac:DAC",
    "ppoc/authors": "jaxplan.agents.ppoc:PPOCAuthors",
}


def get_algorithm(name: str, variant: str = "default") -> Algorithm:
    """The algorithm object for ``name`` (one of ``ALGORITHMS``) in form ``variant``
    (``ALGORITHM_VARIANTS``)."""
    if name not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {name!r}; allowed: {', '.join(ALGORITHMS)}")
    check_variant(name, variant)
    module_name, class_name = _ALGORITHM_CLASSES[name if variant == "default" else f"{name}/{variant}"].split(":")
    return getattr(importlib.import_module(module_name), class_name)()


def train(key: jax.Array, config: TrainConfig) -> dict[str, jax.Array]:
    """One whole training run (nested lax.scan); ``jax.jit(jax.vmap(...))`` over keys."""
    return core.train(key, config, get_algorithm(config.algorithm, config.variant))


def make_train(config: TrainConfig) -> Callable[[jax.Array], dict[str, jax.Array]]:
    config.validate()
    algorithm = get_algorithm(config.algorithm, config.variant)
    return lambda key: core.train(key, config, algorithm)
