"""Jit-compiled, vmappable, differentiable value-iteration kernels.

    from jaxplan.kernels import value_iteration, grid_value_iteration
"""

from jaxplan.kernels.grid import grid_backup, grid_value_iteration
from jaxplan.kernels.tabular import value_iteration

__all__ = ["value_iteration", "grid_value_iteration", "grid_backup"]
