"""Differentiable planners VIN, GPPN and CALVIN on grid mazes (thesis chapter "Towards
real-world navigation with deep differentiable planners").

- ``models``: the flax modules (2D and embodied), returning a ``Plan`` of action scores.
- ``losses``: L_Q (standard or trajectory-reweighted), L_A and L_P.
- ``data``: time-step training samples, the maps replayed through ``envs.navigation``.
- ``rollout``: closed-loop greedy navigation, warm-started value maps, success and SPL.
- ``training``: ``PlannerConfig``, ``train(key, config, ...)`` and its pieces, collisions.
- ``suite``: the benchmark suites calvin-2d, calvin-ablation and calvin-collisions.
"""

from jaxplan.planners.models import CALVIN, GPPN, VIN, Plan, make_model
from jaxplan.planners.training import PlannerConfig, evaluate, train

__all__ = ["CALVIN", "GPPN", "VIN", "Plan", "make_model", "PlannerConfig", "evaluate", "train"]
