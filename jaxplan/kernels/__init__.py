"""Jit-compiled, vmappable, differentiable value-iteration kernels.

    from jaxplan.kernels import value_iteration, grid_value_iteration

``grid_value_iteration`` (one problem; ``jax.vmap`` of it runs the batched fast path),
``grid_value_iteration_batched`` (batch axis last: the fastest layout on CPU),
``plain_value_iteration[_batched]`` (fixed one-hot moves, e.g. ``GRID_MOVES``, with
optional legality masks), ``grid_backup`` (one backup in the plain reference form).
See ``jaxplan.kernels.grid`` for the equations and the gradient convention.
"""

from jaxplan.kernels.grid import (
    GRID_MOVES,
    grid_backup,
    grid_value_iteration,
    grid_value_iteration_batched,
    moves_to_motion,
    plain_value_iteration,
    plain_value_iteration_batched,
)
from jaxplan.kernels.tabular import value_iteration

__all__ = [
    "GRID_MOVES",
    "grid_backup",
    "grid_value_iteration",
    "grid_value_iteration_batched",
    "moves_to_motion",
    "plain_value_iteration",
    "plain_value_iteration_batched",
    "value_iteration",
]
