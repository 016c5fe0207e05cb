"""Lattice PointNet and the CNN backbone (jaxplan/planners/lpn.py): projection against plain
numpy and the renderer, pooling against a Python loop, the trajectory and the rollout paths,
gradients, determinism."""

from __future__ import annotations

import math
from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.maze3d import Maze3D, params_for_size
from envs.maze3d_lattice import planning_grid
from jaxplan.errors import ConfigError
from jaxplan.planners import lpn

SMALL = dict(width=32, height=24)
PARAMS = params_for_size(3, None, lattice_size=10, **SMALL)  # a coarse lattice keeps the nets small
LATTICE = planning_grid(PARAMS)
Z = 3
T = 5
TINY_LPN = dict(image_channels=(8, 8), map_channels=(8, 4), group_norm=True, dropout=0.1)
TINY_CNN = dict(encoder_channels=(8, 8), hidden=16, decoder_channels=(8, 4), dropout=0.1)


# One compiled program each instead of op-by-op dispatch (the params are a pytree argument).
pixel_points = jax.jit(lpn.pixel_points, static_argnames="stride")
point_cells = jax.jit(lpn.point_cells, static_argnums=(1, 2, 3))


def key(n: int) -> jax.Array:
    """An rbg key: XLA's RngBitGenerator compiles several times faster on CPU than threefry
    (flax derives every parameter's and dropout mask's key from it), and nothing here
    depends on which generator it is."""
    return jax.random.key(n, impl="rbg")


def np_camera(params):
    """(x_u (W,), y_v (H,)) in float64 from f = (H / 2) / tan(fov_y / 2) (envs.maze3d_render)."""
    W, H = params.width, params.height
    f = (H / 2) / math.tan(float(params.fov_y) / 2)
    return (np.arange(W) + 0.5 - W / 2) / f, (H / 2 - np.arange(H) - 0.5) / f


def np_points(depth, pose, params):
    """World points (H, W, 3) of every pixel: c + d (F + x_u R + y_v U), in float64."""
    xu, yv = np_camera(params)
    x, y, th = (float(v) for v in pose)
    d = np.asarray(depth, np.float64)
    F, R = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
    px = x + d * (F[0] + xu[None, :] * R[0])
    py = y + d * (F[1] + xu[None, :] * R[1])
    pz = float(params.cam_height) + d * yv[:, None]
    return np.stack([px, py, pz], axis=-1)


def np_cells(points, lattice, bins, max_height, tol=lpn.DEFAULT_TOLERANCE):
    """(h, i, j) and validity of points by floor(coordinate / cell size), in numpy."""
    N, c, b = lattice.size, lattice.cell, max_height / bins
    p = np.asarray(points, np.float64)
    q = np.stack([p[..., 2] / b, p[..., 1] / c, p[..., 0] / c], axis=-1)  # h, i, j units
    limits = np.array([bins, N, N])
    with np.errstate(invalid="ignore"):
        valid = np.all(np.isfinite(q), axis=-1) & np.all((q >= -tol) & (q <= limits + tol), axis=-1)
    hij = np.clip(np.floor(np.where(np.isfinite(q), q, 0)), 0, limits - 1).astype(int)
    return hij, valid


def random_frames(seed: int, n: int = T, params=PARAMS):
    """(rgb (n, H, W, 3) uint8, depth (n, H, W), poses (n, 3)): random frames at random poses."""
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (n, params.height, params.width, 3)).astype(np.uint8)
    depth = rng.uniform(0.3, 6.0, (n, params.height, params.width)).astype(np.float32)
    xy = rng.uniform(0.5, float(params.extent) - 0.5, (n, 2))
    theta = rng.uniform(-math.pi, math.pi, (n, 1))
    poses = np.concatenate([xy, theta], axis=-1).astype(np.float32)
    return jnp.asarray(rgb), jnp.asarray(depth), jnp.asarray(poses)


# --------------------------------------------------------------------------- projection


@pytest.mark.parametrize("theta", [0.0, math.pi / 2])
def test_points_of_a_wall_facing_the_camera(theta) -> None:
    """A constant depth d is a wall facing the camera: along +x every point has x = cam_x + d,
    along +y y = cam_y + d; heights are cam_height + d y_v over the vertical field of view;
    the stride samples the block centres; cells are floor(coordinate / cell)."""
    d, cx, cy = 2.0, 3.1, 4.2
    depth = jnp.full((PARAMS.height, PARAMS.width), d)
    pose = jnp.array([cx, cy, theta])
    pts = np.asarray(pixel_points(depth, pose, PARAMS))
    xu, yv = np_camera(PARAMS)
    along, across = (0, 1) if theta == 0.0 else (1, 0)
    sign = 1.0 if theta == 0.0 else -1.0  # the camera's right is +y facing +x, -x facing +y
    np.testing.assert_allclose(pts[..., along], (cx, cy)[along] + d, atol=1e-5)
    shape = pts.shape[:2]
    np.testing.assert_allclose(pts[..., across], np.broadcast_to((cx, cy)[across] + sign * d * xu[None, :], shape), atol=1e-5)
    np.testing.assert_allclose(pts[..., 2], np.broadcast_to(float(PARAMS.cam_height) + d * yv[:, None], shape), atol=1e-5)
    # The image spans the vertical field of view: top and bottom pixel centres are half a
    # pixel inside the edges of the frustum.
    half = math.tan(float(PARAMS.fov_y) / 2) * (1 - 1 / PARAMS.height)
    assert pts[..., 2].max() == pytest.approx(float(PARAMS.cam_height) + d * half, abs=1e-5)
    assert pts[..., 2].min() == pytest.approx(float(PARAMS.cam_height) - d * half, abs=1e-5)

    strided = np.asarray(pixel_points(depth, pose, PARAMS, stride=4))
    assert strided.shape == (PARAMS.height // 4, PARAMS.width // 4, 3)
    np.testing.assert_allclose(strided, pts[2::4, 2::4], atol=1e-6)

    cells, valid = point_cells(jnp.asarray(pts), LATTICE, Z, float(PARAMS.wall_height))
    hij, np_valid = np_cells(pts, LATTICE, Z, float(PARAMS.wall_height))
    N = LATTICE.size
    assert np.array_equal(np.asarray(valid), np_valid)
    assert np_valid.mean() > 0.5  # the wall is inside the maze, most of its points too
    np.testing.assert_array_equal(np.asarray(cells)[np_valid], (hij[..., 0] * N * N + hij[..., 1] * N + hij[..., 2])[np_valid])


def test_points_at_any_pose_match_numpy() -> None:
    rgb, depth, poses = random_frames(3, n=2)
    for k in range(2):
        got = np.asarray(pixel_points(depth[k], poses[k], PARAMS))
        np.testing.assert_allclose(got, np_points(depth[k], poses[k], PARAMS), atol=1e-4)


def test_point_cells_edges_and_invalid_points() -> None:
    """Faces on the lattice's edges (x = 0, x = N c, z = 0, z = max_height) are kept in the
    edge cells; points outside the box or not finite are invalid."""
    N, c, top = LATTICE.size, LATTICE.cell, float(PARAMS.wall_height)
    E = N * c
    pts = np.array([
        [0.0, 1.0, 0.0], [E, 1.0, 1.0], [1.0, E, top], [E - 1e-7, E + 1e-7, 1.0],  # on the edges
        [-0.5 * c, 1.0, 1.0], [1.0, E + 0.5 * c, 1.0], [1.0, 1.0, -0.2], [1.0, 1.0, top + 0.2],  # outside
        [np.nan, 1.0, 1.0], [1.0, np.inf, 1.0],  # not finite
        [2.5 * c, 7.5 * c, 0.5 * top],  # inside: column 2, row 7, middle bin
    ], np.float32)
    cells, valid = point_cells(jnp.asarray(pts), LATTICE, Z, top)
    cells, valid = np.asarray(cells), np.asarray(valid)
    assert valid.tolist() == [True] * 4 + [False] * 6 + [True]
    hij, np_valid = np_cells(pts, LATTICE, Z, top)
    assert np.array_equal(valid, np_valid)
    np.testing.assert_array_equal(cells[valid], (hij[:, 0] * N * N + hij[:, 1] * N + hij[:, 2])[valid])
    assert cells[1] % N == N - 1 and cells[2] // (N * N) == Z - 1  # x = E: last column; ceiling: top bin
    assert cells[-1] == (1 * N + 7) * N + 2


@pytest.mark.slow
def test_points_of_rendered_walls_lie_in_wall_cells() -> None:
    """Frames of real mazes: points of pixels that see a wall (not floor, ceiling or box) lie
    in lattice cells that are not free space (or just outside the lattice: the border walls),
    floor points in free cells."""
    params = params_for_size(3, None, **SMALL)  # the thesis' 30 x 30 lattice
    lattice = planning_grid(params)
    env = Maze3D(3, num_levels=0)

    def frame(key):
        obs, state = env.reset(key, params)
        pts = lpn.pixel_points(obs["depth"], obs["pose"], params)
        cells, valid = lpn.point_cells(pts, lattice, Z, params.wall_height)
        return obs["depth"], pts, valid, lattice.free_space(state.walls), state.target

    depth, pts, valid, free, target = map(np.asarray, jax.jit(lambda k: jax.vmap(frame)(jax.random.split(k, 4)))(jax.random.key(0)))
    N, c, top, half = lattice.size, lattice.cell, float(params.wall_height), float(params.box_size) / 2 + 0.05
    strict, near, on_floor, kept = [], [], [], []
    for k in range(len(depth)):
        wall = np.pad(~free[k], 1, constant_values=True)  # outside the lattice: border wall
        wall_or_next = np.zeros_like(wall)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                wall_or_next |= np.roll(wall, (di, dj), axis=(0, 1))
        p, d, ok = pts[k].reshape(-1, 3), depth[k].reshape(-1), valid[k].reshape(-1)
        box = (np.abs(p[:, 0] - target[k, 0]) <= half) & (np.abs(p[:, 1] - target[k, 1]) <= half)
        sees_wall = np.isfinite(d) & (p[:, 2] > 0.1) & (p[:, 2] < top - 0.1) & ~box
        j = np.clip(np.floor(p[sees_wall, 0] / c), -1, N).astype(int) + 1
        i = np.clip(np.floor(p[sees_wall, 1] / c), -1, N).astype(int) + 1
        strict.append(wall[i, j])
        near.append(wall_or_next[i, j])
        kept.append(ok[sees_wall])
        floor = np.isfinite(d) & (p[:, 2] < 0.05) & ~box
        j = np.clip(np.floor(p[floor, 0] / c), 0, N - 1).astype(int)
        i = np.clip(np.floor(p[floor, 1] / c), 0, N - 1).astype(int)
        on_floor.append(free[k][i, j])
    strict, near, on_floor, kept = map(np.concatenate, (strict, near, on_floor, kept))
    assert len(strict) > 1000 and len(on_floor) > 50
    assert near.mean() > 0.95
    assert strict.mean() > 0.9
    assert on_floor.mean() > 0.9
    assert kept.mean() > 0.99  # border walls' faces on the lattice's edge are kept


# --------------------------------------------------------------------------- pooling


@pytest.mark.parametrize("window", [None, 2, 10])
def test_pooling_matches_a_python_loop(window) -> None:
    rng = np.random.default_rng(0 if window is None else window)
    Tn, P, C, M = 6, 30, 3, 12
    feats = rng.normal(size=(Tn, P, C)).astype(np.float32)
    cells = rng.integers(0, M, size=(Tn, P))
    ok = rng.random((Tn, P)) < 0.8
    frames = np.array([True, True, False, True, True, False])
    feats[2] = np.nan  # a masked (padding) frame contributes nothing, whatever it holds
    sums, counts = jax.vmap(lambda f, c, o: lpn.frame_sums(f, c, o, M))(jnp.asarray(feats), jnp.asarray(cells), jnp.asarray(ok))
    means, total = map(np.asarray, lpn.cumulative_maps(sums, counts, jnp.asarray(frames), window))
    assert means.shape == (Tn, M, C) and total.shape == (Tn, M)
    for t in range(Tn):
        first = 0 if window is None else max(0, t - window + 1)
        pooled = defaultdict(list)
        for s in range(first, t + 1):
            if not frames[s]:
                continue
            for p in range(P):
                if ok[s, p]:
                    pooled[int(cells[s, p])].append(feats[s, p])
        for m in range(M):
            assert total[t, m] == len(pooled[m])
            want = np.mean(pooled[m], axis=0) if pooled[m] else np.zeros(C)
            np.testing.assert_allclose(means[t, m], want, rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------- LPN


@pytest.fixture(scope="module")
def lpn_setup():
    model = lpn.lpn_for(PARAMS, **TINY_LPN)
    rgb, depth, poses = random_frames(1)
    valid = jnp.array([True, True, False, True, True])
    variables = jax.jit(model.init)(key(7), rgb, depth, poses, valid)
    forward = jax.jit(lambda v, rgb, depth, poses, valid: model.apply(v, rgb, depth, poses, valid))
    step = jax.jit(lambda v, memory, rgb, depth, pose, ok: model.apply(v, memory, rgb, depth, pose, ok, method=lpn.LPN.step))

    def loss(v, rng, rgb, depth, poses, valid, w):
        maps = model.apply(v, rgb, depth, poses, valid, deterministic=False, rngs={"dropout": rng})
        return jnp.sum(w * maps[..., : model.map_channels[-1]] ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss))

    def pool_frames(m, rgb, depth, poses, ok):
        features, cells, points_ok = m.frame_points(rgb, depth, poses)
        return m.decode(*lpn.frame_sums(features, cells, points_ok & ok[:, None], m.num_cells))

    pool = jax.jit(lambda v, *frames: model.apply(v, *frames, method=pool_frames))
    return dict(model=model, frames=(rgb, depth, poses, valid), variables=variables, forward=forward,
                step=step, value_and_grad=value_and_grad, init=jax.jit(model.init), pool=pool)


def test_lpn_shapes_and_observed_channels(lpn_setup) -> None:
    """Maps (T, N, N, out + Z); the last Z channels are 1 exactly where some point of a valid
    frame t' <= t fell in cell (h, i, j) (numpy projection), so the map is the lattice's
    (row i along y, column j along x)."""
    model, (rgb, depth, poses, valid) = lpn_setup["model"], lpn_setup["frames"]
    maps = np.asarray(lpn_setup["forward"](lpn_setup["variables"], rgb, depth, poses, valid))
    N, out = LATTICE.size, model.map_channels[-1]
    assert maps.shape == (T, N, N, out + Z) and model.out_channels == out + Z
    assert np.all(np.isfinite(maps))
    seen = np.zeros((Z, N, N), bool)
    for t in range(T):
        if bool(valid[t]):
            pts = np_points(depth[t], poses[t], PARAMS)[2::4, 2::4]
            hij, ok = np_cells(pts, LATTICE, Z, float(PARAMS.wall_height))
            h, i, j = hij[ok].T
            seen[h, i, j] = True
        np.testing.assert_array_equal(maps[t, ..., out:], seen.transpose(1, 2, 0).astype(np.float32))
    assert 0 < seen.mean() < 1


def test_lpn_trajectory_and_rollout_agree(lpn_setup) -> None:
    """Running sums (sum_{t-1} + e'_t, n_{t-1} + n'_t) decode to the trajectory's maps; an
    invalid frame changes nothing; a later frame does not change earlier maps."""
    model, (rgb, depth, poses, valid), v = lpn_setup["model"], lpn_setup["frames"], lpn_setup["variables"]
    maps = np.asarray(lpn_setup["forward"](v, rgb, depth, poses, valid))
    memory = lpn.empty_memory(model)
    for t in range(T):
        memory, m = lpn_setup["step"](v, memory, rgb[t], depth[t], poses[t], valid[t])
        np.testing.assert_allclose(np.asarray(m), maps[t], rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(maps[2], maps[1])  # frame 2 is invalid
    # Pooling the points of several frames in one frame_sums call (a training sample's past
    # frames) gives the same map.
    pooled = lpn_setup["pool"](v, rgb[:4], depth[:4], poses[:4], valid[:4])
    np.testing.assert_allclose(np.asarray(pooled), maps[3], rtol=1e-4, atol=1e-5)
    assert not np.allclose(maps[3], maps[1])
    changed = lpn_setup["forward"](v, rgb.at[3].set(255 - rgb[3]), depth, poses, valid)
    np.testing.assert_array_equal(np.asarray(changed[:3]), maps[:3])
    assert not np.allclose(np.asarray(changed[3]), maps[3])


def test_lpn_gradients_and_determinism(lpn_setup) -> None:
    """d loss / d kernels is finite and nonzero through the pooling; the same keys give the
    same parameters and outputs, other dropout keys other outputs."""
    (rgb, depth, poses, valid), v = lpn_setup["frames"], lpn_setup["variables"]
    w = jnp.asarray(np.random.default_rng(5).normal(size=(LATTICE.size, LATTICE.size, 1)), jnp.float32)
    run = lambda v, k: lpn_setup["value_and_grad"](v, key(k), rgb, depth, poses, valid, w)
    loss, grads = run(v, 0)
    for part in ("image_encoder", "map_encoder"):
        g = np.asarray(grads["params"][part]["conv_0"]["kernel"])
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 0, part
    again = lpn_setup["init"](key(7), rgb, depth, poses, valid)
    assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: bool(jnp.array_equal(a, b)), v, again)))
    other = lpn_setup["init"](key(8), rgb, depth, poses, valid)
    assert not np.array_equal(other["params"]["image_encoder"]["conv_0"]["kernel"], v["params"]["image_encoder"]["conv_0"]["kernel"])
    loss2, grads2 = run(again, 0)
    assert float(loss2) == float(loss)
    assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: bool(jnp.array_equal(a, b)), grads, grads2)))
    assert float(run(v, 1)[0]) != float(loss)  # dropout is on in training


def test_lpn_rejects_a_stride_other_than_the_encoders() -> None:
    rgb, depth, poses = random_frames(0, n=1)
    with pytest.raises(ConfigError):
        lpn.lpn_for(PARAMS, stride=2, **TINY_LPN).init(key(0), rgb, depth, poses)
    with pytest.raises(ConfigError):
        lpn.lpn_for(params_for_size(3, None, width=30, height=24), **TINY_LPN).init(key(0), rgb, depth, poses)


@pytest.mark.parametrize("size", [3, 8])
def test_default_backbones_have_the_thesis_shapes(size) -> None:
    """Traced only (jax.eval_shape, nothing compiled): at 80 x 60 frames on the thesis'
    lattices (30 x 30, 80 x 80) the LPN gives 40 learnt channels plus Z observed ones, from
    80-channel embeddings; with depth_input the image encoder takes 4 channels; the CNN
    backbone gives 20."""
    params = params_for_size(size)
    N = planning_grid(params).size
    frames = [jax.ShapeDtypeStruct((2, 60, 80, 3), jnp.uint8), jax.ShapeDtypeStruct((2, 60, 80), jnp.float32),
              jax.ShapeDtypeStruct((2, 3), jnp.float32)]
    for model, channels in [(lpn.lpn_for(params), 40 + Z), (lpn.cnn_backbone_for(params), 20)]:
        variables = jax.eval_shape(model.init, key(0), *frames)
        assert jax.eval_shape(model.apply, variables, *frames).shape == (2, N, N, channels)
    variables = jax.eval_shape(lpn.lpn_for(params).init, key(0), *frames)
    assert lpn.empty_memory(lpn.lpn_for(params))[0].shape == (Z * N * N, 80)
    assert lpn.empty_memory(lpn.cnn_backbone_for(params))[0].shape == (N * N, 20)
    assert variables["params"]["image_encoder"]["conv_0"]["kernel"].shape == (3, 3, 3, 80)
    variables = jax.eval_shape(lpn.lpn_for(params, depth_input=True).init, key(0), *frames)
    assert variables["params"]["image_encoder"]["conv_0"]["kernel"].shape == (3, 3, 4, 80)


# --------------------------------------------------------------------------- CNN backbone


def test_cnn_backbone_maps_rollout_and_gradients() -> None:
    """The control backbone: maps (T, N, N, C); the mean of the per-frame maps over valid
    frames t' <= t, equal on the rollout path; gradients reach the encoder."""
    model = lpn.cnn_backbone_for(PARAMS, **TINY_CNN)
    rgb, depth, poses = random_frames(2)
    valid = jnp.array([True, False, True, True, True])
    v = jax.jit(model.init)(key(0), rgb, depth, poses, valid)
    maps = np.asarray(jax.jit(model.apply)(v, rgb, depth, poses, valid))
    N = LATTICE.size
    assert maps.shape == (T, N, N, model.out_channels) and np.all(np.isfinite(maps))
    step = jax.jit(lambda v, memory, rgb, depth, pose, ok: model.apply(v, memory, rgb, depth, pose, ok,
                                                                        method=lpn.CNNBackbone.step))
    memory = lpn.empty_memory(model)
    frame_maps = []
    for t in range(T):
        before = np.asarray(memory[0])
        memory, m = step(v, memory, rgb[t], depth[t], poses[t], valid[t])
        np.testing.assert_allclose(np.asarray(m), maps[t], rtol=1e-4, atol=1e-5)
        if bool(valid[t]):
            frame_maps.append(np.asarray(memory[0]) - before)  # this frame's decoded map
        else:
            np.testing.assert_array_equal(np.asarray(memory[0]), before)
        np.testing.assert_allclose(maps[t], np.mean(frame_maps, axis=0).reshape(maps[t].shape), rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(maps[1], maps[0])
    assert not np.allclose(maps[2], maps[0])

    def loss(v):
        out = model.apply(v, rgb, depth, poses, valid, deterministic=False, rngs={"dropout": key(1)})
        return jnp.sum(out ** 2)

    g = np.asarray(jax.jit(jax.grad(loss))(v)["params"]["encoder_conv_0"]["kernel"])
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
