"""Maze3D-v0 (envs/maze3d*.py): exact depth, geometry, the lattice oracle and expert, API."""

from __future__ import annotations

import heapq
import math
import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import envs.gym_adapter  # noqa: F401  (registers the jaxplan/ ids)
from envs import grid, registry, testing
from envs.maze import wilson_maze
from envs.maze3d import BACKWARD, DONE, FORWARD, TURN_LEFT, TURN_RIGHT, Maze3D, params_for_size
from envs.maze3d_expert import dataset_cache_path, load_or_make_dataset, make_dataset, render_frames
from envs.maze3d_lattice import lattice_distances, planning_grid
from envs.maze3d_render import render_native, render_rgbd, render_xla
from jaxplan.kernels import _native

SMALL = dict(width=16, height=12)  # small images where the claim does not need 80 x 60


def small_params(size: int = 3, **overrides):
    return params_for_size(size, None, **{**SMALL, **overrides})


# --------------------------------------------------------------------------- plain Python geometry
# Independent of envs.maze3d_geometry: edges from the widths of the intervals (border g, then
# room s / gap g alternating, the last border g), walls as rectangles.


def py_edges(rooms: int, s: float, g: float) -> list[float]:
    widths = [g] + [s, g] * rooms
    edges = [-g]
    for w in widths:
        edges.append(edges[-1] + w)
    return edges


def py_wall_rects(walls: np.ndarray, s: float, g: float) -> list[tuple[float, float, float, float]]:
    n = walls.shape[0]
    e = py_edges((n - 1) // 2, s, g)
    return [(e[c], e[c + 1], e[r], e[r + 1]) for r in range(n) for c in range(n) if walls[r, c]]


def py_rect_dist(x, y, rect) -> float:
    x0, x1, y0, y1 = rect
    dx = max(x0 - x, 0.0, x - x1)
    dy = max(y0 - y, 0.0, y - y1)
    return math.hypot(dx, dy)


def py_ray_segment(ox, oy, dx, dy, ax, ay, bx, by) -> float:
    """Parameter t >= 0 where o + t d meets segment ab (inf if it does not)."""
    ex, ey = bx - ax, by - ay
    den = dx * ey - dy * ex
    if abs(den) < 1e-15:
        return math.inf
    t = ((ax - ox) * ey - (ay - oy) * ex) / den
    u = ((ax - ox) * dy - (ay - oy) * dx) / den
    return t if (t >= 0 and -1e-12 <= u <= 1 + 1e-12) else math.inf


def py_depth(walls, pose, target, params) -> np.ndarray:
    """Per-pixel z-depth by plain ray / segment and ray / box intersection in float64."""
    W, H = params.width, params.height
    s, g = float(params.room_size), float(params.gap_size)
    cam, wall_h, half = float(params.cam_height), float(params.wall_height), float(params.box_size) / 2
    f = (H / 2) / math.tan(float(params.fov_y) / 2)
    x, y, th = (float(v) for v in pose)
    segments = []
    for x0, x1, y0, y1 in py_wall_rects(np.asarray(walls), s, g):
        segments += [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]
    tx, ty = (float(v) for v in target)
    out = np.zeros((H, W))
    for u in range(W):
        xc = (u + 0.5 - W / 2) / f
        dx, dy = math.cos(th) - xc * math.sin(th), math.sin(th) + xc * math.cos(th)
        t_wall = min(py_ray_segment(x, y, dx, dy, *seg) for seg in segments)
        for v in range(H):
            yc = (H / 2 - v - 0.5) / f
            h = cam + t_wall * yc
            if 0 <= h <= wall_h:
                d = t_wall
            else:
                d = cam / -yc if yc < 0 else (wall_h - cam) / yc
            lo, hi = -math.inf, math.inf  # the box: slabs in x, y and height
            for o, dd, a, b in ((x, dx, tx - half, tx + half), (y, dy, ty - half, ty + half), (cam, yc, 0.0, 2 * half)):
                if abs(dd) < 1e-15:
                    if not a <= o <= b:
                        lo, hi = math.inf, -math.inf
                    continue
                t1, t2 = (a - o) / dd, (b - o) / dd
                lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
            if lo <= hi and lo > 0:
                d = min(d, lo)
            out[v, u] = d
    return out


def random_state(key, params):
    return jax.jit(lambda k: Maze3D(params.rooms, num_levels=0).initial_state(k, params))(key)


# --------------------------------------------------------------------------- rendering


@pytest.mark.parametrize("size", [3, pytest.param(8, marks=pytest.mark.slow)])
def test_depth_is_exact_against_python_ray_casting(size) -> None:
    params = small_params(size)
    render = jax.jit(lambda w, p, t: render_rgbd(w, p, t, params))
    rng = np.random.default_rng(size)
    for seed in range(3):
        state = random_state(jax.random.key(seed), params)
        poses = [np.asarray(state.pose)]
        # Also look straight at the box, so that its depth and occlusion are exercised.
        d = np.asarray(state.target) - poses[0][:2]
        poses.append(np.array([*poses[0][:2], math.atan2(d[1], d[0])], np.float32))
        poses.append(np.array([*poses[0][:2], rng.uniform(-math.pi, math.pi)], np.float32))
        for pose in poses:
            _, depth = render(state.walls, jnp.asarray(pose), state.target)
            expected = py_depth(state.walls, pose, state.target, params)
            cell = params.room_size / 10  # the planning lattice's cell is about this size
            np.testing.assert_allclose(np.asarray(depth), expected, rtol=0, atol=1e-3 * cell)


@pytest.mark.parametrize("distance", [0.6, 1.2, 2.3])
def test_wall_straight_ahead_gives_its_distance_down_the_centre_column(distance) -> None:
    params = params_for_size(3, None)  # the default 80 x 60 camera
    walls = np.ones((7, 7), bool)
    walls[1::2, 1::2] = False  # rooms only: every room is closed
    x = params.room_size - distance  # facing +x in room (0, 0), whose east wall is at x = s
    pose = jnp.array([x, 1.5, 0.0], jnp.float32)
    target = jnp.array([20.0, 20.0], jnp.float32)  # far outside, never seen
    _, depth = jax.jit(lambda p: render_rgbd(jnp.asarray(walls), p, target, params))(pose)
    depth = np.asarray(depth)
    f = (params.height / 2) / math.tan(params.fov_y / 2)
    y = (params.height / 2 - np.arange(params.height) - 0.5) / f
    sees_wall = (params.cam_height + distance * y >= 0) & (params.cam_height + distance * y <= params.wall_height)
    assert sees_wall.sum() >= params.height // 2
    # The z-depth of a wall facing the camera is its distance, in every row that sees it.
    for u in (params.width // 2 - 1, params.width // 2):
        np.testing.assert_allclose(depth[sees_wall, u], distance, atol=1e-5)
        ceiling = (params.wall_height - params.cam_height) / y[~sees_wall]
        np.testing.assert_allclose(depth[~sees_wall, u], ceiling, rtol=1e-5)


def test_rgb_is_uint8_and_places_look_different() -> None:
    params = small_params(3, width=32, height=24)
    render = jax.jit(lambda w, p, t: render_rgbd(w, p, t, params))
    state = random_state(jax.random.key(4), params)
    frames = [np.asarray(render(state.walls, state.pose.at[2].set(a), state.target)[0]) for a in np.linspace(-3, 3, 4)]
    assert all(f.dtype == np.uint8 and f.shape == (24, 32, 3) for f in frames)
    assert len({f.tobytes() for f in frames}) == 4


def _poses_of_random_mazes(size: int, params, count: int, seed: int):
    """``count`` states of random mazes, half of them turned to face their box (so that its
    depth, occlusion and shading are drawn) and half at a random heading."""
    states = jax.jit(jax.vmap(lambda k: Maze3D(size, num_levels=0).initial_state(k, params)))(
        jax.random.split(jax.random.key(seed), count))
    toward = jnp.arctan2(states.target[:, 1] - states.pose[:, 1], states.target[:, 0] - states.pose[:, 0])
    anywhere = jax.random.uniform(jax.random.key(seed + 1), (count,), minval=-math.pi, maxval=math.pi)
    heading = jnp.where(jnp.arange(count) % 2 == 0, toward, anywhere)
    return states.walls, states.pose.at[:, 2].set(heading), states.target


@pytest.mark.parametrize("size,width,height", [(3, 80, 60), (3, 37, 23), pytest.param(8, 80, 60, marks=pytest.mark.slow)])
def test_native_renderer_draws_the_xla_renderers_frames(size, width, height) -> None:
    """The CPU renderer (jaxplan/kernels/native/maze3d_render.cc) against the jnp one: the
    same depth everywhere, colours within one byte (exp's rounding), on images whose width
    is not a whole number of vectors too."""
    assert _native.enabled(), "build it: python -m jaxplan.kernels.native"
    params = small_params(size, width=width, height=height)
    walls, poses, target = _poses_of_random_mazes(size, params, 48, seed=size * 100 + width)
    draw = lambda render: jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda w, p, t: render(w, p, t, params)))(
        walls, poses, target))
    (rgb, depth), (rgb_x, depth_x) = draw(render_native), draw(render_xla)
    assert rgb.dtype == np.uint8 and rgb.shape == (48, height, width, 3) and depth.shape == (48, height, width)
    np.testing.assert_allclose(depth, depth_x, rtol=1e-6)
    diff = np.abs(rgb.astype(int) - rgb_x.astype(int))
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-3
    red = (rgb_x[..., 0] > 2 * rgb_x[..., 1].astype(int) + 20)  # the box (walls have no such red)
    assert red.any(axis=(1, 2)).sum() >= 4  # the box is drawn in some frames (in others a wall hides it)


def test_native_renderer_takes_any_batch_dimensions() -> None:
    """One frame, a batch and a batch of batches (nested vmap) give the same images."""
    params = small_params(3)
    walls, poses, target = _poses_of_random_mazes(3, params, 6, seed=5)
    one = lambda w, p, t: render_native(w, p, t, params)
    flat = jax.jit(jax.vmap(one))(walls, poses, target)
    nested = jax.jit(jax.vmap(jax.vmap(one)))(*(x.reshape((2, 3) + x.shape[1:]) for x in (walls, poses, target)))
    single = jax.jit(one)(walls[4], poses[4], target[4])
    for a, b in zip(flat, nested):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b).reshape(a.shape))
    for a, b in zip(flat, single):
        np.testing.assert_array_equal(np.asarray(a[4]), np.asarray(b))
    shared = jax.jit(jax.vmap(one, in_axes=(None, 0, None)))(walls[0], poses, target[0])  # one layout for all
    np.testing.assert_array_equal(np.asarray(shared[1][0]), np.asarray(flat[1][0]))


def test_render_rgbd_calls_the_native_renderer_on_cpu_only() -> None:
    """Lowered for CPU, the environment's renderer is the native call; traced with the
    native forms turned off (JAXPLAN_NATIVE=0) or lowered for CUDA (jax.export, no GPU
    needed) it is the jnp renderer."""
    params = small_params(3)
    walls, poses, target = _poses_of_random_mazes(3, params, 1, seed=2)
    render = lambda: jax.jit(lambda w, p, t: render_rgbd(w, p, t, params))
    args = (walls[0], poses[0], target[0])
    assert _native.MAZE3D_RENDER_TARGET in render().lower(*args).as_text()
    allow = [jax.export.DisabledSafetyCheck.custom_call(_native.MAZE3D_RENDER_TARGET)]
    assert _native.MAZE3D_RENDER_TARGET not in jax.export.export(render(), platforms=["cuda"])(*args).mlir_module()
    assert _native.MAZE3D_RENDER_TARGET in jax.export.export(render(), platforms=["cpu"], disabled_checks=allow)(
        *args).mlir_module()
    with _native.turned_off():
        assert _native.MAZE3D_RENDER_TARGET not in render().lower(*args).as_text()
    assert _native.MAZE3D_RENDER_TARGET in render().lower(*args).as_text()  # on again after the block


# --------------------------------------------------------------------------- geometry and lattice


@pytest.mark.parametrize("size", [3, 8])
@pytest.mark.slow
def test_free_space_lattice_agrees_with_the_walls(size) -> None:
    params = small_params(size)
    lattice = planning_grid(params)
    assert lattice.size == {3: 30, 8: 80}[size] and lattice.orientations == 8
    state = random_state(jax.random.key(7), params)
    walls = np.asarray(state.walls)
    rects = py_wall_rects(walls, params.room_size, params.gap_size)
    c = lattice.cell
    free = np.asarray(lattice.free_space(state.walls))
    trav = np.asarray(lattice.traversable(state.walls, state.target))
    tx, ty = (float(v) for v in state.target)
    h = params.box_size / 2
    R = np.array(rects + [(tx - h, tx + h, ty - h, ty + h)])  # walls, then the box
    lo = np.arange(lattice.size) * c
    x0, y0 = lo[None, :, None], lo[:, None, None]  # (Ny, Nx, rect)
    overlaps = (R[:, 0] < x0 + c) & (R[:, 1] > x0) & (R[:, 2] < y0 + c) & (R[:, 3] > y0)
    np.testing.assert_array_equal(free, ~overlaps[..., :-1].any(axis=-1))
    cx, cy = x0 + c / 2, y0 + c / 2
    gap = np.hypot(np.maximum(np.maximum(R[:, 0] - cx, cx - R[:, 1]), 0), np.maximum(np.maximum(R[:, 2] - cy, cy - R[:, 3]), 0))
    clear = gap.min(axis=-1)
    decided = np.abs(clear - params.agent_radius) > 1e-4  # float32 vs float64 at the boundary
    np.testing.assert_array_equal(trav[decided], (clear >= params.agent_radius)[decided])
    assert free.sum() > trav.sum() > 0
    # Poses map to the cell that contains them and to the nearest orientation.
    pose = jnp.array([3 * c + 0.01, 5 * c + 0.02, math.pi / 2 - 3 * math.pi / 4 + 0.1], jnp.float32)
    np.testing.assert_array_equal(np.asarray(lattice.state_of(pose)), [3, 5, 3])


def _rollout_fn(params, steps: int):
    env = Maze3D(params.rooms, num_levels=0)

    def run(key, actions):
        state = env.initial_state(key, params)

        def body(st, xs):
            k, a = xs
            st, *_ = env.transition(k, st, a, params)
            return st, st.pose

        _, poses = jax.lax.scan(body, state, (jax.random.split(jax.random.fold_in(key, 1), steps), actions))
        return state, poses

    return jax.jit(run)


_NOISY = small_params(3, forward_noise=0.3, turn_noise=0.3)  # noise far above the default
_NOISY_ROLLOUT = _rollout_fn(_NOISY, 40)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), actions=st.lists(st.integers(0, 3), min_size=40, max_size=40))
def test_the_agent_never_ends_a_step_inside_a_wall(seed, actions) -> None:
    state, poses = _NOISY_ROLLOUT(jax.random.key(seed), jnp.asarray(actions, jnp.int32))
    rects = py_wall_rects(np.asarray(state.walls), _NOISY.room_size, _NOISY.gap_size)
    tx, ty = (float(v) for v in state.target)
    h = _NOISY.box_size / 2
    for x, y, _ in np.asarray(poses, np.float64):
        clearance = min(min(py_rect_dist(x, y, r) for r in rects), py_rect_dist(x, y, (tx - h, tx + h, ty - h, ty + h)))
        assert clearance >= _NOISY.agent_radius - 1e-5, (x, y, clearance)


def test_noise_free_steps_move_the_stated_distance() -> None:
    params = small_params(3, forward_noise=0.0, turn_noise=0.0)
    env = Maze3D(3, num_levels=0)
    step = jax.jit(lambda k, s, a: env.transition(k, s, a, params)[0])
    state = random_state(jax.random.key(3), params)
    centre = np.array([params.room_size / 2, params.room_size / 2], np.float32)  # room (0, 0)
    for theta in np.linspace(-3.1, 3.1, 7):
        s0 = state.replace(pose=jnp.array([*centre, theta], jnp.float32), target=jnp.array([20.0, 20.0]))
        heading = np.array([math.cos(theta), math.sin(theta)])
        for action, sign in ((FORWARD, 1.0), (BACKWARD, -1.0)):
            pose = np.asarray(step(jax.random.key(0), s0, action).pose)
            np.testing.assert_allclose(pose[:2] - centre, sign * params.forward_step * heading, atol=1e-5)
            assert pose[2] == pytest.approx(theta, abs=1e-6)
        for action, sign in ((TURN_RIGHT, 1.0), (TURN_LEFT, -1.0)):
            pose = np.asarray(step(jax.random.key(0), s0, action).pose)
            np.testing.assert_allclose(pose[:2], centre, atol=0)
            turned = (theta + sign * params.turn_step + math.pi) % (2 * math.pi) - math.pi
            assert pose[2] == pytest.approx(turned, abs=1e-5)


def test_done_succeeds_only_near_the_target_and_success_on_near_ends_the_episode() -> None:
    env = Maze3D(3, num_levels=0)
    for near_mode in (False, True):
        params = small_params(3, success_on_near=near_mode, forward_noise=0.0, turn_noise=0.0)
        step = jax.jit(lambda k, s, a: env.transition(k, s, a, params))
        state = random_state(jax.random.key(5), params)
        far = state  # start and target lie in different rooms: farther than success_radius
        _, reward, terminated, _, info = step(jax.random.key(0), far, DONE)
        assert bool(terminated) and float(reward) == 0.0 and not bool(info["success"])
        beside = state.target + jnp.array([params.box_size / 2 + params.agent_radius + 0.05, 0.0])
        # One forward step (pi = facing -x) from 0.7 behind a pose near the box.
        behind = state.replace(pose=jnp.array([beside[0] + params.forward_step, beside[1], math.pi], jnp.float32))
        _, reward, terminated, _, info = step(jax.random.key(0), behind, FORWARD)
        assert bool(terminated) == near_mode and bool(info["success"]) == near_mode
        near_state = state.replace(pose=jnp.array([beside[0], beside[1], 0.0], jnp.float32))
        _, reward, terminated, _, info = step(jax.random.key(0), near_state, DONE)
        assert bool(terminated) and float(reward) == 1.0 and bool(info["success"])


# --------------------------------------------------------------------------- oracle and expert


def py_lattice_dijkstra(walls, target, params, near_margin, near_cost):
    """Dijkstra over the lattice of envs.maze3d_lattice's docstring, written from scratch:
    returns (distance to the goal per state) as a dict."""
    s, g = params.room_size, params.gap_size
    rects = py_wall_rects(np.asarray(walls), s, g)
    E = params.rooms * (s + g) - g
    N = params.lattice_size
    c = E / N
    r = params.agent_radius
    tx, ty = (float(v) for v in target)
    h = params.box_size / 2
    box = (tx - h, tx + h, ty - h, ty + h)
    wall_clear = np.zeros((N, N))
    box_clear = np.zeros((N, N))
    for i in range(N):
        for j in range(N):
            cx, cy = (j + 0.5) * c, (i + 0.5) * c
            wall_clear[i, j] = min(py_rect_dist(cx, cy, q) for q in rects)
            box_clear[i, j] = py_rect_dist(cx, cy, box)
    trav = (wall_clear >= r) & (box_clear >= r)
    occ = (wall_clear >= r - c / math.sqrt(2)) & (box_clear >= r - c / math.sqrt(2))
    near = wall_clear < r + near_margin
    centres_d = np.array([[math.hypot((j + 0.5) * c - tx, (i + 0.5) * c - ty) for j in range(N)] for i in range(N)])
    goal = trav & (centres_d <= params.success_radius - c / math.sqrt(2))
    dirs = grid.MOVES[:8]
    k_long = [max(1, round(params.forward_step / (c * math.hypot(*d)))) for d in dirs]

    def successors(o, i, j):  # forward edges leaving (o, i, j), and turns
        if not occ[i, j]:
            return
        for k in {k_long[o], max(1, k_long[o] - 1)}:
            cells = [(i + dirs[o][0] * m, j + dirs[o][1] * m) for m in range(1, k + 1)]
            if all(0 <= a < N and 0 <= b < N and trav[a, b] for a, b in cells):
                a, b = cells[-1]
                yield (o, a, b), 1.0 + near_cost * near[a, b]
        yield ((o - 1) % 8, i, j), 1.0
        yield ((o + 1) % 8, i, j), 1.0

    # Reverse graph, then Dijkstra from every goal state.
    reverse: dict = {}
    for o in range(8):
        for i in range(N):
            for j in range(N):
                for nxt, w in successors(o, i, j):
                    reverse.setdefault(nxt, []).append(((o, i, j), w))
    dist = {(o, i, j): 0.0 for o in range(8) for i, j in zip(*np.nonzero(goal))}
    heap = [(0.0, sv) for sv in dist]
    heapq.heapify(heap)
    while heap:
        d, sv = heapq.heappop(heap)
        if d > dist.get(sv, math.inf):
            continue
        for prev, w in reverse.get(sv, ()):
            if d + w < dist.get(prev, math.inf):
                dist[prev] = d + w
                heapq.heappush(heap, (d + w, prev))
    return dist


def test_lattice_oracle_equals_an_independent_dijkstra() -> None:
    params = small_params(3)
    lattice = planning_grid(params)
    state = random_state(jax.random.key(11), params)
    D = np.asarray(lattice_distances(lattice, state.walls, state.target, 0.35, 1.0))
    dist = py_lattice_dijkstra(state.walls, state.target, params, 0.35, 1.0)
    expected = np.full(D.shape, np.inf)
    for (o, i, j), d in dist.items():
        expected[o, i, j] = d
    np.testing.assert_array_equal(np.isfinite(D), np.isfinite(expected))
    np.testing.assert_allclose(D[np.isfinite(D)], expected[np.isfinite(expected)], atol=1e-4)
    assert np.isfinite(D).sum() > 8 * 100  # most of the maze reaches the goal


@pytest.mark.slow  # make test: the lattice oracle against Dijkstra, and the calvin-3d smoke trains on the expert's data
def test_expert_reaches_the_target_with_the_lattice_optimal_cost() -> None:
    params = small_params(3)
    data = make_dataset(0, 8, size=3, batch_size=8, **SMALL)
    assert data.success.all(), data.success
    lattice = planning_grid(params)
    for n in range(2):
        dist = py_lattice_dijkstra(data.walls[n], data.target[n], params, 0.35, 1.0)
        start = tuple(int(v) for v in np.asarray(lattice.state_of(data.poses[n, 0])))
        assert data.lattice_cost[n] == pytest.approx(dist[start], abs=1e-4)
    valid = np.arange(data.actions.shape[1])[None, :] < data.lengths[:, None]
    assert np.all(data.actions[np.arange(8), data.lengths - 1] == DONE)
    assert np.all(data.actions[valid & (np.arange(data.actions.shape[1])[None, :] < data.lengths[:, None] - 1)] != DONE)
    # A trajectory's frames: as many as its steps, the first one its start view.
    rgb, depth = render_frames(data, params, 0)
    assert rgb.shape == (data.lengths[0], 12, 16, 3) and depth.shape == (data.lengths[0], 12, 16)
    first = render_rgbd(jnp.asarray(data.walls[0]), jnp.asarray(data.poses[0, 0]), jnp.asarray(data.target[0]), params)
    np.testing.assert_array_equal(rgb[0], np.asarray(first[0]))


@pytest.mark.slow
def test_expert_reaches_the_target_in_8x8_mazes() -> None:
    data = make_dataset(1, 16, size=8, batch_size=16, **SMALL)
    assert data.success.all(), data.success


@pytest.mark.slow
def test_dataset_cache_is_keyed_by_what_changes_the_data(tmp_path) -> None:
    # batch_size 8 pads to the chunk size of the expert test: the same compiled program.
    a = load_or_make_dataset(3, 2, size=3, cache_dir=tmp_path, batch_size=8, **SMALL)
    files = sorted(tmp_path.glob("maze3d_3x3_*.npz"))
    assert len(files) == 1
    again = load_or_make_dataset(3, 2, size=3, cache_dir=tmp_path, batch_size=8, **SMALL)
    np.testing.assert_array_equal(a.poses, again.poses)
    assert sorted(tmp_path.glob("*.npz")) == files  # read back, not regenerated
    base = dict(seed=3, num_trajectories=2, size=3, frames=False, max_len=300, near_margin=0.35, near_cost=1.0)
    from envs.maze3d_expert import _cache_params

    key = _cache_params(**{k: v for k, v in base.items()}, overrides=SMALL)
    noisier = _cache_params(**{k: v for k, v in base.items()}, overrides={**SMALL, "forward_noise": 0.1})
    assert dataset_cache_path(tmp_path, **key) == files[0]
    assert dataset_cache_path(tmp_path, **noisier) != files[0]


# --------------------------------------------------------------------------- API


@pytest.mark.parametrize("size", [3, pytest.param(8, marks=pytest.mark.slow)])
def test_make_and_check_env(size) -> None:
    env, params = registry.make("Maze3D-v0", size=size, num_levels=4, **SMALL)
    assert isinstance(env, Maze3D) and params.rooms == size
    assert params.max_steps == {3: 300, 8: 1000}[size] and params.lattice_size == {3: 30, 8: 80}[size]
    assert params.walls.shape == (4, 2 * size + 1, 2 * size + 1)
    testing.check_env(env, params, num_steps=12, batch=3, check_render=True)


@pytest.mark.parametrize("size", [3, 8])
@pytest.mark.slow
def test_default_make_works_with_the_default_camera(size) -> None:
    env, params = registry.make("Maze3D-v0", size=size)
    assert (params.width, params.height, params.rooms) == (80, 60, size)
    assert params.walls.shape[0] == 1024
    obs, _ = jax.jit(env.reset)(jax.random.key(0), params)
    assert obs["rgb"].shape == (60, 80, 3) and obs["depth"].shape == (60, 80) and obs["pose"].shape == (3,)


@pytest.mark.slow
def test_gymnasium_checker_passes() -> None:
    env = gymnasium.make("jaxplan/Maze3D-v0", num_levels=4, render_mode="rgb_array", **SMALL)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gymnasium_check_env(env.unwrapped)
    assert not [str(w.message) for w in caught]
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3
    env.close()


@pytest.mark.slow  # make test: check_env's determinism check
def test_same_seed_same_frames() -> None:
    env, params = registry.make("Maze3D-v0", num_levels=4, **SMALL)
    run = jax.jit(lambda k: _frames(env, params, k))
    a, b, c = run(jax.random.key(9)), run(jax.random.key(9)), run(jax.random.key(10))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a["rgb"], c["rgb"])


def _frames(env, params, key):
    obs, state = env.reset(key, params)
    keys = jax.random.split(key, 6)

    def body(st, k):
        obs, st, *_ = env.step(k, st, jax.random.randint(k, (), 0, 4), params)
        return st, obs

    _, seq = jax.lax.scan(body, state, keys)
    return seq


def test_fresh_mazes_without_a_level_bank_are_perfect_mazes() -> None:
    params = small_params(3)
    state = random_state(jax.random.key(2), params)
    assert int(state.level) == -1
    expected = wilson_maze(jax.random.split(jax.random.key(2), 5)[0], 3, 3)
    np.testing.assert_array_equal(np.asarray(state.walls), np.asarray(expected))
