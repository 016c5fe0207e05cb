"""Tamar et al.'s obstacle gridworlds with shortest-path demonstrations, and the fixed-map
greedy rollouts that evaluate a policy on them (docs/reference.md#gridworld-protocols).

- ``obstacle_grid``: a square map with a wall border, one goal in the interior and a random
  number of obstacles (Tamar et al.'s generator, re-implemented from its description): the
  count is uniform in 1..``max_obstacles``; each obstacle is, with probability 1/2, a
  rectangle (sides uniform in 1..``max_side``, top-left corner uniform over the map) or a
  disc (cells within Euclidean distance r of a centre uniform over the map, r uniform in
  0..``max_radius``); an obstacle that would cover the goal is dropped. Parts of the map
  may be cut off from the goal.
- ``make_gridworld_dataset``: maps with ``trajectories`` demonstrations each: distinct
  random starts in the goal's part of the map (not the goal), each with a shortest path
  to the goal (``envs.maze.expert_from_distances``: Euclidean costs, random tie-breaking).
  The demonstrations use the 8 moves only: the episode ends on arriving at the goal (there
  is no ``done``).

Move rule (``corner_rule``, ``unit_cost``: ``envs.grid.legal_moves`` / ``move_costs``): as
in both references by default, a move is legal iff its destination is free (no corner
rule: a diagonal may pass between two walls), and a move costs its Euclidean length
(Tamar et al.) or 1 (``unit_cost``, the GPPN authors' Moore mazes).
- ``follow_policy``: where a fixed greedy policy map leads from every cell (the map does not
  change along an episode, so one plan per map gives the actions at every step); a move
  that is not legal leaves the agent in place, so it never arrives.
- ``demonstration_labels`` / ``optimal_labels``: per-cell action targets (8, H, W) for
  the loss at every pose of the demonstrations, or at every cell (the GPPN protocol).

All functions are pure JAX (sizes static), vmappable over keys and maps.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import grid, maze

# Per map size: Tamar et al.'s obstacle counts and sizes (their size parameter 0 gives
# single cells, 1 gives 1x1 rectangles or discs of radius 1).
GRID_SHAPES = {
    8: dict(max_obstacles=30, max_side=1, max_radius=0),
    16: dict(max_obstacles=40, max_side=1, max_radius=1),
}
TRAJECTORIES = 7  # demonstrations per map (Tamar et al.)
MOVES = grid.NUM_MOVES  # the action set: the 8 moves of envs.grid, no done


def step_limit(optimal_moves: jax.Array) -> jax.Array:
    """Tamar et al.'s rollout limit: twice the states of the shortest path (moves + 1),
    i.e. 2 moves* + 1 moves after the start."""
    return 2 * optimal_moves + 1


@partial(jax.jit, static_argnames=("size", "max_obstacles", "max_side", "max_radius"))
def obstacle_grid(key: jax.Array, size: int, max_obstacles: int, max_side: int, max_radius: int):
    """(walls (size, size) bool, goal (2,) int32) of one random map (module docstring)."""
    k_goal, k_count, k_type, k_pos, k_side, k_rad = jax.random.split(key, 6)
    goal = jax.random.randint(k_goal, (2,), 1, size - 1).astype(jnp.int32)
    n = max_obstacles
    count = jax.random.randint(k_count, (), 1, n + 1)
    is_rect = jax.random.bernoulli(k_type, 0.5, (n,))
    pos = jax.random.randint(k_pos, (n, 2), 0, size)
    side = jax.random.randint(k_side, (n, 2), 1, max_side + 1)
    radius = jax.random.randint(k_rad, (n,), 0, max_radius + 1)
    rows = jnp.arange(size)[None, :, None]
    cols = jnp.arange(size)[None, None, :]
    top, left = pos[:, 0, None, None], pos[:, 1, None, None]
    rect = (rows >= top) & (rows < top + side[:, 0, None, None]) & (cols >= left) & (cols < left + side[:, 1, None, None])
    disc = (rows - top) ** 2 + (cols - left) ** 2 <= (radius**2)[:, None, None]
    shapes = jnp.where(is_rect[:, None, None], rect, disc)
    kept = (jnp.arange(n) < count) & ~shapes[:, goal[0], goal[1]]
    walls = jnp.any(shapes & kept[:, None, None], axis=0)
    border = (rows[0] == 0) | (rows[0] == size - 1) | (cols[0] == 0) | (cols[0] == size - 1)
    return walls | border, goal


@struct.dataclass
class GridworldData:
    """Maps with demonstrations (leading axis N maps, T demonstrations a map).

    ``poses[n, t, j]`` is the cell before ``actions[n, t, j]``; ``lengths[n, t]`` counts
    the moves of demonstration t (0: an unused slot, when the goal's part of the map has
    fewer than T other cells); steps j >= length are padding.
    """

    walls: jax.Array  # (N, H, W) bool
    target: jax.Array  # (N, 2) int32
    start: jax.Array  # (N, T, 2) int32
    poses: jax.Array  # (N, T, L, 2) int32
    actions: jax.Array  # (N, T, L) int32, indices of envs.grid.MOVES[:8]
    lengths: jax.Array  # (N, T) int32


def _one_map(key: jax.Array, size: int, shape: dict, trajectories: int, corner_rule: bool):
    """A map whose goal has at least one other reachable cell, and its demonstrations."""
    H = W = size
    max_len = H * W  # a shortest path visits each cell at most once

    k_map, k_start, k_expert = jax.random.split(key, 3)

    def draw(attempt):
        walls, goal = obstacle_grid(jax.random.fold_in(k_map, attempt), size, **shape)
        dist = grid.shortest_path_lengths(walls, goal, corner_rule)
        starts = jnp.isfinite(dist) & (dist > 0)
        return walls, goal, dist, starts

    def cond(carry):
        return ~jnp.any(carry[1][3])

    def body(carry):
        attempt, _ = carry
        return attempt + 1, draw(attempt + 1)

    _, (walls, goal, dist, starts) = jax.lax.while_loop(cond, body, (jnp.int32(0), draw(jnp.int32(0))))
    # Distinct starts: the T cells with the smallest uniform keys among the candidates.
    score = jnp.where(starts.reshape(-1), jax.random.uniform(k_start, (H * W,)), jnp.inf)
    order = jnp.argsort(score)[:trajectories]
    used = jnp.isfinite(score[order])
    start = jnp.stack([order // W, order % W], axis=-1).astype(jnp.int32)
    traj = jax.vmap(lambda k, s: maze.expert_from_distances(k, walls, dist, s, goal, max_len, corner_rule))(
        jax.random.split(k_expert, trajectories), start)
    moves = jnp.where(used, traj.length - 1, 0).astype(jnp.int32)  # the final done is not an action here
    actions = jnp.where(jnp.arange(max_len)[None] < moves[:, None], traj.actions, 0)
    return walls, goal, start, traj.poses, actions.astype(jnp.int32), moves


CHUNK = 32  # maps per compiled call: one program per map size serves any number of maps


@partial(jax.jit, static_argnames=("size", "trajectories", "corner_rule"))
def _chunk(keys: jax.Array, size: int, trajectories: int, corner_rule: bool):
    return jax.vmap(lambda k: _one_map(k, size, GRID_SHAPES[size], trajectories, corner_rule))(keys)


def in_chunks(fn, *arrays):
    """``fn`` over the leading axis of ``arrays`` in calls of ``CHUNK`` rows (the last call
    repeats the last row; its extra results are dropped): one compiled shape whatever the
    number of maps."""
    n = arrays[0].shape[0]
    parts = []
    for begin in range(0, n, CHUNK):
        take = np.minimum(np.arange(begin, begin + CHUNK), n - 1)
        parts.append(jax.tree.map(lambda x: x[: min(CHUNK, n - begin)], fn(*(a[take] for a in arrays))))
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)


def make_gridworld_dataset(seed: int, num: int, size: int, trajectories: int = TRAJECTORIES,
                           corner_rule: bool = False) -> GridworldData:
    """``num`` maps of ``size`` x ``size`` (a key of ``GRID_SHAPES``) with ``trajectories``
    demonstrations each; map n depends only on ``fold_in(key(seed), n)``, so a smaller
    dataset is a prefix of a larger one."""
    if size not in GRID_SHAPES:
        raise ValueError(f"no obstacle settings for size {size}; allowed: {', '.join(map(str, GRID_SHAPES))}")
    keys = jax.vmap(jax.random.fold_in, (None, 0))(jax.random.key(seed), jnp.arange(num))
    out = in_chunks(lambda k: _chunk(k, size, trajectories, corner_rule), keys)
    walls, goal, start, poses, actions, lengths = (np.asarray(x) for x in out)
    return GridworldData(walls=walls, target=goal, start=start, poses=poses, actions=actions, lengths=lengths)


# --- labels -----------------------------------------------------------------------------


def demonstration_labels(data: GridworldData) -> jax.Array:
    """(N, 8, H, W) float32: how often each move is demonstrated at each cell (the loss at
    every pose of the map's demonstrations is sum_cells sum_a counts * CE)."""
    N, H, W = data.walls.shape
    L = data.poses.shape[2]
    valid = jnp.arange(L)[None, None, :] < data.lengths[..., None]
    n = jnp.broadcast_to(jnp.arange(N)[:, None, None], valid.shape)
    counts = jnp.zeros((N, MOVES, H, W), jnp.float32)
    return counts.at[n, data.actions, data.poses[..., 0], data.poses[..., 1]].add(valid.astype(jnp.float32))


@partial(jax.jit, static_argnames=("corner_rule", "unit_cost"))
def optimal_labels(walls: jax.Array, target: jax.Array, corner_rule: bool = False, unit_cost: bool = False) -> jax.Array:
    """(8, H, W) float32 for one map: at every free cell that reaches the goal (the goal
    excluded), the uniform distribution over its optimal moves (``grid.optimal_moves``:
    on a shortest Euclidean path, ties within ``grid.OPTIMAL_COST_TOLERANCE``); 0 elsewhere."""
    dist = grid.shortest_path_lengths(walls, target, corner_rule, unit_cost)
    optimal = grid.optimal_moves(walls, dist, corner_rule=corner_rule, unit_cost=unit_cost)[:MOVES].astype(jnp.float32)
    return optimal / jnp.maximum(optimal.sum(axis=0, keepdims=True), 1.0)


# --- greedy rollouts on a fixed map -----------------------------------------------------


@struct.dataclass
class PolicyPaths:
    """Where the greedy policy leads from every cell of one map, (H, W) each.

    arrived: the goal is reached (from the goal itself: True, 0 moves); moves: moves taken
    until then (H * W where never); cost: their cost (``grid.move_costs``; inf where never).
    """

    arrived: jax.Array
    moves: jax.Array
    cost: jax.Array


@partial(jax.jit, static_argnames=("corner_rule", "unit_cost"))
def follow_policy(walls: jax.Array, target: jax.Array, actions: jax.Array, corner_rule: bool = False,
                  unit_cost: bool = False) -> PolicyPaths:
    """Run the policy ``actions`` (H, W) int (indices of ``grid.MOVES[:8]``) from every cell
    at once for H * W steps: a deterministic policy on a fixed map that has not arrived by
    then repeats a state, so it never arrives. An illegal move (``grid.legal_moves``)
    leaves the agent in place for good. Wall cells never arrive."""
    H, W = walls.shape
    legal = grid.legal_moves(walls, corner_rule)
    moves = jnp.asarray(grid.MOVES)
    costs = jnp.asarray(grid.move_costs(unit_cost))
    rows, cols = jnp.meshgrid(jnp.arange(H), jnp.arange(W), indexing="ij")
    pos = jnp.stack([rows, cols], -1).reshape(-1, 2).astype(jnp.int32)
    at_goal = lambda p: (p[:, 0] == target[0]) & (p[:, 1] == target[1])
    free = ~walls.reshape(-1)

    def step(_, carry):
        pos, arrived, n, cost = carry
        a = actions[pos[:, 0], pos[:, 1]]
        ok = legal[a, pos[:, 0], pos[:, 1]] & ~arrived
        pos = jnp.where(ok[:, None], pos + moves[a], pos)
        n = n + ok
        cost = cost + jnp.where(ok, costs[a], 0.0)
        return pos, arrived | (at_goal(pos) & free), n, cost

    init = (pos, at_goal(pos) & free, jnp.zeros(H * W, jnp.int32), jnp.zeros(H * W, jnp.float32))
    _, arrived, n, cost = jax.lax.fori_loop(0, H * W, step, init)
    return PolicyPaths(arrived=arrived.reshape(H, W), moves=jnp.where(arrived, n, H * W).reshape(H, W),
                       cost=jnp.where(arrived, cost, jnp.inf).reshape(H, W))


@partial(jax.jit, static_argnames=("corner_rule", "unit_cost"))
def map_facts(walls: jax.Array, target: jax.Array, corner_rule: bool = False,
              unit_cost: bool = False) -> tuple[jax.Array, jax.Array]:
    """(distance, limit), (H, W) each, for one map: the shortest path cost to the goal
    (``grid.shortest_path_lengths``; inf where there is none) and the rollout limit
    ``step_limit`` of the shortest path's moves."""
    dist = grid.shortest_path_lengths(walls, target, corner_rule, unit_cost)
    moves = dist if unit_cost else grid.shortest_path_move_counts(walls, target, corner_rule)
    return dist, step_limit(jnp.where(jnp.isfinite(moves), moves, 0).astype(jnp.int32))


def start_states(distance: jax.Array) -> jax.Array:
    """(H, W) bool: the cells an episode may start from: free, with a path to the goal, not
    the goal itself (from ``map_facts``'s distance)."""
    return jnp.isfinite(distance) & (distance > 0)


def path_metrics(walls: jax.Array, target: jax.Array, actions: jax.Array, distance: jax.Array, limit: jax.Array,
                 start: jax.Array, corner_rule: bool = False, unit_cost: bool = False) -> dict[str, jax.Array]:
    """The greedy policy ``actions`` on one map (``distance`` and ``limit`` from
    ``map_facts``), over all its start states (``start_states``): ``success`` (the path
    reaches the goal at all: the GPPN paper's %Suc), ``optimal`` (and its length is a
    shortest path's, within ``grid.OPTIMAL_COST_TOLERANCE``: %Opt), ``success_limited``
    (within ``step_limit`` moves), each a fraction, ``starts`` their count; and
    ``one_start``, Tamar et al.'s test: from ``start`` (2,), the goal reached within
    ``step_limit`` moves."""
    starts = start_states(distance)
    paths = follow_policy(walls, target, actions, corner_rule, unit_cost)
    in_time = paths.arrived & (paths.moves <= limit)
    n = jnp.maximum(starts.sum(), 1)
    share = lambda x: (x & starts).sum() / n
    return {
        "success": share(paths.arrived),
        "optimal": share(paths.arrived & (jnp.abs(paths.cost - distance) <= grid.OPTIMAL_COST_TOLERANCE)),
        "success_limited": share(in_time),
        "starts": starts.sum(),
        "one_start": in_time[start[0], start[1]] & starts[start[0], start[1]],
    }


def random_start(key: jax.Array, distance: jax.Array) -> jax.Array:
    """(2,) a start drawn uniformly from ``start_states`` ((0, 0), a wall, if there is none)."""
    ok = start_states(distance).reshape(-1)
    W = distance.shape[1]
    flat = jnp.where(jnp.any(ok), jax.random.categorical(key, jnp.where(ok, 0.0, -jnp.inf)), 0)
    return jnp.stack([flat // W, flat % W]).astype(jnp.int32)


def dataset_statistics(data: GridworldData) -> dict[str, float]:
    """Obstacle density of the interior, demonstrations per map and their moves."""
    walls = np.asarray(data.walls)
    lengths = np.asarray(data.lengths)
    used = lengths > 0
    return {
        "maps": int(walls.shape[0]),
        "interior_obstacle_share": float(walls[:, 1:-1, 1:-1].mean()),
        "demonstrations_per_map": float(used.sum(1).mean()),
        "mean_moves": float(lengths[used].mean()),
        "max_moves": int(lengths.max()),
    }
