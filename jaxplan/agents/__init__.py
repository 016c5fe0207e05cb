"""Option-discovery RL agents in pure JAX: PPO, PPOC, SOAP, PPOEM, PPO-LSTM and DAC.

All six share one PPO core (``jaxplan.agents.core``); ``train(key, config)`` runs a whole
training as one jit/vmap-able function::

    config = setting_config("soap", "corridor-3")
    metrics = jax.jit(jax.vmap(lambda k: train(k, config)))(keys)
"""

from jaxplan.agents.config import ALGORITHMS, SETTINGS, TrainConfig, setting_config
from jaxplan.agents.train import get_algorithm, make_train, train

__all__ = ["ALGORITHMS", "SETTINGS", "TrainConfig", "get_algorithm", "make_train", "setting_config", "train"]
