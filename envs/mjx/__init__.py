"""Gymnasium's v5 MuJoCo locomotion tasks stepped with MJX (pure JAX, jit + vmap).

    from envs.mjx import make_task
    env, params = make_task("Hopper-v5", ctrl_cost_weight=1e-3)
    obs, state = env.reset(key, params)
    obs, state, reward, terminated, truncated, info = env.step(key, state, action, params)

Tasks: Ant, HalfCheetah, Hopper, Humanoid, Reacher, Swimmer, Walker2d (envs/mjx/tasks.py);
machinery in envs/mjx/base.py; observation normalisation (any flat Box env) in
envs/normalize.py.
"""

from envs.mjx.base import MjxEnv, MjxParams, MjxState
from envs.mjx.tasks import GYMNASIUM_IDS, TASKS, make_task

__all__ = ["GYMNASIUM_IDS", "MjxEnv", "MjxParams", "MjxState", "TASKS", "make_task"]
