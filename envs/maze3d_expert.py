"""Expert trajectories in the 3D mazes and their cached datasets (thesis,
sec:calvin/experiments/miniworld: "the training trajectories now consist of first-person
videos of the shortest path to the target", 1K per maze size; expert generation: cost 1 per
move plus an added cost near obstacles).

Expert. The shortest-path oracle of ``envs.maze3d_lattice`` gives the cost-to-go D(o, i, j)
on the planning lattice (defined on every cell the agent's centre can occupy). The expert
executes it in the continuous, noisy environment as a closed-loop policy: at pose p it
presses done once within ``success_radius`` of the target; otherwise it takes the lattice
state s of p and the best of

    forward:     min over the long and short lattice moves of c(s, a) + D(s'(a))
                 (infinite if the noise-free continuous step from p would be cut short by
                 a collision, ``envs.maze3d.move``),
    turn right:  1 + D(o - 1, i, j),      turn left: 1 + D(o + 1, i, j),

ties broken uniformly at random (a step back where none is finite). Each step then runs the
environment's own transition with its Gaussian noise, and the next action is chosen from
the pose reached.

Dataset. ``make_dataset`` draws, per trajectory, a fresh Wilson maze and task
(``Maze3D.initial_state``), solves the oracle and rolls the expert out for ``max_len`` steps,
all in one jitted, vmapped program per chunk of ``batch_size``; trajectory n uses
``fold_in(key(seed), n)`` only, so a smaller dataset is a prefix of a larger one. It records
poses (before each action), actions, lengths (done included), success, and the oracle's cost
from the start state. First-person frames are a pure function of (layout, target, pose), so
they are rendered on demand by ``render_frames`` (or stored, with ``frames=True``): at 80 x
60 RGB-D a frame is 33.6 kB. ``load_or_make_dataset`` caches a dataset as .npz, keyed by
every parameter that changes it.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.datasets import cache_file, load_arrays, load_or_make_arrays, save_arrays
from envs.maze3d import BACKWARD, DONE, FORWARD, TURN_LEFT, TURN_RIGHT, Maze3D, Maze3DParams, Maze3DState, move, params_for_size
from envs.maze3d_lattice import (
    DEFAULT_NEAR_COST,
    DEFAULT_NEAR_MARGIN,
    LATTICE_FORWARD,
    LATTICE_FORWARD_SHORT,
    PlanningGrid,
    lattice_distances,
    lattice_problem,
    planning_grid,
)
from envs.maze3d_render import render_rgbd
from jaxplan.code_digest import KERNEL_MODULES, NATIVE_SOURCES, source_digest

FORMAT_VERSION = 1  # bump when the generation procedure or the file layout changes
DEFAULT_BATCH_SIZE = 32
TIE_TOLERANCE = 1e-3
EXPERT_ACTIONS = (FORWARD, TURN_RIGHT, TURN_LEFT)


def expert_action(key: jax.Array, state: Maze3DState, distances: jax.Array, problem: tuple,
                  lattice: PlanningGrid, params: Maze3DParams) -> jax.Array:
    """The expert's action at ``state`` (module docstring); ``distances`` is the oracle's D
    (8, N, N), ``problem`` its ``lattice_problem`` (legal, cost, goal)."""
    legal, cost, _ = problem
    legal_long, legal_short = legal[LATTICE_FORWARD], legal[LATTICE_FORWARD_SHORT]
    cost_long, cost_short = cost[LATTICE_FORWARD], cost[LATTICE_FORWARD_SHORT]
    at_target = jnp.linalg.norm(state.pose[:2] - state.target) <= params.success_radius
    o, i, j = lattice.state_of(state.pose)
    O, N = lattice.orientations, lattice.size
    ahead = move(state.walls, state.pose, state.target, jnp.asarray(FORWARD), jnp.zeros(3), params)
    free_ahead = jnp.linalg.norm(ahead[:2] - state.pose[:2]) >= 0.5 * params.forward_step
    q_forward = jnp.inf
    for short, ok, c in ((False, legal_long, cost_long), (True, legal_short, cost_short)):
        offsets = jnp.asarray(lattice.forward_offsets(short))[o]
        fi = jnp.clip(i + offsets[0], 0, N - 1)
        fj = jnp.clip(j + offsets[1], 0, N - 1)
        q_move = jnp.where(ok[o, i, j], c[o, i, j] + distances[o, fi, fj], jnp.inf)
        q_forward = jnp.minimum(q_forward, q_move)
    q_forward = jnp.where(free_ahead, q_forward, jnp.inf)
    q_right = 1.0 + distances[(o - 1) % O, i, j]
    q_left = 1.0 + distances[(o + 1) % O, i, j]
    q = jnp.stack([q_forward, q_right, q_left])
    best = jnp.min(q)
    choice = jax.random.categorical(key, jnp.where(q <= best + TIE_TOLERANCE, 0.0, -jnp.inf))
    action = jnp.asarray(EXPERT_ACTIONS, jnp.int32)[choice]
    # Nothing leads to the goal from here (the pose is off the oracle's states): step back.
    action = jnp.where(jnp.isfinite(best), action, BACKWARD)
    return jnp.where(at_target, DONE, action).astype(jnp.int32)


@struct.dataclass
class ExpertRollout:
    """One expert episode, padded to ``max_len``: ``poses[t]`` is the pose before
    ``actions[t]``; steps t >= ``length`` repeat the last pose with done."""

    poses: jax.Array  # (T, 3) float32
    actions: jax.Array  # (T,) int32
    length: jax.Array  # () int32, done included
    success: jax.Array  # () bool: done pressed within success_radius


def expert_rollout(key: jax.Array, state: Maze3DState, lattice: PlanningGrid, params: Maze3DParams,
                   max_len: int, near_margin: float = DEFAULT_NEAR_MARGIN,
                   near_cost: float = DEFAULT_NEAR_COST, distances: Optional[jax.Array] = None,
                   ) -> tuple[ExpertRollout, jax.Array]:
    """Run the expert from ``state`` in the environment (its noisy transition) for
    ``max_len`` steps; returns the rollout and the oracle's cost from the start state.
    ``distances``: the oracle's D for this state's layout and target, if already solved."""
    env = Maze3D(params.rooms, num_levels=0)
    D = distances
    if D is None:
        D = lattice_distances(lattice, state.walls, state.target, near_margin, near_cost)
    problem = lattice_problem(lattice, state.walls, state.target, near_margin, near_cost)
    start = lattice.state_of(state.pose)
    start_cost = D[start[0], start[1], start[2]]

    def body(carry, step_key):
        st, finished = carry
        k_act, k_env = jax.random.split(step_key)
        action = jnp.where(finished, DONE, expert_action(k_act, st, D, problem, lattice, params))
        new_st, _, terminated, truncated, info = env.transition(k_env, st, action, params)
        new_st = jax.tree.map(lambda a, b: jnp.where(finished, a, b), st, new_st)
        ended = finished | terminated | truncated
        return (new_st, ended), (st.pose, action, ~finished, info["success"] & ~finished)

    _, (poses, actions, valid, success) = jax.lax.scan(
        body, (state, jnp.zeros((), bool)), jax.random.split(key, max_len)
    )
    rollout = ExpertRollout(
        poses=poses, actions=actions.astype(jnp.int32), length=valid.sum().astype(jnp.int32),
        success=jnp.any(success),
    )
    return rollout, start_cost


@struct.dataclass
class Maze3DDataset:
    """Expert trajectories (leading axis N); frames optional (``render_frames``)."""

    walls: Any  # (N, 2R+1, 2R+1) bool
    target: Any  # (N, 2) float32
    poses: Any  # (N, T, 3) float32
    actions: Any  # (N, T) int32
    lengths: Any  # (N,) int32
    success: Any  # (N,) bool
    lattice_cost: Any  # (N,) float32: the oracle's cost from the start state
    rgb: Optional[Any] = None  # (N, T, H, W, 3) uint8
    depth: Optional[Any] = None  # (N, T, H, W) float32


@partial(jax.jit, static_argnames=("lattice", "max_len", "frames", "near_margin", "near_cost"))
def _generate(keys, params, lattice, max_len, frames, near_margin, near_cost):
    """A chunk of trajectories, one per key, as one vmapped program (module docstring)."""
    env = Maze3D(params.rooms, num_levels=0)

    def one(key):
        k_task, k_run = jax.random.split(key)
        state = env.initial_state(k_task, params)
        rollout, cost = expert_rollout(k_run, state, lattice, params, max_len, near_margin, near_cost)
        out = dict(walls=state.walls, target=state.target, poses=rollout.poses, actions=rollout.actions,
                   lengths=rollout.length, success=rollout.success, lattice_cost=cost)
        if frames:
            rgb, depth = jax.vmap(lambda p: render_rgbd(state.walls, p, state.target, params))(rollout.poses)
            out.update(rgb=rgb, depth=depth)
        return out

    return jax.vmap(one)(keys)


def _generation_params(size: int, overrides: dict) -> Maze3DParams:
    """Fresh mazes (no level bank) with the thesis' settings for ``size`` and ``overrides``."""
    return params_for_size(size, None, **overrides)


def make_dataset(seed: int, num_trajectories: int, size: int = 3, frames: bool = False,
                 max_len: Optional[int] = None, near_margin: float = DEFAULT_NEAR_MARGIN,
                 near_cost: float = DEFAULT_NEAR_COST, batch_size: int = DEFAULT_BATCH_SIZE,
                 **param_overrides: Any) -> Maze3DDataset:
    """``num_trajectories`` expert trajectories in fresh ``size`` x ``size`` mazes (module
    docstring); ``param_overrides`` are ``Maze3DParams`` fields (e.g. width=40, forward_noise=0).
    ``max_len`` defaults to the environment's ``max_steps``. No cache: ``load_or_make_dataset``."""
    params = _generation_params(size, param_overrides)
    lattice = planning_grid(params)
    max_len = int(params.max_steps if max_len is None else max_len)
    base = jax.random.key(seed)
    keys = jax.vmap(lambda n: jax.random.fold_in(base, n))(jnp.arange(num_trajectories))
    parts = []
    for start in range(0, num_trajectories, batch_size):
        take = keys[start : start + batch_size]
        count = take.shape[0]
        if count < batch_size:  # pad the last chunk: one compiled program for every chunk
            take = jnp.concatenate([take, jnp.broadcast_to(take[-1:], (batch_size - count,))])
        out = _generate(take, params, lattice, max_len, bool(frames), float(near_margin), float(near_cost))
        parts.append(jax.tree.map(lambda x: np.asarray(x)[:count], out))
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return Maze3DDataset(**merged)


def render_frames(dataset: Maze3DDataset, params: Maze3DParams, index: int) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (L, H, W, 3) uint8, depth (L, H, W) float32): the first-person frames of
    trajectory ``index`` (its ``length`` valid steps), rendered in one jitted vmapped call."""
    length = int(dataset.lengths[index])
    poses = jnp.asarray(dataset.poses[index])
    walls, target = jnp.asarray(dataset.walls[index]), jnp.asarray(dataset.target[index])
    rgb, depth = _render_poses(walls, poses, target, params)
    return np.asarray(rgb)[:length], np.asarray(depth)[:length]


@jax.jit
def _render_poses(walls, poses, target, params):
    return jax.vmap(lambda p: render_rgbd(walls, p, target, params))(poses)


def dataset_statistics(dataset: Maze3DDataset) -> dict[str, float]:
    lengths = np.asarray(dataset.lengths)
    return {
        "num_trajectories": int(lengths.shape[0]),
        "success_rate": float(np.mean(dataset.success)),
        "mean_length": float(lengths.mean()),
        "min_length": int(lengths.min()),
        "max_length": int(lengths.max()),
        "mean_lattice_cost": float(np.mean(dataset.lattice_cost)),
    }


# --- On-disk cache -----------------------------------------------------------------------

_ARRAYS = ("walls", "target", "poses", "actions", "lengths", "success", "lattice_cost", "rgb", "depth")


def _cache_params(seed, num_trajectories, size, frames, max_len, near_margin, near_cost, overrides) -> dict:
    """Everything that changes the data: the generation arguments and every field of the
    environment params they imply (static and float fields alike)."""
    params = _generation_params(size, overrides)
    env_fields = {}
    for f in dataclasses.fields(params):
        if f.name == "walls":
            continue
        value = getattr(params, f.name)
        env_fields[f.name] = float(value) if isinstance(value, float) else value
    max_len = int(params.max_steps if max_len is None else max_len)
    return dict(
        seed=int(seed), num_trajectories=int(num_trajectories), size=int(size), frames=bool(frames),
        max_len=max_len, near_margin=float(near_margin), near_cost=float(near_cost), env=env_fields,
    )


# The code that generates a dataset: its digest is part of the cache key (jaxplan.code_digest).
GENERATOR_MODULES = ("envs.maze3d_expert", "envs.maze3d", "envs.maze3d_geometry", "envs.maze3d_lattice",
                     "envs.maze3d_render", "envs.maze", "envs.grid", "envs.hashing") + KERNEL_MODULES


def generator_digest() -> str:
    return source_digest(GENERATOR_MODULES, NATIVE_SOURCES)


def dataset_cache_path(cache_dir=None, **key_params) -> Path:
    """The .npz file of a parameter set (``_cache_params``), named by maze size."""
    size = key_params.get("size", "x")
    return cache_file(cache_dir, f"maze3d_{size}x{size}", _cache_key(key_params))


def _cache_key(key_params: dict) -> dict:
    return {"format_version": FORMAT_VERSION, "code": generator_digest(), "params": key_params}


def _arrays(dataset: Maze3DDataset) -> dict[str, np.ndarray]:
    """The stored fields; frames only where kept."""
    return {k: np.asarray(getattr(dataset, k)) for k in _ARRAYS if getattr(dataset, k) is not None}


def save_dataset(dataset: Maze3DDataset, path, meta: Optional[dict] = None) -> None:
    """Write atomically (``envs.datasets.save_arrays``); frames only where kept."""
    save_arrays(path, _arrays(dataset), meta)


def _from_arrays(arrays: dict[str, np.ndarray]) -> Maze3DDataset:
    return Maze3DDataset(**{k: arrays[k] for k in _ARRAYS if k in arrays})


def load_dataset(path) -> tuple[Maze3DDataset, dict]:
    arrays, meta = load_arrays(path)
    return _from_arrays(arrays), meta


def load_or_make_dataset(seed: int, num_trajectories: int, size: int = 3, frames: bool = False,
                         max_len: Optional[int] = None, near_margin: float = DEFAULT_NEAR_MARGIN,
                         near_cost: float = DEFAULT_NEAR_COST, cache_dir=None,
                         batch_size: int = DEFAULT_BATCH_SIZE, **param_overrides: Any) -> Maze3DDataset:
    """``make_dataset`` with an on-disk cache (``envs.datasets.load_or_make_arrays``; the
    folder is ``envs.datasets.default_cache_dir()`` unless given), keyed by ``_cache_params``
    (not ``batch_size``), ``FORMAT_VERSION`` and ``generator_digest()``. The thesis' training
    sets: ``load_or_make_dataset(0, 1000, size=3)`` and ``size=8``."""
    key_params = _cache_params(seed, num_trajectories, size, frames, max_len, near_margin, near_cost, param_overrides)

    def make() -> tuple[dict[str, np.ndarray], dict]:
        dataset = make_dataset(seed, num_trajectories, size, frames, max_len, near_margin, near_cost,
                               batch_size, **param_overrides)
        return _arrays(dataset), dataset_statistics(dataset)

    arrays = load_or_make_arrays(dataset_cache_path(cache_dir, **key_params), _cache_key(key_params), make)
    return _from_arrays(arrays)


__all__ = [
    "ExpertRollout", "Maze3DDataset", "dataset_cache_path", "dataset_statistics", "expert_action",
    "expert_rollout", "load_dataset", "load_or_make_dataset", "make_dataset",
    "render_frames", "save_dataset",
]
