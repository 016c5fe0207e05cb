"""Exact oracles (VI-kernel shortest paths) against Dijkstra written here, and the experts."""

from __future__ import annotations

import functools
import heapq
import math

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from envs import grid
from envs.maze import (
    embodied_expert_trajectory,
    expert_trajectory,
    obstacle_map,
    wilson_maze,
)

# docs/reference.md#planners, written out again here: (drow, dcol) of actions 0..7; 8 = done.
DIRECTIONS = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)]
FORWARD, BACKWARD, TURN_RIGHT, TURN_LEFT, DONE_EMB = range(5)


def _free(walls, r, c) -> bool:
    H, W = walls.shape
    return 0 <= r < H and 0 <= c < W and not walls[r, c]


def _legal(walls, r, c, dr, dc) -> bool:
    """Destination free; a diagonal also needs one of the two cut-past cells free."""
    if not (_free(walls, r, c) and _free(walls, r + dr, c + dc)):
        return False
    if dr and dc:
        return _free(walls, r + dr, c) or _free(walls, r, c + dc)
    return True


def _dijkstra(sources, reverse_edges):
    """Multi-source Dijkstra over reverse edges; returns {state: (cost, moves)} (lexicographic)."""
    best = {s: (0.0, 0) for s in sources}
    heap = [(0.0, 0, s) for s in sources]
    heapq.heapify(heap)
    while heap:
        cost, moves, u = heapq.heappop(heap)
        if (cost, moves) > best[u]:
            continue
        for v, w in reverse_edges(u):
            cand = (cost + w, moves + 1)
            if v not in best or cand < best[v]:
                best[v] = cand
                heapq.heappush(heap, (cand[0], cand[1], v))
    return best


def dijkstra_2d(walls: np.ndarray, target) -> tuple[np.ndarray, np.ndarray]:
    """(cost, moves) from every cell to target; inf where unreachable or on walls."""
    walls = np.asarray(walls, bool)
    H, W = walls.shape
    tr, tc = int(target[0]), int(target[1])

    def reverse_edges(v):
        r, c = v
        for dr, dc in DIRECTIONS:  # u = v - d moves to v by d
            if _legal(walls, r - dr, c - dc, dr, dc):
                yield (r - dr, c - dc), math.hypot(dr, dc)

    cost = np.full((H, W), np.inf)
    moves = np.full((H, W), np.inf)
    if _free(walls, tr, tc):
        for (r, c), (d, m) in _dijkstra([(tr, tc)], reverse_edges).items():
            cost[r, c], moves[r, c] = d, m
    return cost, moves


def dijkstra_embodied(walls: np.ndarray, target, allow_backward=False) -> np.ndarray:
    """Fewest actions from (o, r, c) to any pose in the target cell; inf if impossible."""
    walls = np.asarray(walls, bool)
    H, W = walls.shape
    tr, tc = int(target[0]), int(target[1])

    def successors(o, r, c):
        dr, dc = DIRECTIONS[o]
        if _legal(walls, r, c, dr, dc):
            yield (o, r + dr, c + dc)
        if allow_backward and _legal(walls, r, c, -dr, -dc):
            yield (o, r - dr, c - dc)
        yield ((o - 1) % 8, r, c)  # turn right
        yield ((o + 1) % 8, r, c)  # turn left

    reverse = {}
    for o in range(8):
        for r in range(H):
            for c in range(W):
                if not walls[r, c]:
                    for v in successors(o, r, c):
                        reverse.setdefault(v, []).append(((o, r, c), 1.0))
    out = np.full((8, H, W), np.inf)
    if _free(walls, tr, tc):
        goal = [(o, tr, tc) for o in range(8)]
        for (o, r, c), (d, _) in _dijkstra(goal, lambda v: reverse.get(v, [])).items():
            out[o, r, c] = d
    return out


def _random_map(seed: int, size: int = 9, density: float = 0.3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    walls = rng.random((size, size)) < density
    walls[0] = walls[-1] = walls[:, 0] = walls[:, -1] = True
    return walls


def _assert_lengths_equal(ours, ref):
    ours, ref = np.asarray(ours), np.asarray(ref)
    np.testing.assert_array_equal(np.isinf(ours), np.isinf(ref))
    np.testing.assert_allclose(ours[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-4)


@functools.lru_cache(maxsize=1)
def _eight_mazes() -> np.ndarray:
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    return np.asarray(jax.vmap(lambda k: wilson_maze(k, 7, 7))(keys))


def _mazes(count: int) -> np.ndarray:
    """7x7-cell Wilson mazes (one compiled generator shared by the tests)."""
    return _eight_mazes()[:count]


spl = jax.jit(grid.shortest_path_lengths)
move_counts = jax.jit(grid.shortest_path_move_counts)
spl_embodied = jax.jit(grid.embodied_shortest_path_lengths, static_argnames=("allow_backward",))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), anywhere=st.booleans())
@pytest.mark.slow
def test_shortest_paths_match_dijkstra_on_random_maps(seed, anywhere):
    """Random 9x9 maps (isolated pockets: unreachable cells); target anywhere incl. walls."""
    walls = _random_map(seed)
    rng = np.random.default_rng(seed + 1)
    candidates = np.argwhere(np.ones_like(walls) if anywhere else ~walls)
    target = candidates[rng.integers(len(candidates))]
    ref_cost, ref_moves = dijkstra_2d(walls, target)
    _assert_lengths_equal(spl(walls, target), ref_cost)
    _assert_lengths_equal(move_counts(walls, target), ref_moves)


def test_shortest_paths_match_dijkstra_on_mazes_and_obstacle_maps():
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    obstacles = jax.vmap(lambda k: obstacle_map(k, 15, 15, 14, 4))(keys)
    maps = np.concatenate([_mazes(6), np.asarray(obstacles)])
    rng = np.random.default_rng(0)
    targets = np.stack([np.argwhere(~m)[rng.integers((~m).sum())] for m in maps])
    ours = np.asarray(jax.vmap(grid.shortest_path_lengths)(maps, targets))  # vmapped
    unreachable_free = 0
    for m, t, d in zip(maps, targets, ours):
        ref, _ = dijkstra_2d(m, t)
        _assert_lengths_equal(d, ref)
        unreachable_free += int((np.isinf(ref) & ~m).sum())
    assert unreachable_free > 0, "the obstacle maps should include unreachable free cells"


def test_corner_rule_and_costs_by_hand():
    walls = np.ones((9, 9), bool)
    walls[1, 1] = walls[2, 2] = False  # diagonal neighbours, both cut-past cells walls
    d = np.asarray(spl(walls, np.array([1, 1])))
    assert d[1, 1] == 0 and np.isinf(d[2, 2]) and np.isinf(d).sum() == 80
    walls[1, 2] = False  # now one cut-past cell is free
    d = np.asarray(spl(walls, np.array([1, 1])))
    np.testing.assert_allclose(d[2, 2], math.sqrt(2), rtol=1e-6)
    assert d[1, 2] == 1
    assert np.isinf(np.asarray(spl(walls, np.array([0, 0])))).all()  # target on a wall


@pytest.mark.parametrize("allow_backward", [False, True])
def test_embodied_lengths_match_dijkstra(allow_backward):
    maps = [_random_map(6, 9, 0.4), _random_map(7, 9, 0.3), _random_map(8, 9, 0.15)]
    for i, walls in enumerate(maps):
        free = np.argwhere(~walls)
        target = free[(7 * i + 3) % len(free)]
        ours = spl_embodied(walls, target, allow_backward=allow_backward)
        _assert_lengths_equal(ours, dijkstra_embodied(walls, target, allow_backward))


@pytest.mark.slow
def test_embodied_lengths_vmap_over_mazes():
    mazes = _mazes(3)
    targets = np.array([[1, 1], [13, 13], [7, 5]])
    ours = np.asarray(jax.vmap(grid.embodied_shortest_path_lengths)(mazes, targets))
    for m, t, d in zip(mazes, targets, ours):
        _assert_lengths_equal(d, dijkstra_embodied(m, t))


# --- Experts -----------------------------------------------------------------------------


def _check_2d_expert(walls, start, target, traj, max_len):
    poses, actions, length = np.asarray(traj.poses), np.asarray(traj.actions), int(traj.length)
    ref, ref_moves = dijkstra_2d(walls, target)
    assert poses.shape == (max_len, 2) and actions.shape == (max_len,)
    np.testing.assert_array_equal(poses[0], start)
    cost = 0.0
    for t in range(length - 1):
        a = int(actions[t])
        assert 0 <= a < 8
        dr, dc = DIRECTIONS[a]
        assert _legal(walls, poses[t][0], poses[t][1], dr, dc)
        np.testing.assert_array_equal(poses[t + 1], poses[t] + np.array([dr, dc]))
        cost += math.hypot(dr, dc)
    assert actions[length - 1] == 8, "ends with done"
    np.testing.assert_array_equal(poses[length - 1], target)
    assert bool(traj.success)
    np.testing.assert_allclose(cost, ref[tuple(start)], atol=1e-4)
    assert length - 1 == ref_moves[tuple(start)]
    assert (actions[length:] == 8).all() and (poses[length:] == target).all()  # padding


@pytest.mark.slow
def test_2d_experts_follow_shortest_paths():
    keys = jax.random.split(jax.random.PRNGKey(6), 8)
    walls = _mazes(8)
    rng = np.random.default_rng(1)
    starts, targets = [], []
    for m in walls:
        free = np.argwhere(~m)
        i, j = rng.choice(len(free), 2, replace=False)
        starts.append(free[i]); targets.append(free[j])
    starts, targets = np.array(starts), np.array(targets)
    trajs = jax.vmap(expert_trajectory, (0, 0, 0, 0, None))(keys, walls, starts, targets, 98)
    for n in range(8):
        traj = jax.tree.map(lambda x: x[n], trajs)
        _check_2d_expert(walls[n], starts[n], targets[n], traj, 98)


def _open_room(size: int = 15) -> np.ndarray:
    walls = np.ones((size, size), bool)
    walls[1:-1, 1:-1] = False
    return walls


@pytest.mark.slow
def test_2d_expert_breaks_ties_at_random():
    """Open room, displacement (3, 6): 20 optimal orders of 3 diagonal + 3 straight moves."""
    walls = _open_room()
    start, target = np.array([1, 1]), np.array([4, 7])
    paths = set()
    for key in jax.random.split(jax.random.PRNGKey(7), 32):
        traj = expert_trajectory(key, walls, start, target, 16)
        _check_2d_expert(walls, start, target, traj, 16)
        paths.add(tuple(np.asarray(traj.actions[: traj.length])))
    assert len(paths) >= 6


def test_2d_expert_unreachable_and_truncated():
    walls = _open_room()
    walls[7] = True  # two sealed halves
    traj = expert_trajectory(jax.random.PRNGKey(0), walls, np.array([1, 1]), np.array([12, 4]), 16)
    assert not bool(traj.success) and int(traj.length) == 1 and int(traj.actions[0]) == 8
    walls = np.ones((15, 15), bool)  # a U-shaped corridor: 30+ moves
    walls[1, 1:14] = walls[1:14, 13] = walls[13, 1:14] = False
    traj = expert_trajectory(jax.random.PRNGKey(0), walls, np.array([1, 1]), np.array([13, 1]), 16)
    assert not bool(traj.success) and int(traj.length) == 16
    assert (np.asarray(traj.actions)[:11] == 2).all()  # along the top row


def _check_embodied_expert(walls, start, target, traj, allow_backward=False):
    poses, actions, length = np.asarray(traj.poses), np.asarray(traj.actions), int(traj.length)
    ref = dijkstra_embodied(walls, target, allow_backward)
    np.testing.assert_array_equal(poses[0], start)
    for t in range(length - 1):
        o, r, c = (int(x) for x in poses[t])
        assert (r, c) != tuple(target), "done as soon as the goal cell is reached"
        a = int(actions[t])
        dr, dc = DIRECTIONS[o]
        if a == FORWARD:
            assert _legal(walls, r, c, dr, dc)
            expected = (o, r + dr, c + dc)
        elif a == BACKWARD:
            assert allow_backward and _legal(walls, r, c, -dr, -dc)
            expected = (o, r - dr, c - dc)
        elif a == TURN_RIGHT:
            expected = ((o - 1) % 8, r, c)
        else:
            assert a == TURN_LEFT
            expected = ((o + 1) % 8, r, c)
        assert tuple(poses[t + 1]) == expected
    assert actions[length - 1] == DONE_EMB and tuple(poses[length - 1][1:]) == tuple(target)
    assert bool(traj.success)
    assert length - 1 == ref[tuple(start)], "fewest actions"


@pytest.mark.parametrize("allow_backward", [False, True])
def test_embodied_experts_are_optimal_and_stop_at_the_goal_cell(allow_backward):
    keys = jax.random.split(jax.random.PRNGKey(8), 4)
    walls = _mazes(8)[4:]
    rng = np.random.default_rng(2)
    for n in range(4):
        free = np.argwhere(~walls[n])
        i, j = rng.choice(len(free), 2, replace=False)
        start = np.array([rng.integers(8), *free[i]])
        traj = embodied_expert_trajectory(
            keys[n], walls[n], start, free[j], 200, allow_backward=allow_backward
        )
        _check_embodied_expert(walls[n], start, free[j], traj, allow_backward)
