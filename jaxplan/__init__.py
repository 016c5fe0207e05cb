"""jaxplan: a JAX benchmark suite for differentiable planners and option-discovery RL."""

__version__ = "0.1.0"
