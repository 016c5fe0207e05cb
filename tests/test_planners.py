"""Planner models, losses, samples and rollouts (jaxplan.planners), against independent
NumPy references written here, and CALVIN as an exact planner with hand-set parameters."""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp
from hypothesis import given, settings, strategies as st

from envs import datasets, grid
from envs.maze import wilson_maze
from envs.navigation import NavigationEnv
from jaxplan.kernels import GRID_MOVES, grid_value_iteration, moves_to_motion
from jaxplan.planners import losses as L
from jaxplan.planners.data import make_samples
from jaxplan.planners.models import CALVIN, GPPN, VIN, make_model
from jaxplan.planners.rollout import Rollout, rollout_levels, rollout_pool, success_and_spl
from jaxplan.planners.training import collision_share

# ----------------------------------------------------------------------------- references


def np_conv_same(x: np.ndarray, kernel: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Zero-padded cross-correlation, x (H, W, C), kernel (kh, kw, C, F)."""
    kh, kw = kernel.shape[:2]
    H, W = x.shape[:2]
    xp = np.pad(x, ((kh // 2, kh // 2), (kw // 2, kw // 2), (0, 0)))
    out = np.zeros((H, W, kernel.shape[-1]))
    for i in range(kh):
        for j in range(kw):
            out += xp[i : i + H, j : j + W] @ kernel[i, j]
    return out + bias


def np_neighbours(V: np.ndarray, P: np.ndarray) -> np.ndarray:
    """N[a, (o,) r, c] = sum_{(o',) d} P[a, (o, o',) d] V[(o',) r + d], zero outside (loops)."""
    k = P.shape[-1]
    h = k // 2
    if V.ndim == 2:
        A = P.shape[0]
        H, W = V.shape
        N = np.zeros((A, H, W))
        for a in range(A):
            for r in range(H):
                for c in range(W):
                    for i in range(k):
                        for j in range(k):
                            rr, cc = r + i - h, c + j - h
                            if 0 <= rr < H and 0 <= cc < W:
                                N[a, r, c] += P[a, i, j] * V[rr, cc]
        return N
    A, O = P.shape[:2]
    _, H, W = V.shape
    Vp = np.pad(V, ((0, 0), (h, h), (h, h)))
    N = np.zeros((A, O, H, W))
    for i in range(k):
        for j in range(k):
            window = Vp[:, i : i + H, j : j + W]  # (O', H, W)
            N += np.einsum("aop,phw->aohw", P[..., i, j], window)
    return N


def np_value_iteration(P, A, R, gamma, K, done):
    """Q_0 = R, V_0 = max_a R, then K backups Q = R + gamma * A * N, N_done = 0."""
    V = R.max(0)
    Q = R
    for _ in range(K):
        N = np_neighbours(V, P)
        N[done] = 0.0
        Q = R + gamma * A * N
        V = Q.max(0)
    return V, Q


def np_calvin(params, obs_map, num_actions, num_orientations, K, gamma, done):
    """CALVIN's scores from its parameters, by the thesis' equations (NumPy)."""
    p = jax.tree_util.tree_map(np.asarray, params["params"])
    h = np.maximum(np_conv_same(obs_map, p["availability_hidden"]["kernel"], p["availability_hidden"]["bias"]), 0)
    logits = np_conv_same(h, p["availability_logits"]["kernel"], p["availability_logits"]["bias"])
    H, W = obs_map.shape[:2]
    A_, O = num_actions, num_orientations
    logits = logits.reshape(H, W, A_ + 1, O).transpose(2, 3, 0, 1)
    avail = 1 / (1 + np.exp(-(logits[:A_] - logits[A_:])))
    w = p["motion_weights"] * 10.0
    flat = w.reshape(A_, -1) if O == 1 else w.reshape(A_, O, -1)
    P = np.exp(flat - flat.max(-1, keepdims=True))
    P = (P / P.sum(-1, keepdims=True)).reshape(w.shape)
    r = p["motion_reward"]
    if O == 1:
        avail = avail[:, 0]
        expected = (P * r).sum((-2, -1))[:, None, None]
    else:
        expected = (P * r).sum((-3, -2, -1))[:, :, None, None]
    softplus = np.log1p(np.exp(p["fail_reward"]))
    R = avail * expected - (1 - avail) * softplus
    return np_value_iteration(P, avail, R, gamma, K, done)


def cross_entropy_np(logits, label):
    z = logits - logits.max()
    return -(z[label] - np.log(np.exp(z).sum()))


# ----------------------------------------------------------------------------- kernel parity


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**16), K=st.just(4))
def test_kernel_matches_numpy_backup_2d_and_3d(seed, K):
    """The shared kernel computes CALVIN's backup (2D and embodied pose space)."""
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.ones(9), size=9).reshape(9, 3, 3)
    A = rng.uniform(size=(9, 6, 5))
    R = rng.normal(size=(9, 6, 5))
    V, Q = grid_value_iteration(jnp.asarray(P, jnp.float32), jnp.asarray(A, jnp.float32), jnp.asarray(R, jnp.float32),
                                0.9, iterations=K, terminal_action=8)
    Vr, Qr = np_value_iteration(P, A, R, 0.9, K, 8)
    np.testing.assert_allclose(Q, Qr, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(V, Vr, rtol=1e-4, atol=1e-4)

    P3 = rng.dirichlet(np.ones(4 * 9), size=(5, 4)).reshape(5, 4, 4, 3, 3)
    A3 = rng.uniform(size=(5, 4, 6, 5))
    R3 = rng.normal(size=(5, 4, 6, 5))
    V3, Q3 = grid_value_iteration(jnp.asarray(P3, jnp.float32), jnp.asarray(A3, jnp.float32), jnp.asarray(R3, jnp.float32),
                                  0.9, iterations=K, terminal_action=4)
    V3r, Q3r = np_value_iteration(P3, A3, R3, 0.9, K, 4)
    np.testing.assert_allclose(Q3, Q3r, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("embodied", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_calvin_scores_match_the_thesis_equations(embodied):
    """Availability threshold, softmax(10 W) motion, R(s, a), N_done = 0 and K backups."""
    A_ = grid.NUM_EMBODIED_ACTIONS if embodied else grid.NUM_ACTIONS
    O = grid.NUM_ORIENTATIONS if embodied else 1
    done = grid.EMBODIED_DONE if embodied else grid.DONE
    model = CALVIN(num_actions=A_, terminal_action=done, iterations=4, num_orientations=O, hidden=6, gamma=0.95)
    rng = np.random.default_rng(1)
    obs = rng.uniform(size=(1, 7, 6, 3)).astype(np.float32)
    params = jax.jit(model.init)(jax.random.key(3), jnp.asarray(obs))
    # Non-zero rewards (they start at zero) so every term of R is exercised.
    params = jax.tree_util.tree_map(lambda x: x, params)
    inner = dict(params["params"])
    inner["motion_reward"] = jnp.asarray(rng.normal(size=inner["motion_reward"].shape), jnp.float32)
    inner["fail_reward"] = jnp.asarray(0.7, jnp.float32)
    inner["motion_weights"] = inner["motion_weights"] * 0.1  # a soft P (10 W is near one-hot)
    params = {"params": inner}
    apply = jax.jit(model.apply)
    plan = apply(params, jnp.asarray(obs))
    Vr, Qr = np_calvin(params, obs[0].astype(np.float64), A_, O, 4, 0.95, done)
    np.testing.assert_allclose(np.asarray(plan.scores[0]), Qr, rtol=2e-4, atol=2e-4)
    np.testing.assert_allclose(np.asarray(plan.value[0]), Vr, rtol=2e-4, atol=2e-4)
    # Warm start: V_0 given instead of max_a R.
    v0 = rng.normal(size=plan.value.shape).astype(np.float32)
    warm = apply(params, jnp.asarray(obs), v0=jnp.asarray(v0), warm=jnp.array([True]))
    cold = apply(params, jnp.asarray(obs), v0=jnp.asarray(v0), warm=jnp.array([False]))
    np.testing.assert_allclose(cold.scores, plan.scores, rtol=1e-5, atol=1e-5)
    assert not np.allclose(warm.scores, plan.scores)


# ----------------------------------------------------------------------------- gradients


# 2D CALVIN learns in three smoke presets of make test, which needs its gradients.
@pytest.mark.parametrize("algorithm, embodied", [pytest.param("calvin", False, marks=pytest.mark.slow), pytest.param("calvin", True, marks=pytest.mark.slow),
                                                 pytest.param("vin", True, marks=pytest.mark.slow), ("gppn", False)])
def test_gradients_flow_through_the_planning_loop(algorithm, embodied):
    """Finite, non-zero gradients of L_Q alone reach the parameters that act only inside
    the iterations (motion kernel, VIN's value filter, GPPN's recurrent weights)."""
    model = make_model(algorithm, embodied, iterations=3, hidden=8, gppn_kernel=3)
    rng = np.random.default_rng(0)
    B, T, H, W = 3, 4, 7, 7
    maps = jnp.asarray(rng.integers(0, 2, size=(B, H, W, 3)), jnp.float32)
    pose_size = 3 if embodied else 2
    poses = np.stack([rng.integers(1, H - 1, size=(B, T)) for _ in range(pose_size)], -1)
    if embodied:
        poses[..., 0] = rng.integers(0, 8, size=(B, T))
    A_ = 5 if embodied else 9
    batch = L.Batch(maps=maps, poses=jnp.asarray(poses), actions=jnp.asarray(rng.integers(0, A_, size=(B, T))),
                    time=jnp.array([0, 2, 3]), length=jnp.array([4, 3, 4]))
    params = jax.jit(model.init)(jax.random.key(0), maps)

    def loss(p):
        return L.planner_loss(model.apply(p, maps), batch, reweighted=True, beta=0.25, done_action=A_ - 1, terms=("lq",))[0]

    grads = jax.jit(jax.grad(loss))(params)["params"]
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        assert np.all(np.isfinite(g)), path
    inner = grads[{"calvin": "motion_weights", "vin": "q_value_kernel", "gppn": "lstm_hidden"}[algorithm]]
    assert np.abs(np.asarray(inner)).max() > 1e-8
    first = {"calvin": "availability_hidden", "vin": "reward_hidden", "gppn": "embed"}[algorithm]
    assert np.abs(np.asarray(grads[first]["kernel"])).max() > 1e-8


# ----------------------------------------------------------------------------- losses


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**16), beta=st.floats(0.05, 1.0), reweighted=st.booleans())
def test_loss_matches_numpy_reference(seed, beta, reweighted):
    rng = np.random.default_rng(seed)
    B, T, A_, H, W = 4, 5, 9, 5, 5
    scores = rng.normal(size=(B, A_, H, W)).astype(np.float32)
    avail = rng.normal(size=(B, A_, H, W)).astype(np.float32)
    poses = rng.integers(0, 5, size=(B, T, 2))
    actions = rng.integers(0, A_, size=(B, T))
    length = rng.integers(1, T + 1, size=B)
    time = np.array([rng.integers(0, n) for n in length])
    from jaxplan.planners.models import Plan

    plan = Plan(scores=jnp.asarray(scores), value=jnp.zeros((B, H, W)), reward=jnp.zeros((B, H, W)),
                availability_logits=jnp.asarray(avail), motion_logits=None)
    batch = L.Batch(maps=jnp.zeros((B, H, W, 2)), poses=jnp.asarray(poses), actions=jnp.asarray(actions),
                    time=jnp.asarray(time), length=jnp.asarray(length))
    total, m = L.planner_loss(plan, batch, reweighted=reweighted, beta=beta, done_action=8)
    lq = la = 0.0
    for b in range(B):
        js = range(time[b] + 1) if reweighted else [time[b]]
        for j in js:
            w = beta ** (time[b] - j) if reweighted else 1.0
            r, c = poses[b, j]
            lq += w * cross_entropy_np(scores[b, :, r, c].astype(np.float64), actions[b, j])
            la += w * cross_entropy_np(avail[b, :, r, c].astype(np.float64), actions[b, j])
    np.testing.assert_allclose(float(m["lq"]), lq / B, rtol=1e-4)
    np.testing.assert_allclose(float(m["la"]), la / B, rtol=1e-4)
    np.testing.assert_allclose(float(total), (lq + la) / B, rtol=1e-4)


def test_motion_loss_targets_and_value():
    """L_P: the class of the observed offset (2D) or (o', offset) (embodied)."""
    poses = jnp.array([[[3, 3], [4, 4], [4, 5], [4, 5]]])
    actions = jnp.array([[1, 2, 8, 8]])
    cls, _, inside = L.motion_targets(poses, actions, done_action=8, kernel_size=3)
    assert cls[0, :3].tolist() == [8, 5, 4] and bool(inside.all())
    # Embodied: forward at o=0 moves (1, 0); turn left (o+1) stays in place; done.
    poses3 = jnp.array([[[0, 3, 3], [0, 4, 3], [1, 4, 3]]])
    actions3 = jnp.array([[grid.EMBODIED_FORWARD, grid.EMBODIED_TURN_LEFT, grid.EMBODIED_DONE]])
    cls3, orient, _ = L.motion_targets(poses3, actions3, done_action=4, kernel_size=3)
    assert cls3[0].tolist() == [0 * 9 + 2 * 3 + 1, 1 * 9 + 4, 1 * 9 + 4]
    assert orient[0].tolist() == [0, 0, 1]
    # The loss value: mean CE of the motion logits over the valid transitions.
    from jaxplan.planners.models import Plan

    logits = np.random.default_rng(0).normal(size=(9, 9)).astype(np.float32)
    plan = Plan(scores=jnp.zeros((1, 9, 6, 6)), value=jnp.zeros((1, 6, 6)), reward=jnp.zeros((1, 6, 6)),
                availability_logits=None, motion_logits=jnp.asarray(logits))
    batch = L.Batch(maps=jnp.zeros((1, 6, 6, 2)), poses=poses, actions=actions, time=jnp.array([0]), length=jnp.array([3]))
    _, m = L.planner_loss(plan, batch, reweighted=False, beta=0.25, done_action=8)
    expected = np.mean([cross_entropy_np(logits[a].astype(np.float64), c) for a, c in [(1, 8), (2, 5), (8, 4)]])
    np.testing.assert_allclose(float(m["lp"]), expected, rtol=1e-5)
    _, m = L.planner_loss(plan, batch, reweighted=False, beta=0.25, done_action=8, terms=("lq",))
    assert float(m["lp"]) == 0.0


# ----------------------------------------------------------------------------- samples


@pytest.fixture(scope="module")
def small_datasets():
    flat = datasets.make_dataset(5, 6, height_cells=3, width_cells=3, min_moves=4)
    embodied = datasets.make_dataset(5, 6, embodied=True, height_cells=3, width_cells=3, min_moves=4)
    return {"fully-observable": flat, "partially-observable": flat, "embodied": embodied}


@pytest.mark.xdist_group("small_datasets")  # one worker builds the fixture
@pytest.mark.parametrize("mode", ["fully-observable", pytest.param("partially-observable", marks=pytest.mark.slow), "embodied"])
def test_samples_are_the_environment_observations_along_the_expert_path(mode, small_datasets):
    ds = small_datasets[mode]
    env = NavigationEnv(mode)
    s = make_samples(env, ds)
    lengths = np.asarray(ds.lengths)
    assert s.num_samples == lengths.sum()
    maps = np.asarray(s.maps)
    ep, t = np.asarray(s.episode), np.asarray(s.time)
    walls = np.asarray(ds.walls)
    for n in range(len(lengths)):
        own = maps[ep == n]
        assert own.shape[0] == lengths[n] and np.array_equal(t[ep == n], np.arange(lengths[n]))
        if mode == "fully-observable":
            expected = np.stack([walls[n], np.zeros_like(walls[n])], -1).astype(np.uint8)
            expected[tuple(np.asarray(ds.target[n])) + (1,)] = 1
            assert all(np.array_equal(m, expected) for m in own)
        else:
            seen = own[..., 0] + own[..., 1]
            assert np.all(np.diff(seen.astype(int), axis=0) >= 0)  # the view only grows
            assert np.array_equal(own[..., 0] > 0, (seen > 0) & walls[n])  # seen walls are walls
            pos = np.asarray(ds.poses[n, 0, -2:])
            assert seen[0][pos[0], pos[1]] == 1 and seen[0].sum() <= 25
    bad = ds.replace(poses=np.asarray(ds.poses).copy())
    bad.poses[0, 1, -1] += 1
    with pytest.raises(ValueError):
        make_samples(env, bad)


# ----------------------------------------------------------------------------- oracle


M = 40.0  # logit scale of the hand-set availability net


def _move_units():
    """Hidden units of the hand-set availability net: per move two units
    ReLU(1 - wall(s) - wall(s + d) - wall(corner_i)) (one corner for each unit; orthogonal
    moves use one unit), a free-cell unit and a target unit. Returns the conv kernel
    (3, 3, C, U) given channel indices, and the unit indices per move."""
    units = []
    for dr, dc in grid.MOVES[: grid.NUM_MOVES]:
        dr, dc = int(dr), int(dc)
        if dr and dc:
            units.append([(0, 0), (dr, dc), (dr, 0)])
            units.append([(0, 0), (dr, dc), (0, dc)])
        else:
            units.append([(0, 0), (dr, dc)])
            units.append(None)
    return units


def oracle_params(embodied: bool, wall_channel: int, target_channel: int, channels: int):
    """CALVIN parameters for which it is exact value iteration on the true maze."""
    units = _move_units()
    U = len(units) + 2  # + free unit + target unit
    k0 = np.zeros((3, 3, channels, U), np.float32)
    b0 = np.zeros(U, np.float32)
    for u, cells in enumerate(units):
        if cells is None:
            continue
        b0[u] = 1.0
        for dr, dc in cells:
            k0[1 + dr, 1 + dc, wall_channel, u] -= 1.0
    free_u, target_u = U - 2, U - 1
    b0[free_u] = 1.0
    k0[1, 1, wall_channel, free_u] = -1.0
    k0[1, 1, target_channel, target_u] = 1.0
    A_ = grid.NUM_EMBODIED_ACTIONS if embodied else grid.NUM_ACTIONS
    O = grid.NUM_ORIENTATIONS if embodied else 1
    k1 = np.zeros((U, (A_ + 1) * O), np.float32)
    b1 = np.zeros((A_ + 1) * O, np.float32)
    ch = lambda a, o: a * O + o  # channel layout (A + 1, O)
    for o in range(O):
        moves = [(grid.EMBODIED_FORWARD, o)] if embodied else [(a, a) for a in range(grid.NUM_MOVES)]
        for a, m in moves:
            k1[2 * m, ch(a, o)] = M
            k1[2 * m + 1, ch(a, o)] = M
        if embodied:
            b1[ch(grid.EMBODIED_BACKWARD, o)] = -M
            k1[free_u, ch(grid.EMBODIED_TURN_RIGHT, o)] = M
            k1[free_u, ch(grid.EMBODIED_TURN_LEFT, o)] = M
        done = grid.EMBODIED_DONE if embodied else grid.DONE
        k1[target_u, ch(done, o)] = M
        b1[ch(A_, o)] = M / 2  # threshold
    if embodied:
        true = grid.embodied_motion_kernels()
        true[grid.EMBODIED_BACKWARD, range(O), range(O), 1, 1] = 1.0
        true[grid.EMBODIED_DONE, range(O), range(O), 1, 1] = 1.0
    else:
        true = np.array(moves_to_motion(GRID_MOVES))
        true[grid.DONE, 1, 1] = 1.0
    w = np.where(true > 0, 10.0, -10.0).astype(np.float32)  # softmax(10 w) is one-hot
    r = np.where(true > 0, -0.01, 0.0).astype(np.float32)
    done = grid.EMBODIED_DONE if embodied else grid.DONE
    r[done] = np.where(true[done] > 0, 1.0, 0.0)
    params = {
        "availability_hidden": {"kernel": k0, "bias": b0},
        "availability_logits": {"kernel": k1[None, None], "bias": b1},
        "motion_weights": w, "motion_reward": r, "fail_reward": np.float32(5.0),
    }
    return {"params": jax.tree_util.tree_map(jnp.asarray, params)}, U


@pytest.mark.slow
def test_calvin_with_true_model_reaches_the_target_from_every_start():
    """P = true moves, A = true legal moves, reward at the target: CALVIN's greedy rollouts
    (replanning each step, warm-started) succeed on every maze from every free cell."""
    env = NavigationEnv("fully-observable")
    keys = jax.random.split(jax.random.key(11), 4)
    walls = jax.vmap(lambda k: wilson_maze(k, 4, 4))(keys)  # 9x9 grids
    params, hidden = oracle_params(False, wall_channel=0, target_channel=1, channels=2)
    model = CALVIN(num_actions=9, terminal_action=8, iterations=40, hidden=hidden)
    plan_fn = lambda m, v, w: model.apply(params, m, v0=v, warm=w)
    all_walls, all_start, all_target = [], [], []
    for n, k in enumerate(jax.random.split(jax.random.key(12), 4)):
        free = np.argwhere(~np.asarray(walls[n]))
        target = free[int(jax.random.randint(k, (), 0, len(free)))]
        for s in free:
            all_walls.append(walls[n])
            all_start.append(s)
            all_target.append(target)
    levels = (jnp.stack(all_walls), jnp.asarray(np.stack(all_start), jnp.int32), jnp.asarray(np.stack(all_target), jnp.int32))
    ro = jax.jit(lambda w, s, t: rollout_levels(env, plan_fn, w, s, t))(*levels)
    assert bool(np.all(ro.success)), np.bincount(np.asarray(ro.failure))
    pooled, first = jax.jit(lambda w, s, t: rollout_pool(env, plan_fn, w, s, t, pool_size=16))(*levels)
    np.testing.assert_array_equal(pooled.success, ro.success)
    np.testing.assert_array_equal(pooled.steps, ro.steps)
    for x, y in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[0], ro))):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)  # level 0's trajectory and last plan
    # Every episode is a shortest path: steps - 1 (done) = the optimal number of moves.
    from jaxplan.planners.rollout import optimal_steps

    opt = jax.vmap(lambda w, s, t: optimal_steps(False, w, s, t))(
        jnp.stack(all_walls), jnp.asarray(np.stack(all_start)), jnp.asarray(np.stack(all_target)))
    success, spl = success_and_spl(ro, opt)
    assert float(spl.min()) > 0.99


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["partially-observable", "embodied"])
def test_rollout_pool_ends_every_episode_as_separate_rollouts_do(mode):
    """An untrained planner fails in assorted ways (illegal moves, loops, time limits); the
    pooled rollouts reproduce every episode of the one-level-per-episode rollouts."""
    env = NavigationEnv(mode)
    tasks = datasets.sample_tasks(jax.random.key(4), 12, height_cells=3, width_cells=3, min_moves=4,
                                  embodied=(mode == "embodied"))
    from jaxplan.planners.models import Plan

    shape = (5, 8, 7, 7) if mode == "embodied" else (9, 7, 7)
    field_a, field_b = jax.random.normal(jax.random.key(1), (2,) + shape)
    field_a = field_a.at[-1].add(-3.0)  # rarely done

    def plan_fn(maps, v0, warm):
        """Scores that change with what has been seen (so episodes differ in length)."""
        seen = maps.sum(axis=(1, 2, 3)).reshape((-1,) + (1,) * len(shape))
        scores = field_a[None] + jnp.sin(seen * 0.37 + 3 * field_b[None])
        value = jnp.zeros((maps.shape[0],) + shape[1:])
        return Plan(scores=scores, value=value, reward=value)

    levels = (tasks.walls, tasks.start, tasks.target)
    ro = jax.jit(lambda w, s, t: rollout_levels(env, plan_fn, w, s, t, max_steps=30))(*levels)
    pooled, first = jax.jit(lambda w, s, t: rollout_pool(env, plan_fn, w, s, t, pool_size=5, max_steps=30))(*levels)
    np.testing.assert_array_equal(first.poses, ro.poses[0])
    for name in ("success", "steps", "failure"):
        np.testing.assert_array_equal(getattr(pooled, name), getattr(ro, name), err_msg=name)
    assert len(set(np.asarray(ro.steps).tolist())) > 1


@pytest.mark.slow
def test_embodied_calvin_with_true_model_follows_shortest_pose_paths():
    """The 3D (orientation x cell) backup with the true embodied model: the greedy policy of
    one plan on the full map reaches the goal cell from every pose with the fewest actions."""
    walls = wilson_maze(jax.random.key(3), 3, 3)
    free = np.argwhere(~np.asarray(walls))
    target = free[len(free) // 2]
    obs = np.zeros(walls.shape + (3,), np.float32)  # [seen wall, seen free, target]: all seen
    obs[..., 0] = np.asarray(walls)
    obs[..., 1] = ~np.asarray(walls)
    obs[target[0], target[1], 2] = 1.0
    params, hidden = oracle_params(True, wall_channel=0, target_channel=2, channels=3)
    model = CALVIN(num_actions=5, terminal_action=4, iterations=60, num_orientations=8, hidden=hidden)
    Q = np.asarray(model.apply(params, jnp.asarray(obs)[None]).scores[0])  # (5, 8, H, W)
    dist = np.asarray(grid.embodied_shortest_path_lengths(walls, jnp.asarray(target)))
    for r, c in free:
        for o in range(8):
            pose = (o, r, c)
            for _ in range(int(dist[pose]) + 1):
                a = int(np.argmax(Q[:, pose[0], pose[1], pose[2]]))
                if a == grid.EMBODIED_DONE:
                    break
                assert a != grid.EMBODIED_BACKWARD
                o2 = int(grid.embodied_rotation(pose[0], a))
                dr, dc = np.asarray(grid.embodied_translation(pose[0], a))
                if a == grid.EMBODIED_FORWARD:
                    assert bool(grid.is_legal(walls, jnp.array(pose[1:]), pose[0]))
                nxt = (o2, pose[1] + int(dr), pose[2] + int(dc))
                assert dist[nxt] == dist[pose] - 1  # every action is on a shortest path
                pose = nxt
            assert a == grid.EMBODIED_DONE and (pose[1], pose[2]) == tuple(target)


# ----------------------------------------------------------------------------- metrics


def test_collision_share_counts_states_where_an_illegal_move_outscores_a_legal_one():
    walls = wilson_maze(jax.random.key(0), 3, 3)
    legal = np.asarray(grid.legal_moves(walls))
    scores = np.where(legal, 1.0, 0.0).astype(np.float32)  # every legal move above every illegal
    scores[grid.DONE] = -5.0  # done is not part of the comparison
    assert float(collision_share(jnp.asarray(scores)[None], walls[None])) == 0.0
    free = np.argwhere(~np.asarray(walls))
    counted = [(r, c) for r, c in free if legal[:8, r, c].any() and (~legal[:8, r, c]).any()]
    r, c = counted[0]
    bad = np.flatnonzero(~legal[:8, r, c])[0]
    scores[bad, r, c] = 2.0
    np.testing.assert_allclose(float(collision_share(jnp.asarray(scores)[None], walls[None])), 1 / len(counted))


def test_success_and_spl():
    ro = Rollout(success=jnp.array([True, True, False]), steps=jnp.array([11, 21, 7]), failure=jnp.zeros(3, jnp.int32),
                 poses=jnp.zeros((3, 2, 2), jnp.int32), last_map=jnp.zeros((3, 1)), last_value=jnp.zeros((3, 1)),
                 last_reward=jnp.zeros((3, 1)))
    success, spl = success_and_spl(ro, jnp.array([10.0, 15.0, 4.0]))
    np.testing.assert_allclose(success, [1, 1, 0])
    np.testing.assert_allclose(spl, [1.0, 0.75, 0.0])
    # Starting at the target: done at once is optimal (0 / 0 counts as 1).
    at_target = ro.replace(steps=jnp.array([1, 1, 1]))
    np.testing.assert_allclose(success_and_spl(at_target, jnp.zeros(3))[1], [1.0, 1.0, 0.0])


@pytest.mark.parametrize("kernel_size,channels_out", [(9, 1), pytest.param(7, 1, marks=pytest.mark.slow), pytest.param(5, 3, marks=pytest.mark.slow),
                                                       pytest.param(9, 2, marks=pytest.mark.slow)])
def test_conv2d_and_its_gradient_match_lax_convolution(kernel_size, channels_out):
    """The planners' conv2d (shifted slices; for large one-output kernels, channels first
    then a shifted sum with a hand-written transpose) equals lax.conv_general_dilated with
    SAME padding, and so do its gradients with respect to input and kernel."""
    from jaxplan.planners.models import conv2d

    rng = np.random.default_rng(kernel_size * 10 + channels_out)
    x = jnp.asarray(rng.normal(size=(3, 11, 13, 4)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(kernel_size, kernel_size, 4, channels_out)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 11, 13, channels_out)), jnp.float32)

    def reference(x, k):
        return jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    np.testing.assert_allclose(conv2d(x, k), reference(x, k), rtol=1e-5, atol=1e-4)
    ours = jax.grad(lambda x, k: jnp.sum(w * conv2d(x, k)), argnums=(0, 1))(x, k)
    theirs = jax.grad(lambda x, k: jnp.sum(w * reference(x, k)), argnums=(0, 1))(x, k)
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("kernel_size,channels_in,channels_out", [pytest.param(3, 3, 16, marks=pytest.mark.slow), (1, 16, 10), pytest.param(3, 5, 1, marks=pytest.mark.slow),
                                                                   pytest.param(5, 2, 3, marks=pytest.mark.slow)])
def test_patch_conv_matches_flax_conv_in_parameters_values_and_gradients(kernel_size, channels_in, channels_out):
    """models.Conv (one matrix product over patches) draws the same parameters as
    flax.linen.Conv with SAME padding from the same key, and computes the same outputs and
    gradients (input, kernel, bias) on random inputs."""
    import flax.linen as nn

    from jaxplan.planners.models import Conv

    rng = np.random.default_rng(kernel_size * 100 + channels_in * 10 + channels_out)
    x = jnp.asarray(rng.normal(size=(3, 11, 13, channels_in)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 11, 13, channels_out)), jnp.float32)
    ours_module = Conv(channels_out, (kernel_size, kernel_size))
    flax_module = nn.Conv(channels_out, (kernel_size, kernel_size), padding="SAME")
    params = ours_module.init(jax.random.key(7), x)
    flax_params = flax_module.init(jax.random.key(7), x)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(flax_params)):
        np.testing.assert_array_equal(a, b)
    # A non-zero bias, so that its gradient and its broadcast are checked too.
    params = jax.tree_util.tree_map(lambda p: p + 0.1, params)
    np.testing.assert_allclose(ours_module.apply(params, x), flax_module.apply(params, x), rtol=1e-5, atol=1e-5)
    loss = lambda module: (lambda p, x: jnp.sum(w * jnp.tanh(module.apply(p, x))))
    ours = jax.grad(loss(ours_module), argnums=(0, 1))(params, x)
    theirs = jax.grad(loss(flax_module), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(theirs)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("embodied,q_channels,iterations", [pytest.param(False, 40, 12, marks=pytest.mark.slow), (True, 4, 6),
                                                             pytest.param(False, 9, 0, marks=pytest.mark.slow)])
def test_vin_through_the_shared_kernel_equals_a_plain_vin(embodied, q_channels, iterations):
    """VIN runs its backup through jaxplan.kernels (the l_q channels as actions); a plain
    VIN written here with lax convolutions and jnp.max (Tamar et al.'s form) gives the same
    action scores and the same parameter gradients. The value kernel is scaled down so the
    iteration contracts (at lecun init it grows without bound, and float32 rounding then
    decides argmax ties)."""
    from jaxplan.planners.models import make_model

    O = 8 if embodied else 1
    model = make_model("vin", embodied, iterations, hidden=8, vin_q_channels=q_channels)
    maps = jax.random.uniform(jax.random.key(1), (3, 9, 10, 3))
    params = jax.jit(model.init)(jax.random.key(0), maps)
    params = {"params": {**params["params"], "q_value_kernel": params["params"]["q_value_kernel"] * 0.15}}
    conv = lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    def plain_scores(params):
        p = params["params"]
        h = conv(maps, p["reward_hidden"]["kernel"]) + p["reward_hidden"]["bias"]
        r = conv(h, p["reward"]["kernel"])  # the reference's 1x1 reward layer has no bias
        q_reward = conv(r, p["q_reward_kernel"]) + p["q_reward_bias"]  # (B, H, W, O * L), channel o * L + l
        by_orientation = lambda q: q.reshape(q.shape[:3] + (O, q_channels))
        q = q_reward
        for _ in range(iterations):
            v = by_orientation(q).max(-1)  # (B, H, W, O)
            q = q_reward + 0.99 * (conv(v, p["q_value_kernel"]) + p["q_value_bias"])
        scores = by_orientation(q) @ p["policy"]["kernel"]  # (B, H, W, O, A); no bias, as in the reference
        scores = scores.transpose(0, 4, 3, 1, 2)
        return scores if embodied else scores[:, :, 0]

    ours = jax.jit(model.apply)(params, maps).scores
    np.testing.assert_allclose(ours, jax.jit(plain_scores)(params), rtol=1e-5, atol=1e-5)
    w = jnp.asarray(np.random.default_rng(3).normal(size=ours.shape), jnp.float32)
    g_ours = jax.jit(jax.grad(lambda p: jnp.sum(w * model.apply(p, maps).scores)))(params)
    g_plain = jax.jit(jax.grad(lambda p: jnp.sum(w * plain_scores(p))))(params)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(g_ours), jax.tree_util.tree_leaves(g_plain)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
        unused = iterations == 0 and "q_value" in jax.tree_util.keystr(path)  # no backup: no gradient
        assert (np.abs(b).max() > 0) != unused


@pytest.mark.slow
def test_vin_starts_from_the_reference_initialisers_so_its_iteration_does_not_blow_up():
    """VIN's layers start as the CALVIN repository's PyTorch layers do: weights and biases
    U(+-1/sqrt(fan_in)), the reward's 1x1 and the policy layer without bias. The scale is
    what matters: the value after K = 40 backups at initialisation stays within a few orders
    of the reward's (with flax's lecun_normal, 3 times the variance, it is about 1e13; at
    K = 100 its value and gradient overflowed to inf for 2 of 5 initialisation keys)."""
    model = make_model("vin", False, 40, hidden=64)
    walls = jax.vmap(lambda k: wilson_maze(k, 7, 7))(jax.random.split(jax.random.key(0), 4))
    maps = jnp.stack([walls.astype(jnp.float32), jnp.zeros(walls.shape)], -1).at[:, 7, 7, 1].set(1.0)
    peaks = []
    init, apply = jax.jit(model.init), jax.jit(model.apply)
    for seed in range(9):
        params = init(jax.random.key(seed), maps)["params"]
        for name, fan_in in (("q_reward_kernel", 9), ("q_reward_bias", 9), ("q_value_kernel", 9), ("q_value_bias", 9),
                             ("policy", 40), ("reward_hidden", 18)):
            leaf = params[name]["kernel"] if isinstance(params[name], dict) else params[name]
            assert float(jnp.abs(leaf).max()) <= fan_in ** -0.5, (name, seed)
        peaks.append(float(jnp.abs(apply({"params": params}, maps).value).max()))
    assert "bias" not in params["reward"] and "bias" not in params["policy"]
    assert np.median(peaks) < 1e3, peaks
    deep = make_model("vin", False, 100, hidden=64)
    loss = lambda p: jnp.sum(jax.nn.log_softmax(deep.apply(p, maps).scores, axis=1)[:, 0])
    deep_init, deep_grad = jax.jit(deep.init), jax.jit(jax.grad(loss))
    for seed in range(5):
        grads = deep_grad(deep_init(jax.random.key(seed), maps))
        assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads)), seed
