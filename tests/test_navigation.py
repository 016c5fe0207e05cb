"""The grid navigation environment (envs.navigation) in its three modes."""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import datasets, grid, render as render_lib, testing
from envs import navigation as nav
from envs.navigation import EMBODIED, FULLY_OBSERVABLE, MODES, PARTIALLY_OBSERVABLE, NavigationEnv
from envs.visibility import visible_window
from jaxplan.errors import ConfigError

KEY = jax.random.key(0)
SIZE = 9  # every map in this file is 9x9, so each jitted function compiles once per mode
ENVS = {mode: NavigationEnv(mode) for mode in MODES}
RESET = {mode: jax.jit(env.reset) for mode, env in ENVS.items()}
STEP = {mode: jax.jit(env.step) for mode, env in ENVS.items()}
# Step every state of a batch with every action: (B,) states x (A,) actions -> (B, A).
STEP_ALL_ACTIONS = {
    mode: jax.jit(jax.vmap(jax.vmap(env.step, in_axes=(None, None, 0, None)), in_axes=(None, 0, None, None)))
    for mode, env in ENVS.items()
}
VISIBLE = jax.jit(visible_window)


# ----------------------------------------------------------------------------- level helpers


def dfs_maze(rng: np.random.Generator, cells: int = 4) -> np.ndarray:
    """(2c+1, 2c+1) perfect maze by randomised depth-first search (NumPy, test-only)."""
    size = 2 * cells + 1
    walls = np.ones((size, size), bool)
    seen = np.zeros((cells, cells), bool)
    stack = [(0, 0)]
    seen[0, 0] = True
    walls[1, 1] = False
    while stack:
        r, c = stack[-1]
        options = [(r + dr, c + dc) for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1))
                   if 0 <= r + dr < cells and 0 <= c + dc < cells and not seen[r + dr, c + dc]]
        if not options:
            stack.pop()
            continue
        nr, nc = options[rng.integers(len(options))]
        seen[nr, nc] = True
        walls[2 * nr + 1, 2 * nc + 1] = False
        walls[r + nr + 1, c + nc + 1] = False
        stack.append((nr, nc))
    return walls


def bank(walls: np.ndarray, rng: np.random.Generator, embodied: bool = False) -> types.SimpleNamespace:
    """Levels with a random free start (and orientation) and a different free target each."""
    starts, targets = [], []
    for level in walls:
        free = np.argwhere(~level)
        a, b = rng.choice(len(free), 2, replace=False)
        start = free[a]
        if embodied:
            start = np.concatenate([[rng.integers(grid.NUM_ORIENTATIONS)], start])
        starts.append(start)
        targets.append(free[b])
    return types.SimpleNamespace(walls=walls, start=np.array(starts, np.int32), target=np.array(targets, np.int32))


def corridor() -> np.ndarray:
    """A 9x9 map whose only free cells are the corridor (1, 1) .. (1, 7)."""
    walls = np.ones((SIZE, SIZE), bool)
    walls[1, 1:-1] = False
    return walls


def one_level(env: NavigationEnv, walls: np.ndarray, start, target, **kwargs):
    levels = types.SimpleNamespace(walls=walls[None], start=np.asarray([start]), target=np.asarray([target]))
    return env.make_params(levels, **kwargs)


def run_actions(env: NavigationEnv, params, actions):
    """Steps (obs, state, reward, terminated, truncated, info) after each action (jitted step)."""
    step = STEP[env.mode]
    obs, state = RESET[env.mode](KEY, params)
    out = []
    for a in actions:
        obs, state, reward, terminated, truncated, info = step(KEY, state, jnp.int32(a), params)
        out.append((obs, state, float(reward), bool(terminated), bool(truncated), {k: np.asarray(v) for k, v in info.items()}))
    return out


# ----------------------------------------------------------------------------- construction


def test_unknown_mode_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="allowed"):
        NavigationEnv("fully_observable")


def test_make_params_checks_shapes_and_sets_mode_defaults() -> None:
    walls = corridor()
    with pytest.raises(ValueError, match="start"):
        one_level(NavigationEnv(EMBODIED), walls, (1, 1), (1, 5))  # embodied starts are (o, r, c)
    with pytest.raises(ValueError, match="too wide"):
        one_level(NavigationEnv(FULLY_OBSERVABLE), np.ones((5, 29), bool), (1, 1), (1, 5))
    assert one_level(NavigationEnv(FULLY_OBSERVABLE), walls, (1, 1), (1, 5)).max_steps == 200
    assert one_level(NavigationEnv(PARTIALLY_OBSERVABLE), walls, (1, 1), (1, 5)).max_steps == 500
    params = one_level(NavigationEnv(EMBODIED), walls, (0, 1, 1), (1, 5))
    assert params.max_steps == 500 and not params.backward_enabled and params.loop_detection


def test_make_params_accepts_dataset_tasks_and_default_params_calls_sample_tasks(monkeypatch) -> None:
    """``default_params`` asks ``envs.datasets.sample_tasks`` for 7x7-cell mazes with at least
    15 expert moves (faked here: generating real mazes is the datasets module's business)."""
    rng = np.random.default_rng(0)
    calls = []

    def fake_sample_tasks(key, num, height_cells=datasets.MAZE_CELLS, width_cells=datasets.MAZE_CELLS,
                          min_moves=datasets.MIN_EXPERT_MOVES, embodied=False):
        calls.append(dict(num=num, height_cells=height_cells, width_cells=width_cells, min_moves=min_moves, embodied=embodied))
        levels = bank(np.stack([dfs_maze(rng, 7) for _ in range(num)]), rng, embodied)
        return datasets.Tasks(walls=jnp.asarray(levels.walls), start=jnp.asarray(levels.start), target=jnp.asarray(levels.target))

    monkeypatch.setattr(datasets, "sample_tasks", fake_sample_tasks)
    nav._default_params.cache_clear()
    try:
        for mode in MODES:
            params = NavigationEnv(mode, default_num_levels=3).default_params
            assert params.walls.shape == (3, 15, 15)
            assert params.start.shape == (3, 3 if mode == EMBODIED else 2)
            assert params.max_steps == nav.DEFAULT_MAX_STEPS[mode]
    finally:
        nav._default_params.cache_clear()
    assert calls == [dict(num=3, height_cells=7, width_cells=7, min_moves=15, embodied=mode == EMBODIED) for mode in MODES]


# ----------------------------------------------------------------------------- reset


@pytest.mark.parametrize("mode", MODES)
def test_reset_draws_levels_from_the_bank_by_key(mode: str) -> None:
    rng = np.random.default_rng(1)
    env = ENVS[mode]
    levels = bank(np.stack([dfs_maze(rng) for _ in range(8)]), rng, embodied=mode == EMBODIED)
    params = env.make_params(levels)
    keys = jax.random.split(jax.random.key(3), 64)
    obs, state = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    level = np.asarray(state.level)
    assert len(np.unique(level)) >= 6  # 64 draws of 8 levels
    np.testing.assert_array_equal(np.asarray(state.pose), levels.start[level])
    np.testing.assert_array_equal(np.asarray(obs["pose"]), levels.start[level])
    again = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)[1].level
    np.testing.assert_array_equal(np.asarray(again), level)  # a function of the key
    maps = np.asarray(obs["map"])
    if mode == FULLY_OBSERVABLE:
        np.testing.assert_array_equal(maps[..., 0], levels.walls[level])
        targets = np.argwhere(maps[..., 1])
        np.testing.assert_array_equal(targets[:, 1:], levels.target[level])
    else:  # the start view only: a subset of the 5x5 window, walls and free split correctly
        seen = maps[..., 0] + maps[..., 1]
        assert seen.max() == 1
        for i in range(len(keys)):
            expected = np.asarray(VISIBLE(jnp.asarray(levels.walls[level[i]]), jnp.asarray(levels.start[level[i]][-2:])))
            np.testing.assert_array_equal(seen[i].astype(bool), expected)
            np.testing.assert_array_equal(maps[i, ..., 0].astype(bool), expected & levels.walls[level[i]])


def test_fully_observable_maps_stay_the_level_through_auto_resets() -> None:
    """The map (one row of the params' precomputed level maps) is the level's walls and
    target after every step of a vmapped auto-resetting rollout, where resets change the
    level under the step's select."""
    from envs.wrappers import AutoReset

    rng = np.random.default_rng(11)
    env = ENVS[FULLY_OBSERVABLE]
    levels = bank(np.stack([dfs_maze(rng) for _ in range(8)]), rng)
    params = env.make_params(levels)
    auto = AutoReset(env)

    def rollout(key):
        _, state = auto.reset(key, params)

        def one(state, k):
            obs, state, _, terminated, truncated, _ = auto.step(k, state, jax.random.randint(k, (), 0, 9), params)
            return state, (obs["map"], state.level, terminated | truncated)

        return jax.lax.scan(one, state, jax.random.split(key, 40))[1]

    maps, level, done = jax.device_get(jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.key(4), 16)))
    assert done.sum() >= 20 and len(np.unique(level)) == 8
    np.testing.assert_array_equal(maps[..., 0], levels.walls[level])
    rows, cols = np.indices((SIZE, SIZE))
    target = levels.target[level]
    np.testing.assert_array_equal(maps[..., 1], (rows == target[..., 0, None, None]) & (cols == target[..., 1, None, None]))


def test_draw_index_is_close_to_uniform() -> None:
    """Level draws: split keys and consecutive seeds both spread evenly over the bank."""
    n = 7
    for keys in [jax.random.split(jax.random.key(11), 7000), jax.vmap(jax.random.key)(jnp.arange(7000))]:
        counts = np.bincount(np.asarray(jax.vmap(lambda k: nav.draw_index(k, n))(keys)), minlength=n)
        assert counts.sum() == 7000 and np.abs(counts - 1000).max() < 150  # ~5 standard deviations


# ----------------------------------------------------------------------------- moves


def _all_pose_states(env: NavigationEnv, params):
    """A batch of states, one per pose (every cell, walls included [, every orientation])."""
    _, state = RESET[env.mode](KEY, params)
    cells = np.argwhere(np.ones((SIZE, SIZE), bool))
    if env.embodied:
        poses = np.array([(o, r, c) for o in range(grid.NUM_ORIENTATIONS) for r, c in cells], np.int32)
    else:
        poses = cells.astype(np.int32)
    states = jax.vmap(lambda p: state.replace(pose=p))(jnp.asarray(poses))
    return poses, states


def _outputs(result):
    _, new_states, reward, terminated, truncated, info = result
    return (np.asarray(new_states.pose), np.asarray(reward), np.asarray(terminated), np.asarray(truncated),
            np.asarray(info["success"]), np.asarray(info["failure"]))


def _expected_move(poses_rc: np.ndarray, legal: np.ndarray, delta: np.ndarray):
    """Expected (new (r, c), terminated, failure) of moves with the given legality."""
    moved = np.where(legal[:, None], poses_rc + delta, poses_rc)
    return moved, ~legal, np.where(legal, nav.FAILURE_NONE, nav.FAILURE_ILLEGAL_MOVE)


@settings(deadline=None, max_examples=8)
@given(seed=st.integers(0, 2**31 - 1), mode=st.sampled_from([FULLY_OBSERVABLE, PARTIALLY_OBSERVABLE]))
def test_2d_moves_follow_moves_and_the_corner_rule(seed: int, mode: str) -> None:
    """Every (cell, action): legal iff ``envs.grid.legal_moves`` says so (corner rule, no move
    from or into a wall, off-map cells are walls); a legal move goes to pos + MOVES[a], an
    illegal one terminates with the agent in place; done terminates, succeeding at the target."""
    rng = np.random.default_rng(seed)
    walls = rng.random((SIZE, SIZE)) < 0.35  # open maps with many corners and no border
    walls[3, 3] = False
    target = np.array([3, 3])
    env = ENVS[mode]
    params = one_level(env, walls, (3, 3), target, loop_detection=False)
    poses, states = _all_pose_states(env, params)
    legal = np.asarray(grid.legal_moves(jnp.asarray(walls)))[:, poses[:, 0], poses[:, 1]]  # (9, B)
    new_pose, reward, terminated, truncated, success, failure = _outputs(
        STEP_ALL_ACTIONS[mode](KEY, states, jnp.arange(grid.NUM_ACTIONS), params))
    for a in range(grid.NUM_MOVES):
        moved, ends, code = _expected_move(poses, legal[a], grid.MOVES[a])
        np.testing.assert_array_equal(new_pose[:, a], moved)
        np.testing.assert_array_equal(terminated[:, a], ends)
        np.testing.assert_array_equal(failure[:, a], code)
    at_target = np.all(poses == target, axis=1)
    np.testing.assert_array_equal(new_pose[:, grid.DONE], poses)
    assert terminated[:, grid.DONE].all()
    np.testing.assert_array_equal(success[:, grid.DONE], at_target)
    np.testing.assert_array_equal(reward[:, grid.DONE], at_target.astype(np.float32))
    np.testing.assert_array_equal(failure[:, grid.DONE], np.where(at_target, nav.FAILURE_NONE, nav.FAILURE_FALSE_DONE))
    assert not truncated.any() and (reward[:, : grid.NUM_MOVES] == 0).all() and not success[:, : grid.NUM_MOVES].any()


@settings(deadline=None, max_examples=8)
@given(seed=st.integers(0, 2**31 - 1), backward_enabled=st.booleans())
def test_embodied_moves_follow_the_direction_list_and_turns(seed: int, backward_enabled: bool) -> None:
    """forward moves by MOVES[o], backward by -MOVES[o] (or is a disabled action), both with
    the 2D legality; turn right is o - 1, turn left o + 1 (mod 8); done ignores orientation."""
    rng = np.random.default_rng(seed)
    walls = rng.random((SIZE, SIZE)) < 0.35
    walls[2, 2] = False
    env = ENVS[EMBODIED]
    params = one_level(env, walls, (0, 2, 2), (2, 2), loop_detection=False, backward_enabled=backward_enabled)
    poses, states = _all_pose_states(env, params)
    o, rc = poses[:, 0], poses[:, 1:]
    legal = np.asarray(grid.legal_moves(jnp.asarray(walls)))
    new_pose, _, terminated, _, success, failure = _outputs(
        STEP_ALL_ACTIONS[EMBODIED](KEY, states, jnp.arange(grid.NUM_EMBODIED_ACTIONS), params))

    def check(action, expected_rc, expected_o, ends, code):
        np.testing.assert_array_equal(new_pose[:, action, 1:], expected_rc)
        np.testing.assert_array_equal(new_pose[:, action, 0], expected_o)
        np.testing.assert_array_equal(terminated[:, action], ends)
        np.testing.assert_array_equal(failure[:, action], code)

    forward_legal = legal[o, rc[:, 0], rc[:, 1]]
    moved, ends, code = _expected_move(rc, forward_legal, grid.MOVES[o])
    check(grid.EMBODIED_FORWARD, moved, o, ends, code)
    if backward_enabled:
        backward_legal = legal[(o + 4) % 8, rc[:, 0], rc[:, 1]]
        moved, ends, code = _expected_move(rc, backward_legal, -grid.MOVES[o])
        check(grid.EMBODIED_BACKWARD, moved, o, ends, code)
    else:
        check(grid.EMBODIED_BACKWARD, rc, o, np.ones(len(o), bool), nav.FAILURE_DISABLED_ACTION)
    # Turns change only the orientation (the agent never stands on a wall in an episode).
    free = ~walls[rc[:, 0], rc[:, 1]]
    for action, turn in [(grid.EMBODIED_TURN_RIGHT, -1), (grid.EMBODIED_TURN_LEFT, 1)]:
        np.testing.assert_array_equal(new_pose[free, action], np.c_[(o[free] + turn) % 8, rc[free]])
        assert not terminated[free, action].any()
    at_target = np.all(rc == (2, 2), axis=1)
    assert terminated[:, grid.EMBODIED_DONE].all()
    np.testing.assert_array_equal(success[:, grid.EMBODIED_DONE], at_target)  # any orientation


# ----------------------------------------------------------------------------- termination

RIGHT, LEFT = 2, 6  # MOVES indices of (0, 1) and (0, -1)


@pytest.mark.parametrize("mode", [FULLY_OBSERVABLE, PARTIALLY_OBSERVABLE])
def test_success_false_done_and_wall(mode: str) -> None:
    env = ENVS[mode]
    params = one_level(env, corridor(), (1, 1), (1, 3))
    out = run_actions(env, params, [RIGHT, RIGHT, grid.DONE])
    assert [o[3] for o in out] == [False, False, True] and out[-1][2] == 1.0 and out[-1][5]["success"]
    out = run_actions(env, params, [RIGHT, grid.DONE])
    assert out[-1][3] and out[-1][2] == 0.0 and out[-1][5]["failure"] == nav.FAILURE_FALSE_DONE
    out = run_actions(env, params, [0])  # down, into the wall
    assert out[0][3] and out[0][5]["failure"] == nav.FAILURE_ILLEGAL_MOVE
    np.testing.assert_array_equal(np.asarray(out[0][0]["pose"]), (1, 1))
    out = run_actions(env, params, [1])  # diagonal down-right: destination is a wall
    assert out[0][3] and out[0][5]["failure"] == nav.FAILURE_ILLEGAL_MOVE


def test_loop_fully_observable_is_any_revisit() -> None:
    env = ENVS[FULLY_OBSERVABLE]
    params = one_level(env, corridor(), (1, 1), (1, 7), loop_rule="revisit")
    out = run_actions(env, params, [RIGHT, LEFT])
    assert not out[0][3] and out[1][3] and out[1][5]["failure"] == nav.FAILURE_LOOP
    np.testing.assert_array_equal(np.asarray(out[1][0]["pose"]), (1, 1))  # the agent did move back
    no_loops = one_level(env, corridor(), (1, 1), (1, 7), loop_detection=False)
    assert not any(o[3] for o in run_actions(env, no_loops, [RIGHT, LEFT, RIGHT, LEFT]))


@pytest.mark.parametrize("mode", [PARTIALLY_OBSERVABLE, EMBODIED])
def test_loop_partially_observable_needs_no_new_cells_since_the_visit(mode: str) -> None:
    """Right (sees new cells), left (back at the start, but the map has grown: no loop), right
    (same pose and map as after the first move: loop)."""
    env = ENVS[mode]
    if mode == EMBODIED:  # facing right: forward, turn x4, forward, turn x4, forward
        start, fwd, turn = (2, 1, 1), [grid.EMBODIED_FORWARD], [grid.EMBODIED_TURN_LEFT] * 4
        actions = fwd + turn + fwd + turn + fwd
    else:
        start, actions = (1, 1), [RIGHT, LEFT, RIGHT]
    params = one_level(env, corridor(), start, (1, 7), loop_rule="revisit")
    out = run_actions(env, params, actions)
    ends = [o[3] for o in out]
    assert ends == [False] * (len(actions) - 1) + [True]
    assert out[-1][5]["failure"] == nav.FAILURE_LOOP


def test_turning_in_place_eight_times_is_a_loop() -> None:
    env = ENVS[EMBODIED]
    params = one_level(env, corridor(), (0, 1, 3), (1, 7), loop_rule="revisit")
    out = run_actions(env, params, [grid.EMBODIED_TURN_RIGHT] * 8)
    assert [o[3] for o in out] == [False] * 7 + [True] and out[-1][5]["failure"] == nav.FAILURE_LOOP


def reference_check_repeat(path: list, offset: int = 5) -> bool:
    """The CALVIN reference's repeat test (docs/reference.md#planners), on a Python list of poses: the
    current pose at distance r >= offset (the nearest such), and the last r poses equal to
    the r before them."""
    rev = list(reversed(path))
    if len(rev) > 2 * offset and rev[0] in rev[offset:]:
        r = rev[offset:].index(rev[0]) + offset
        return rev[:r] == rev[r : 2 * r]
    return False


def _looping_sequences(rng: np.random.Generator, count: int, length: int, poses: int) -> np.ndarray:
    """Pose-index sequences that often go back to a pose 1..11 steps earlier, so cycles of
    many periods (and near-misses) occur."""
    out = np.zeros((count, length), np.int32)
    for i in range(count):
        seq = [int(rng.integers(poses))]
        for _ in range(length - 1):
            back = int(rng.integers(1, min(len(seq), 12) + 1))
            seq.append(seq[-back] if rng.random() < 0.8 else int(rng.integers(poses)))
        out[i] = seq
    return out


@pytest.mark.parametrize("table", [True, False])
@pytest.mark.parametrize("max_steps, poses", [(60, 40), (300, 3000)])  # uint8 and int16 buffers
def test_repeat_step_matches_the_reference_check_on_random_paths(table: bool, max_steps: int, poses: int) -> None:
    """The incremental rule (run counters, optional time table) against check_repeat on every
    prefix of random paths, for both ways of finding r and both buffer dtypes."""
    rng = np.random.default_rng(max_steps + table)
    paths = _looping_sequences(rng, 100, max_steps + 1, poses)

    def flags(path: jax.Array) -> jax.Array:
        state = nav.repeat_start(path[0], max_steps, poses, table=table)
        step = lambda s, n: nav.repeat_step(s, path[n], n)
        return jax.lax.scan(step, state, jnp.arange(1, max_steps + 1))[1]

    got = np.asarray(jax.jit(jax.vmap(flags))(jnp.asarray(paths)))
    expected = np.array([[reference_check_repeat(list(p[: n + 1])) for n in range(1, max_steps + 1)] for p in paths])
    assert expected.sum() > 20  # the sequences do loop
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("table", [True, False])
@pytest.mark.parametrize("max_steps, poses", [(60, 12), (300, 3000)])
def test_repeat_restart_ignores_what_the_old_path_left_in_the_buffers(table: bool, max_steps: int, poses: int) -> None:
    """A path restarted on an old path's buffers (``repeat_restart``, as auto-reset does)
    gives check_repeat's flags on every prefix of the new path, as a fresh start does; the
    old paths loop over the same few poses, so stale poses, runs and times are everywhere."""
    rng = np.random.default_rng(7 * max_steps + table)
    old, new = (_looping_sequences(rng, 100, max_steps + 1, poses) for _ in range(2))
    lengths = rng.integers(0, max_steps + 1, 100)  # how far the old path got before its reset

    def flags(old_path: jax.Array, length: jax.Array, path: jax.Array) -> jax.Array:
        state = nav.repeat_start(old_path[0], max_steps, poses, table=table)
        old_step = lambda s, n: (jax.tree.map(lambda a, b: jnp.where(n <= length, a, b), nav.repeat_step(s, old_path[n], n)[0], s), None)
        state = jax.lax.scan(old_step, state, jnp.arange(1, max_steps + 1))[0]
        state = nav.repeat_restart(state, path[0])
        step = lambda s, n: nav.repeat_step(s, path[n], n)
        return jax.lax.scan(step, state, jnp.arange(1, max_steps + 1))[1]

    got = np.asarray(jax.jit(jax.vmap(flags))(jnp.asarray(old), jnp.asarray(lengths), jnp.asarray(new)))
    expected = np.array([[reference_check_repeat(list(p[: n + 1])) for n in range(1, max_steps + 1)] for p in new])
    assert expected.sum() > 20
    np.testing.assert_array_equal(got, expected)


def _sticky_legal_action(env: NavigationEnv, params, state, previous: jax.Array, key: jax.Array) -> jax.Array:
    """A random legal, non-done action (jittable); with probability 0.75 the one that undoes
    the previous move (2D) or repeats the previous turn (embodied), where legal, so that
    the "repeat" rule's cycles happen."""
    k_pick, k_stick = jax.random.split(key)
    if env.embodied:
        actions = jnp.array([grid.EMBODIED_FORWARD, grid.EMBODIED_TURN_RIGHT, grid.EMBODIED_TURN_LEFT])
        forward = grid.embodied_translation(state.pose[0], jnp.int32(grid.EMBODIED_FORWARD))
        legal = jnp.array([env._is_legal(params, state.level, state.pose[-2:], forward), True, True])
        back = previous
    else:
        actions = jnp.arange(grid.NUM_MOVES)
        legal = jax.vmap(lambda d: env._is_legal(params, state.level, state.pose, d))(jnp.asarray(grid.MOVES)[:grid.NUM_MOVES])
        back = (previous + 4) % grid.NUM_MOVES
    pick = actions[jnp.argmax(jnp.where(legal, jax.random.uniform(k_pick, legal.shape), -1.0))]
    back_legal = jnp.any((actions == back) & legal)
    return jnp.where(back_legal & (jax.random.uniform(k_stick) < 0.75), back, pick).astype(jnp.int32)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.slow
def test_auto_reset_keeping_the_repeat_buffers_gives_the_fresh_resets_episodes(mode: str) -> None:
    """``AutoReset`` resets through ``reset_reusing`` (the finished episode's "repeat"
    buffers stay); its lazy form resets through ``reset`` (fresh buffers). Long vmapped
    rollouts of a legal, mostly back-and-forth policy (so that episodes loop, and run long
    on stale buffers) give the same observations, rewards, ends and failure codes."""
    from envs.wrappers import AutoReset

    rng = np.random.default_rng(5)
    env = ENVS[mode]
    levels = bank(np.stack([dfs_maze(rng) for _ in range(8)]), rng, embodied=mode == EMBODIED)
    params = env.make_params(levels, max_steps=40)
    assert (params.loop_rule, params.loop_detection) == ("repeat", True)

    def rollout(auto, key):
        _, state = auto.reset(key, params)

        def one(carry, k):
            state, previous = carry
            action = _sticky_legal_action(env, params, state, previous, k)
            obs, state, reward, terminated, truncated, info = auto.step(k, state, action, params)
            return (state, action), (obs, reward, terminated, truncated, info["failure"])

        return jax.lax.scan(one, (state, jnp.int32(0)), jax.random.split(key, 400))[1]

    keys = jax.random.split(jax.random.key(2), 16)
    kept, fresh = (jax.device_get(jax.jit(jax.vmap(lambda k, a=auto: rollout(a, k)))(keys))
                   for auto in (AutoReset(env), AutoReset(env, lazy=True)))
    failure = kept[-1]
    assert (failure == nav.FAILURE_LOOP).sum() >= 30 and (failure == nav.FAILURE_TIME_LIMIT).sum() >= 10
    for a, b in zip(jax.tree.leaves(kept), jax.tree.leaves(fresh), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("mode", MODES)
def test_repeat_rule_is_the_default(mode: str) -> None:
    params = one_level(ENVS[mode], corridor(), (2, 1, 1) if mode == EMBODIED else (1, 1), (1, 7))
    assert params.loop_rule == "repeat" and params.loop_detection


@pytest.mark.slow
def test_unknown_loop_rule_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="loop_rule"):
        one_level(ENVS[FULLY_OBSERVABLE], corridor(), (1, 1), (1, 7), loop_rule="cycle")
    # params changed after make_params (envs.registry.make replaces static fields) are checked on use
    from envs.registry import make

    env, params = make("Maze-v0", loop_rule="cycle")
    with pytest.raises(ConfigError, match="loop_rule"):
        env.reset(KEY, params)


@pytest.mark.slow
def test_unknown_visibility_rule_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="visibility rule 'cone'; allowed: ray, shadow"):
        one_level(ENVS[PARTIALLY_OBSERVABLE], corridor(), (1, 1), (1, 7), visibility="cone")
    from envs.registry import make

    with pytest.raises(ConfigError, match="visibility"):
        make("MazePartial-v0", visibility="cone")
    # params changed after make_params skip its check: the step checks on use
    env, params = make("MazePartial-v0")
    with pytest.raises(ConfigError, match="visibility"):
        env.reset(KEY, params.replace(visibility="cone"))
    # the registry's keyword sets the env's rule, which make_params follows
    env, params = make("MazePartial-v0", visibility="shadow")
    assert env.visibility == "shadow" and params.visibility == "shadow"


@pytest.mark.parametrize("rule", ["shadow", "ray"])
@pytest.mark.slow
def test_seen_map_follows_the_visibility_rule(rule: str) -> None:
    """The first observation of a partially observable episode is the start's visible window
    under the chosen rule (and the two rules differ on this level)."""
    rng = np.random.default_rng(3)
    walls = rng.random((9, 9)) < 0.45
    walls[4, 4] = False
    env = ENVS[PARTIALLY_OBSERVABLE]
    params = one_level(env, walls, (4, 4), (0, 0) if not walls[0, 0] else (4, 4), visibility=rule)
    obs, _ = env.reset(KEY, params)
    seen = np.asarray(obs["map"][..., 0] + obs["map"][..., 1] > 0) | (np.asarray(obs["map"][..., 2]) > 0)
    expected = {r: np.asarray(visible_window(jnp.asarray(walls), jnp.asarray((4, 4)), rule=r)) for r in ("shadow", "ray")}
    np.testing.assert_array_equal(seen, expected[rule])
    assert not np.array_equal(expected["shadow"], expected["ray"])


def test_repeat_rule_ends_an_oscillation_after_two_cycles_of_six() -> None:
    """Right/left from (1, 1): the path alternates A, B, ...; the nearest earlier A at
    distance >= 5 is 6 back, so the loop is declared once 12 poses repeat: at step 11."""
    env = ENVS[FULLY_OBSERVABLE]
    params = one_level(env, corridor(), (1, 1), (1, 7))
    out = run_actions(env, params, [RIGHT, LEFT] * 7)
    ends = [o[3] for o in out]
    assert ends.index(True) == 10 and out[10][5]["failure"] == nav.FAILURE_LOOP
    path = [(1, 1)] + [tuple(int(v) for v in o[0]["pose"]) for o in out[:11]]
    assert reference_check_repeat(path) and not any(reference_check_repeat(path[: t + 1]) for t in range(11))


def test_repeat_rule_does_not_end_a_single_revisit() -> None:
    """Right, left: back at the start (the "revisit" rule's loop) but no repeated cycle."""
    env = ENVS[FULLY_OBSERVABLE]
    params = one_level(env, corridor(), (1, 1), (1, 7))
    out = run_actions(env, params, [RIGHT, LEFT, RIGHT, RIGHT, RIGHT])
    assert not any(o[3] for o in out)


@pytest.mark.parametrize("mode", MODES)
def test_max_steps_truncates(mode: str) -> None:
    env = ENVS[mode]
    start = (2, 1, 1) if mode == EMBODIED else (1, 1)
    params = one_level(env, corridor(), start, (1, 7), max_steps=3)
    action = grid.EMBODIED_FORWARD if mode == EMBODIED else RIGHT
    out = run_actions(env, params, [action] * 3)
    assert [(o[3], o[4]) for o in out] == [(False, False), (False, False), (False, True)]
    assert out[-1][5]["failure"] == nav.FAILURE_TIME_LIMIT and out[-1][2] == 0.0


# ----------------------------------------------------------------------------- episodes


def _random_legal_episode(
    env: NavigationEnv, params, walls: np.ndarray, rng: np.random.Generator, steps: int, sticky: float = 0.0
):
    """Observations and step outputs of an episode of random legal, non-done actions; with
    probability ``sticky`` a step undoes the previous move (2D) or repeats the last turn
    (embodied) where that is legal, so that cycles of several lengths occur."""
    step = STEP[env.mode]
    obs, state = RESET[env.mode](KEY, params)
    legal = np.asarray(grid.legal_moves(jnp.asarray(walls)))
    history = [(np.asarray(obs["pose"]), np.asarray(obs["map"]))]
    outputs = []
    for _ in range(steps):
        pose = np.asarray(state.pose)
        if env.embodied:
            options = [grid.EMBODIED_TURN_RIGHT, grid.EMBODIED_TURN_LEFT]
            if legal[pose[0], pose[1], pose[2]]:
                options += [grid.EMBODIED_FORWARD] * 2
        else:
            options = [a for a in range(grid.NUM_MOVES) if legal[a, pose[0], pose[1]]]
        action = options[rng.integers(len(options))]
        if outputs and rng.random() < sticky:  # undo the last move / repeat the last action
            back = previous if env.embodied else (previous + 4) % grid.NUM_MOVES
            action = back if back in options else action
        previous = action
        obs, state, _, terminated, truncated, info = step(KEY, state, jnp.int32(action), params)
        history.append((np.asarray(obs["pose"]), np.asarray(obs["map"])))
        outputs.append((bool(terminated), int(info["failure"])))
        if terminated or truncated:
            break
    return history, outputs


@settings(deadline=None, max_examples=10)
@given(seed=st.integers(0, 2**31 - 1), mode=st.sampled_from(MODES))
def test_loop_flag_is_a_repeated_observation(seed: int, mode: str) -> None:
    """Independent reference: with legal actions only, the episode ends exactly when the
    observation (pose, map) equals one seen earlier in the episode (loop)."""
    rng = np.random.default_rng(seed)
    walls = dfs_maze(rng, 4)
    walls[1:-1, 1:-1] &= rng.random((7, 7)) < 0.7  # open up some loops in the maze
    env = ENVS[mode]
    levels = bank(walls[None], rng, embodied=mode == EMBODIED)
    params = env.make_params(levels, loop_rule="revisit")
    history, outputs = _random_legal_episode(env, params, walls, rng, steps=80)
    for t, (terminated, failure) in enumerate(outputs):
        pose, seen_map = history[t + 1]
        repeated = any(np.array_equal(pose, p) and np.array_equal(seen_map, m) for p, m in history[: t + 1])
        assert terminated == repeated, (t, pose)
        assert failure == (nav.FAILURE_LOOP if repeated else nav.FAILURE_NONE)


@settings(deadline=None, max_examples=10)
@given(seed=st.integers(0, 2**31 - 1), mode=st.sampled_from(MODES))
@pytest.mark.slow
def test_repeat_flag_matches_the_reference_check(seed: int, mode: str) -> None:
    """Independent reference: with legal actions only (biased to go back and forth, so
    cycles happen), the episode ends exactly when the reference's check_repeat on the pose
    path so far is true."""
    rng = np.random.default_rng(seed)
    walls = dfs_maze(rng, 3)
    env = ENVS[mode]
    levels = bank(walls[None], rng, embodied=mode == EMBODIED)
    params = env.make_params(levels, max_steps=120)
    history, outputs = _random_legal_episode(env, params, walls, rng, steps=120, sticky=0.9)
    path = [tuple(int(v) for v in history[0][0])]
    for t, (terminated, failure) in enumerate(outputs):
        path.append(tuple(int(v) for v in history[t + 1][0]))
        expected = reference_check_repeat(path)
        assert terminated == expected, (t, path[-12:])
        assert failure == (nav.FAILURE_LOOP if expected else nav.FAILURE_NONE)


@settings(deadline=None, max_examples=10)
@given(seed=st.integers(0, 2**31 - 1), mode=st.sampled_from([PARTIALLY_OBSERVABLE, EMBODIED]))
@pytest.mark.slow
def test_seen_map_accumulates_visible_windows(seed: int, mode: str) -> None:
    """seen_t = OR of visible_window over the positions so far: it only grows, the channels
    split it into walls and free cells, and the target bit stays on once seen."""
    rng = np.random.default_rng(seed)
    walls = dfs_maze(rng, 4)
    walls[1:-1, 1:-1] &= rng.random((7, 7)) < 0.8
    env = ENVS[mode]
    levels = bank(walls[None], rng, embodied=mode == EMBODIED)
    params = env.make_params(levels, loop_detection=False)
    history, _ = _random_legal_episode(env, params, walls, rng, steps=40)
    expected = np.zeros(walls.shape, bool)
    previous_seen = np.zeros(walls.shape, bool)
    target_seen = False
    target = tuple(levels.target[0])
    for pose, obs_map in history:
        expected |= np.asarray(VISIBLE(jnp.asarray(walls), jnp.asarray(pose[-2:])))
        seen = obs_map[..., 0].astype(bool) | obs_map[..., 1].astype(bool)
        np.testing.assert_array_equal(seen, expected)
        np.testing.assert_array_equal(obs_map[..., 0].astype(bool), seen & walls)
        np.testing.assert_array_equal(obs_map[..., 1].astype(bool), seen & ~walls)
        assert (seen >= previous_seen).all()
        target_bit = obs_map[..., 2]
        assert target_bit.sum() == float(seen[target]) and target_bit[target] == float(seen[target])
        target_seen = target_seen or bool(seen[target])
        assert bool(target_bit[target]) == target_seen
        previous_seen = seen


# ----------------------------------------------------------------------------- transforms


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.slow  # make test: check_env's recompilation check
def test_jit_vmap_and_no_recompilation(mode: str) -> None:
    rng = np.random.default_rng(5)
    env = ENVS[mode]
    params = env.make_params(bank(np.stack([dfs_maze(rng) for _ in range(4)]), rng, embodied=mode == EMBODIED))
    traces = {"reset": 0, "step": 0}

    @jax.jit
    def reset(keys, params):
        traces["reset"] += 1
        return jax.vmap(env.reset, in_axes=(0, None))(keys, params)

    @jax.jit
    def step(state, actions, params):
        traces["step"] += 1
        return jax.vmap(env.step, in_axes=(None, 0, 0, None))(KEY, state, actions, params)

    obs, state = reset(jax.random.split(KEY, 16), params)
    for t in range(5):
        actions = jax.random.randint(jax.random.key(t), (16,), 0, env.num_actions)
        obs, state, reward, terminated, truncated, info = step(state, actions, params)
    # New levels of the same shape are data, not a new program.
    other = env.make_params(bank(np.stack([dfs_maze(rng) for _ in range(4)]), rng, embodied=mode == EMBODIED))
    step(state, actions, other)
    reset(jax.random.split(jax.random.key(1), 16), other)
    assert traces == {"reset": 1, "step": 1}
    assert obs["map"].shape == (16, 9, 9, env.num_channels) and obs["map"].dtype == jnp.float32
    assert obs["pose"].shape == (16, 3 if mode == EMBODIED else 2) and obs["pose"].dtype == jnp.int32
    assert reward.shape == terminated.shape == truncated.shape == (16,)
    space = env.observation_space(params)
    for i in range(16):
        assert space.contains({k: np.asarray(v[i]) for k, v in obs.items()})
    assert env.action_space(params).n == env.num_actions


@pytest.mark.parametrize("mode", [FULLY_OBSERVABLE, EMBODIED])  # the partial map is EMBODIED's
def test_shared_environment_check(mode: str) -> None:
    rng = np.random.default_rng(6)
    env = ENVS[mode]
    params = env.make_params(bank(np.stack([dfs_maze(rng) for _ in range(4)]), rng, embodied=mode == EMBODIED))
    testing.check_env(env, params, num_steps=20, batch=4, check_render=True)


# ----------------------------------------------------------------------------- render


@pytest.mark.parametrize("mode", MODES)
def test_render_is_uint8_rgb_of_the_map(mode: str) -> None:
    rng = np.random.default_rng(7)
    env = NavigationEnv(mode, render_scale=8)
    walls = dfs_maze(rng)
    start = (2, 1, 1) if mode == EMBODIED else (1, 1)
    params = one_level(env, walls, start, (7, 7))
    _, state = RESET[mode](KEY, params)
    image = env.render(state, params)
    assert image.dtype == np.uint8 and image.shape == (9 * 8, 9 * 8, 3)
    centre = lambda r, c: image[r * 8 + 4, c * 8 + 4]  # noqa: E731
    agent_cell = image[8:16, 8:16].reshape(-1, 3).astype(int)
    assert (np.abs(agent_cell - np.array(render_lib.AGENT)).max(axis=1) <= 20).sum() >= 4  # disc/arrow
    np.testing.assert_array_equal(centre(7, 7), render_lib.TARGET)
    np.testing.assert_array_equal(centre(0, 1), render_lib.WALL)  # a wall next to the start: seen
    if mode == FULLY_OBSERVABLE:
        np.testing.assert_array_equal(centre(8, 8), render_lib.WALL)
    else:  # a wall far from the start view: shaded as unseen
        assert tuple(centre(8, 8)) != render_lib.WALL and centre(8, 8).sum() > np.sum(render_lib.WALL)
    if mode == EMBODIED:  # the arrow turns with the agent
        turned = env.render(state.replace(pose=jnp.array([0, 1, 1], jnp.int32)), params)
        assert not np.array_equal(turned, image)
