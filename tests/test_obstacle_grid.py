"""Obstacle gridworlds, their demonstrations and labels, fixed-map greedy rollouts, and the
gridworld suites' options, against independent computations (test_oracles' Dijkstra)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import datasets, obstacle_grid
from jaxplan.errors import ConfigError
from jaxplan.planners import gridworld_suite as gs
from jaxplan.runner.api import Configuration
from test_oracles import DIRECTIONS, _dijkstra, _free

NUM = 24  # maps: one compiled chunk


def _legal(walls, r, c, dr, dc, corner_rule=False) -> bool:
    """The references' rule: the destination is free (and, with the project's corner rule,
    for a diagonal one of the two cells it cuts past)."""
    if not (_free(walls, r, c) and _free(walls, r + dr, c + dc)):
        return False
    return not (corner_rule and dr and dc) or _free(walls, r + dr, c) or _free(walls, r, c + dc)


def dijkstra_2d(walls, target, corner_rule=False, unit_cost=False):
    """(cost, moves) from every cell to target under the rule; inf where unreachable."""
    walls = np.asarray(walls, bool)
    H, W = walls.shape

    def reverse_edges(v):
        for dr, dc in DIRECTIONS:
            if _legal(walls, v[0] - dr, v[1] - dc, dr, dc, corner_rule):
                yield (v[0] - dr, v[1] - dc), 1.0 if unit_cost else math.hypot(dr, dc)

    cost, moves = np.full((H, W), np.inf), np.full((H, W), np.inf)
    if _free(walls, *target):
        for (r, c), (d, m) in _dijkstra([tuple(int(x) for x in target)], reverse_edges).items():
            cost[r, c], moves[r, c] = d, m
    return cost, moves


@pytest.fixture(scope="module")
def grids8():
    return obstacle_grid.make_gridworld_dataset(3, NUM, 8)


def test_obstacle_grids_have_a_border_a_free_interior_goal_and_tamar_sized_obstacles(grids8):
    walls, goal = np.asarray(grids8.walls), np.asarray(grids8.target)
    assert walls.shape == (NUM, 8, 8) and walls.dtype == bool
    for m, g in zip(walls, goal):
        assert m[0].all() and m[-1].all() and m[:, 0].all() and m[:, -1].all()
        assert 1 <= g[0] <= 6 and 1 <= g[1] <= 6 and not m[tuple(g)]
        # 8x8: single-cell obstacles, at most max_obstacles of them
        assert m[1:-1, 1:-1].sum() <= obstacle_grid.GRID_SHAPES[8]["max_obstacles"]
    assert len({m.tobytes() + g.tobytes() for m, g in zip(walls, goal)}) > NUM // 2  # maps differ (few-obstacle ones may repeat)
    # a disc of radius 1 is a plus shape: one obstacle, centre (3, 3)
    w, g = obstacle_grid.obstacle_grid(jax.random.key(0), 9, 1, 1, 1)
    inner = np.asarray(w)[1:-1, 1:-1]
    assert inner.sum() in (0, 1, 5)  # dropped (covers the goal), a 1x1 rectangle or a clipped... plus


def test_demonstrations_are_shortest_paths_from_distinct_reachable_starts(grids8):
    d = jax.tree.map(np.asarray, grids8)
    for n in range(NUM):
        walls, goal = d.walls[n], d.target[n]
        cost_ref, moves_ref = dijkstra_2d(walls, goal)
        used = d.lengths[n] > 0
        reachable = np.isfinite(cost_ref) & (cost_ref > 0)
        # all T slots are used unless fewer reachable cells exist
        assert used.sum() == min(obstacle_grid.TRAJECTORIES, reachable.sum())
        starts = [tuple(s) for s in d.start[n][used]]
        assert len(set(starts)) == len(starts)
        for t in np.flatnonzero(used):
            s, L = tuple(d.start[n, t]), int(d.lengths[n, t])
            assert reachable[s]
            pos, cost = np.array(s), 0.0
            for j in range(L):
                np.testing.assert_array_equal(d.poses[n, t, j], pos)
                dr, dc = DIRECTIONS[int(d.actions[n, t, j])]
                assert _legal(walls, pos[0], pos[1], dr, dc)
                pos, cost = pos + (dr, dc), cost + math.hypot(dr, dc)
            np.testing.assert_array_equal(pos, goal)
            np.testing.assert_allclose(cost, cost_ref[s], atol=1e-4)
            assert L == moves_ref[s]


def test_demonstration_labels_count_every_demonstrated_pose(grids8):
    labels = np.asarray(obstacle_grid.demonstration_labels(grids8))
    d = jax.tree.map(np.asarray, grids8)
    ref = np.zeros_like(labels)
    for n in range(NUM):
        for t in range(d.lengths.shape[1]):
            for j in range(int(d.lengths[n, t])):
                r, c = d.poses[n, t, j]
                ref[n, d.actions[n, t, j], r, c] += 1
    np.testing.assert_array_equal(labels, ref)


def _optimal_sets(walls, goal, corner_rule=False, unit_cost=False):
    cost, _ = dijkstra_2d(walls, goal, corner_rule, unit_cost)
    H, W = walls.shape
    out = np.zeros((8, H, W), bool)
    for r in range(H):
        for c in range(W):
            if not np.isfinite(cost[r, c]) or cost[r, c] == 0:
                continue
            for a, (dr, dc) in enumerate(DIRECTIONS):
                step = 1.0 if unit_cost else math.hypot(dr, dc)
                if _legal(walls, r, c, dr, dc, corner_rule) and abs(step + cost[r + dr, c + dc] - cost[r, c]) < 1e-4:
                    out[a, r, c] = True
    return out


@pytest.mark.slow
def test_all_cell_labels_are_uniform_over_the_optimal_moves_of_every_start_cell(grids8):
    tasks = datasets.sample_tasks(jax.random.key(1), 3)
    maps = [(np.asarray(w), np.asarray(g)) for w, g in zip(tasks.walls, tasks.target)]
    maps += [(np.asarray(grids8.walls[n]), np.asarray(grids8.target[n])) for n in range(4)]
    for (walls, goal), (corner_rule, unit_cost) in zip(maps, [(False, True), (True, False), (False, False)] * 3):
        labels = np.asarray(obstacle_grid.optimal_labels(jnp.asarray(walls), jnp.asarray(goal), corner_rule, unit_cost))
        ref = _optimal_sets(walls, goal, corner_rule, unit_cost)
        np.testing.assert_array_equal(labels > 0, ref)
        counts = ref.sum(0)
        np.testing.assert_allclose(labels.sum(0), (counts > 0).astype(float), atol=1e-6)
        np.testing.assert_allclose(labels[ref], (1.0 / np.maximum(np.broadcast_to(counts, ref.shape), 1))[ref], atol=1e-6)


def _simulate(walls, goal, actions, start):
    """(arrived, moves, cost) of the policy from start, by stepping it here."""
    pos, seen, moves, cost = tuple(start), set(), 0, 0.0
    while pos != tuple(goal):
        if pos in seen:
            return False, None, None
        seen.add(pos)
        dr, dc = DIRECTIONS[int(actions[pos])]
        if not _legal(walls, pos[0], pos[1], dr, dc):
            return False, None, None
        pos, moves, cost = (pos[0] + dr, pos[1] + dc), moves + 1, cost + math.hypot(dr, dc)
    return True, moves, cost


def test_follow_policy_matches_a_step_by_step_rollout(grids8):
    rng = np.random.default_rng(0)
    for n in range(6):
        walls, goal = np.asarray(grids8.walls[n]), np.asarray(grids8.target[n])
        # mostly optimal moves with random errors: both outcomes occur
        opt = _optimal_sets(walls, goal)
        actions = np.where(opt.any(0), opt.argmax(0), 0)
        noise = rng.random(walls.shape) < 0.3
        actions = np.where(noise, rng.integers(0, 8, walls.shape), actions)
        paths = jax.tree.map(np.asarray, obstacle_grid.follow_policy(jnp.asarray(walls), jnp.asarray(goal),
                                                                       jnp.asarray(actions)))
        for r in range(8):
            for c in range(8):
                if walls[r, c]:
                    assert not paths.arrived[r, c]
                    continue
                arrived, moves, cost = _simulate(walls, goal, actions, (r, c))
                assert paths.arrived[r, c] == arrived
                if arrived:
                    assert paths.moves[r, c] == moves
                    np.testing.assert_allclose(paths.cost[r, c], cost, atol=1e-4)


@pytest.mark.slow
def test_path_metrics_of_the_optimal_policy_and_of_a_policy_that_never_moves(grids8):
    walls, goal = grids8.walls[0], grids8.target[0]
    dist, limit = obstacle_grid.map_facts(walls, goal)
    best = jnp.argmax(obstacle_grid.optimal_labels(walls, goal), axis=0)
    start = obstacle_grid.random_start(jax.random.key(0), dist)
    m = obstacle_grid.path_metrics(walls, goal, best, dist, limit, start)
    assert float(m["success"]) == float(m["optimal"]) == float(m["success_limited"]) == 1.0 and bool(m["one_start"])
    cost_ref, moves_ref = dijkstra_2d(np.asarray(walls), np.asarray(goal))
    assert int(m["starts"]) == int((np.isfinite(cost_ref) & (cost_ref > 0)).sum())
    np.testing.assert_array_equal(np.asarray(limit)[np.isfinite(moves_ref)], 2 * moves_ref[np.isfinite(moves_ref)] + 1)
    for corner_rule, unit_cost in ((True, False), (False, True)):  # each rule's optimal policy is optimal under it
        d, lim = obstacle_grid.map_facts(walls, goal, corner_rule, unit_cost)
        pol = jnp.argmax(obstacle_grid.optimal_labels(walls, goal, corner_rule, unit_cost), axis=0)
        m = obstacle_grid.path_metrics(walls, goal, pol, d, lim, start, corner_rule, unit_cost)
        assert float(m["optimal"]) == 1.0
    # "up" everywhere on an open map walled at row 0 only: only (6, 5) and (7, 5) reach the goal
    # (5, 5); the rest of column 5 runs into row 0 and stays there, other columns never meet it
    up = jnp.full(walls.shape, 4)  # (-1, 0)
    walls_open = jnp.zeros((8, 8), bool).at[0].set(True)
    g = jnp.array([5, 5])
    d2, l2 = obstacle_grid.map_facts(walls_open, g)
    m2 = obstacle_grid.path_metrics(walls_open, g, up, d2, l2, jnp.array([7, 5]))
    assert int(m2["starts"]) == 7 * 8 - 1
    assert abs(float(m2["success"]) - 2 / 55) < 1e-6 and bool(m2["one_start"])
    m3 = obstacle_grid.path_metrics(walls_open, g, up, d2, l2, jnp.array([3, 5]))
    assert not bool(m3["one_start"])


def _cfg(**options):
    return Configuration("vin-gridworld", "p", "vin", "obstacles-8", "demonstrations", (0,), options)


def test_gridworld_suite_options_are_checked():
    config, o = gs.static_config(_cfg())
    assert (config.iterations, config.vin_q_channels, config.hidden, config.optimizer) == (10, 10, 150, "rmsprop")
    for bad in (dict(epochs=0), dict(train_maps=-1), dict(optimizer="sgd"), dict(learning_rate=0),
                dict(clip_norm=-1.0), dict(typo=3), dict(hidden=True), dict(nope={"epochs": 2})):
        with pytest.raises(ConfigError):
            gs.static_config(_cfg(**bad))
    with pytest.raises(ConfigError, match="all-cells"):
        gs.options_for(Configuration("s", "p", "vin", "maze-15", "demonstrations", (0,), {}))
    with pytest.raises(ConfigError, match="unknown configuration"):
        gs.options_for(Configuration("s", "p", "calvin", "maze-15", "all-cells", (0,), {}))
    # sub-tables: the setting's, then the planner's
    o = gs.options_for(_cfg(epochs=3, **{"obstacles-8": {"epochs": 4}, "vin": {"epochs": 5}}))
    assert o["epochs"] == 5
    o = gs.options_for(Configuration("s", "p", "gppn", "maze-15", "all-cells", (0,), {}))
    assert (o["iterations"], o["clip_norm"], o["learning_rate"]) == (20, 40.0, 0.001)


@pytest.mark.slow  # the vin-gridworld smoke preset trains through it
def test_one_call_per_map_loss_is_the_mean_per_sample_cross_entropy(grids8):
    """The loss at every demonstrated pose from one planner call per map equals Tamar et
    al.'s per-sample loss: the mean over (map, demonstration, step) of -log softmax of the 8
    move scores at the pose, against the demonstrated move."""
    config, _ = gs.static_config(_cfg(hidden=8, iterations=3))
    labels = obstacle_grid.demonstration_labels(grids8)[:3]
    maps = gs.level_maps(jnp.asarray(grids8.walls[:3]), jnp.asarray(grids8.target[:3]))
    params = gs.init_state(jax.random.key(0), config, maps).params
    loss, (hits, weight) = gs.batch_loss(params, config, maps, labels)
    scores = np.asarray(gs.move_scores(params, config, maps))
    d = jax.tree.map(np.asarray, grids8)
    per_sample = []
    for n in range(3):
        for t in range(d.lengths.shape[1]):
            for j in range(int(d.lengths[n, t])):
                s = scores[n, :, d.poses[n, t, j, 0], d.poses[n, t, j, 1]].astype(np.float64)
                logp = s - s.max() - np.log(np.exp(s - s.max()).sum())
                per_sample.append(-logp[d.actions[n, t, j]])
    assert float(weight) == len(per_sample)
    np.testing.assert_allclose(float(loss), np.mean(per_sample), rtol=1e-5)
