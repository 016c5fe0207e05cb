"""Option-discovery RL agents in pure JAX: PPO, PPOC, SOAP, PPOEM, PPO-LSTM and DAC, and
the A2C baseline.

All share one PPO core (``jaxplan.agents.core``); ``train(key, config)`` runs a whole
training as one jit/vmap-able function::

    config = setting_config("soap", "corridor-3")
    metrics = jax.jit(jax.vmap(lambda k: train(k, config)))(keys)

``algorithm_config("a2c", env=..., network="cnn")`` is A2C with SB3's defaults, here with
SB3's CnnPolicy (image observations such as Maze3D's RGB-D frames).
"""

from jaxplan.agents.config import ALGORITHMS, SETTINGS, TrainConfig, algorithm_config, setting_config
from jaxplan.agents.train import get_algorithm, make_train, train

__all__ = ["ALGORITHMS", "SETTINGS", "TrainConfig", "algorithm_config", "get_algorithm", "make_train",
           "setting_config", "train"]
