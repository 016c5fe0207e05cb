"""The planners on the 3D mazes (jaxplan/planners/training3d.py, navigator3d.py): batches of
trajectories laid end to end, pooling of past frames against a plain loop, gradients to the
image encoder, determinism, the rollout's running sums, and the suite's option checks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from envs import maze as maze_lib
from jaxplan.errors import ConfigError
from jaxplan.planners import training3d as tr
from jaxplan.planners.navigator3d import Navigator3D
from jaxplan.runner.api import Configuration

TINY = dict(channels=(8, 8, 8, 4), hidden=8, iterations=4, image_width=16, image_height=12,
            trajectories_per_batch=3, samples_per_batch=6, rollout_batch=4, max_steps=6, epochs=1)


def synthetic_trajectories(key, count: int, length: int, config: tr.Planner3DConfig) -> tr.Trajectories:
    """Random poses in real 3x3 mazes (a loss needs no expert: any poses and actions)."""
    params = config.env_params()
    lattice = config.lattice()
    k_walls, k_pose, k_len, k_act = jax.random.split(key, 4)
    walls = jax.vmap(lambda k: maze_lib.wilson_maze(k, 3, 3))(jax.random.split(k_walls, count))
    extent = float(params.extent)
    xy = jax.random.uniform(k_pose, (count, length, 2), minval=0.5, maxval=extent - 0.5)
    theta = jax.random.uniform(k_pose, (count, length, 1), minval=-np.pi, maxval=np.pi)
    poses = jnp.concatenate([xy, theta], axis=-1)
    lengths = jax.random.randint(k_len, (count,), 2, length + 1)
    return tr.Trajectories(walls=walls, target=xy[:, 0], poses=poses, states=lattice.state_of(poses),
                           actions=jax.random.randint(k_act, (count, length), 0, tr.NUM_ACTIONS), lengths=lengths)


@pytest.fixture(scope="module")
def tiny():
    config = tr.Planner3DConfig(**TINY).resolved()
    data = synthetic_trajectories(jax.random.key(0), 7, 9, config)
    shape = tr.batch_shape(config, np.asarray(data.lengths))
    state = jax.jit(lambda k: tr.init_state(k, config))(jax.random.key(1))
    return config, data, shape, state


def test_batch_lays_trajectories_end_to_end_and_samples_valid_frames():
    lengths = jnp.asarray([3, 5, 2, 6], jnp.int32)
    data = tr.Trajectories(walls=jnp.zeros((4, 7, 7), bool), target=jnp.zeros((4, 2)), poses=jnp.zeros((4, 6, 3)),
                           states=jnp.zeros((4, 6, 3), jnp.int32), actions=jnp.zeros((4, 6), jnp.int32), lengths=lengths)
    shape = tr.BatchShape(trajectories=4, frames=12, samples=50, max_frames=6)
    index = jnp.asarray([2, 0, 3, 1])  # lengths 2, 3, 6, 5: the last does not fit in 12 frames
    traj, time, valid, sample, start = jax.device_get(tr.sample_batch(jax.random.key(0), data, index, shape))
    expected = [(2, t) for t in range(2)] + [(0, t) for t in range(3)] + [(3, t) for t in range(6)]
    got = [(int(a), int(b)) for a, b, v in zip(traj, time, valid) if v]
    assert got == expected  # in order, contiguous, trajectory 1 left out whole
    assert valid[: len(expected)].all() and not valid[len(expected):].any()
    assert valid[sample].all()
    first = {2: 0, 0: 2, 3: 5}
    assert all(start[s] == first[int(traj[f])] for s, f in enumerate(sample))


def test_pooled_sums_equal_a_plain_loop_over_frames_and_points():
    rng = np.random.default_rng(0)
    F, P, C, M, W = 10, 7, 3, 11, 4
    features = rng.normal(size=(F, P, C)).astype(np.float32)
    cells = rng.integers(0, M, size=(F, P)).astype(np.int32)
    valid = rng.random((F, P)) < 0.8
    frames = np.asarray([0, 3, 4, 9, 6])
    starts = np.asarray([0, 2, 0, 5, 6])
    sums, counts = jax.device_get(tr.pooled_sums(jnp.asarray(features), jnp.asarray(cells), jnp.asarray(valid),
                                                 jnp.asarray(frames), jnp.asarray(starts), W, M))
    for s, (f, lo) in enumerate(zip(frames, starts)):
        want_sum, want_count = np.zeros((M, C)), np.zeros(M)
        for g in range(max(lo, f - W + 1), f + 1):
            for p in range(P):
                if valid[g, p]:
                    want_sum[cells[g, p]] += features[g, p]
                    want_count[cells[g, p]] += 1
        np.testing.assert_allclose(sums[s], want_sum, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(counts[s], want_count)


@pytest.mark.slow  # the calvin-3d smoke preset trains the LPN and CALVIN end to end
def test_loss_gradient_reaches_the_image_encoder_and_the_planner(tiny):
    config, data, shape, state = tiny
    grads = jax.jit(jax.grad(lambda p: tr.loss_on_batch(p, config, data, jnp.arange(3), jax.random.key(2), shape)[0]))(
        state.params)
    flat = {"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(g)
            for path, g in jax.tree_util.tree_leaves_with_path(grads)}
    assert all(np.isfinite(g).all() for g in flat.values())
    encoder = [g for name, g in flat.items() if "image_encoder" in name]
    planner = [g for name, g in flat.items() if "planner" in name]
    assert encoder and planner
    assert max(np.abs(g).max() for g in encoder) > 0
    assert max(np.abs(g).max() for g in planner) > 0


@pytest.mark.slow
def test_motion_init_std_sets_the_start_of_calvins_motion_kernel(tiny):
    """s = 0: P uniform over (o', 5 x 5), so every transition's L_P term starts at log(8 * 25);
    the authors' s = 1: a nearly one-hot random P, whose mean cross-entropy is far larger."""
    config = tiny[0]
    for std in (0.0, 1.0):
        c = dataclasses.replace(config, motion_init_std=std)
        params = jax.jit(lambda k: tr.init_state(k, c))(jax.random.key(1)).params
        w = np.asarray(params["params"]["planner"]["motion_weights"])
        assert w.shape == (tr.NUM_ACTIONS, 8, 8, 5, 5)
        logits = c.model().planner.motion_temperature * w.reshape(tr.NUM_ACTIONS, 8, -1)  # as CALVIN.motion
        ce = -np.asarray(jax.nn.log_softmax(logits, axis=-1)).mean()  # over (a, o) and every class
        if std == 0.0:
            assert (w == 0).all()
            np.testing.assert_allclose(ce, np.log(8 * 25), rtol=1e-6)
        else:
            assert 0.8 < w.std() < 1.2 and ce > 4 * np.log(8 * 25)


@pytest.mark.slow
def test_same_seed_same_training_epoch(tiny):
    config, data, shape, state = tiny
    epoch = jax.jit(lambda s: tr.train_epoch(s, config, data, data, shape, shape))
    (s1, m1), (s2, m2) = epoch(state), epoch(state)
    for a, b in zip(jax.tree_util.tree_leaves((s1, m1)), jax.tree_util.tree_leaves((s2, m2))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.isfinite(float(m1.val_loss))
    other, _ = epoch(jax.jit(lambda k: tr.init_state(k, config))(jax.random.key(7)))
    assert not np.allclose(np.asarray(jax.tree_util.tree_leaves(other.params)[0]),
                           np.asarray(jax.tree_util.tree_leaves(s1.params)[0]))


@pytest.mark.slow  # compiles both forms; the smoke preset runs the driver
def test_epoch_runner_gives_the_numbers_of_the_pure_epoch(tiny):
    """The suite's driver (one compiled step per update, seeds vmapped) and ``train_epoch``
    (one program) run the same pieces: the same losses and parameters."""
    config, data, shape, state = tiny
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), state)
    runner = tr.EpochRunner(config, data, data, shape, shape)
    s1, m1 = runner(stacked)
    s2, m2 = jax.jit(jax.vmap(lambda s: tr.train_epoch(s, config, data, data, shape, shape)))(stacked)
    for a, b in zip(jax.tree_util.tree_leaves((s1, m1)), jax.tree_util.tree_leaves((s2, m2))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("window", [pytest.param(0, marks=pytest.mark.slow), 3])
def test_rollout_memory_equals_pooling_the_last_frames(window):
    """The rollout's running sums, the frame leaving the window subtracted, equal the
    pooling of the frames 0..t (the last W of them) at every t."""
    rng = np.random.default_rng(1)
    T, P, C, M = 8, 5, 2, 6
    features = rng.normal(size=(T, P, C)).astype(np.float32)
    cells = rng.integers(0, M, size=(T, P)).astype(np.int32)
    valid = rng.random((T, P)) < 0.7
    memory = tr.empty_memory(1, M, P, C, window)
    for t in range(T):
        memory = tr.remember(memory, jnp.asarray([t]), jnp.asarray(features[t : t + 1]), jnp.asarray(cells[t : t + 1]),
                             jnp.asarray(valid[t : t + 1]), window, M)
        sums, counts = tr.pooled_sums(jnp.asarray(features), jnp.asarray(cells), jnp.asarray(valid), jnp.asarray([t]),
                                      jnp.asarray([0]), window or T, M)
        np.testing.assert_allclose(np.asarray(memory.sums[0]), np.asarray(sums[0]), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(memory.counts[0]), np.asarray(counts[0]))


@pytest.mark.slow
def test_rollouts_are_deterministic_and_end_within_the_step_limit(tiny):
    config, data, shape, state = tiny
    levels = tr.sample_levels(jax.random.key(3), 5, config.env_params())
    run = jax.jit(lambda p, k: tr.rollout(p, config, levels, k))
    a, b = run(state.params, jax.random.key(4)), run(state.params, jax.random.key(4))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    steps = np.asarray(a.steps)
    assert ((steps >= 1) & (steps <= config.max_steps)).all()
    assert int(a.first_steps) == int(steps[0])
    np.testing.assert_array_equal(np.asarray(a.end_poses[0]), np.asarray(a.first_poses[int(a.first_steps)]))


def test_progress_is_the_mean_share_of_the_oracle_path_covered():
    optimal = jnp.asarray([10.0, 4.0, 0.0, jnp.inf, 8.0])
    remaining = jnp.asarray([0.0, 6.0, 0.0, 3.0, jnp.inf])
    # the third and fourth levels count for nothing (start at the target; target out of
    # reach); the fifth ends where the target is out of reach, which counts as no headway
    assert float(tr.progress(optimal, remaining)) == pytest.approx((1.0 - 0.5 + 0.0) / 3)


def _cfg(**options) -> Configuration:
    return Configuration(suite="calvin-3d", preset="p", algorithm="calvin", setting="maze-3x3", variant="lpn",
                         seeds=(0,), options=options)


def test_rl_baselines_train_with_the_near_target_relaxation_and_test_on_fresh_mazes():
    from jaxplan.planners import suite3d

    cfg = Configuration(suite="calvin-3d", preset="p", algorithm="a2c", setting="maze-8x8", variant="cnn", seeds=(0,),
                        options={"total_steps": 2000, "epochs": 3, "ppo": {"n_envs": 4}})
    config, options = suite3d.rl_config(cfg)
    train, test = dict(config.env_kwargs), dict(config.eval_env_kwargs)
    assert config.algorithm == "a2c" and config.network == "cnn" and config.total_steps == 2000
    assert train["size"] == test["size"] == 8 and train["success_on_near"] and test["success_on_near"]
    assert test["num_levels"] == 0 and config.n_envs == suite3d.RL_OPTIONS["n_envs"]  # ppo's table is not a2c's
    for bad in ({"total_steps": 0}, {"image_width": 32}):
        with pytest.raises(ConfigError):
            suite3d.validate_configuration(dataclasses.replace(cfg, options=bad))
    with pytest.raises(ConfigError):
        suite3d.validate_configuration(dataclasses.replace(cfg, variant="lpn"))


@pytest.mark.parametrize("options", [{"channels": [8, 8]}, {"epochs": 0}, {"loss": "other"}, {"bogus": 1},
                                     {"image_width": 30}, {"dropout": 1.5}, {"maze-3x3": {"epochs": "x"}},
                                     {"motion_init_std": -1.0}, {"cnn_encoder_channels": []},
                                     {"cnn_decoder_channels": [8, 0]}, {"cnn_hidden": 0}])
def test_bad_options_are_config_errors(options):
    from jaxplan.planners import suite3d

    with pytest.raises(ConfigError):
        suite3d.validate_configuration(_cfg(**options))


def test_cnn_options_size_the_cnn_backbone_and_stay_out_of_the_lpn_runs_keys():
    from jaxplan.planners import suite3d

    layers = {"cnn_encoder_channels": [8, 16], "cnn_hidden": 24, "cnn_decoder_channels": [16, 4]}
    cnn = dataclasses.replace(_cfg(**layers), variant="cnn")
    config, _ = suite3d.planner_config(cnn)
    nav = config.model()
    assert (nav.backbone.encoder_channels, nav.backbone.hidden, nav.backbone.decoder_channels) == ((8, 16), 24, (16, 4))
    assert suite3d.resume_options(cnn) == layers
    # An LPN run ignores them, so its resume key is that of the same options without them.
    assert suite3d.resume_options(_cfg(**layers, epochs=3)) == suite3d.resume_options(_cfg(epochs=3)) == {"epochs": 3}
    default, _ = suite3d.planner_config(dataclasses.replace(_cfg(), variant="cnn"))
    backbone = default.model().backbone
    assert backbone.decoder_channels == type(backbone).decoder_channels  # the thesis' defaults


# ----------------------------------------------------------------------------- oracle

M_LOGIT = 40.0  # logit scale of the hand-set availability layer


def oracle_calvin(lattice, iterations: int):
    """CALVIN on the 3D lattice with hand-set parameters that make it value iteration on the
    true lattice map: map channels [forward legal per orientation (8), turns legal, goal];
    forward moves one-hot on the lattice's long move, turns to o -+ 1 in place, -0.01 a move,
    +1 for done at the goal."""
    from envs.maze3d import BACKWARD, DONE, FORWARD, TURN_LEFT, TURN_RIGHT
    from jaxplan.planners.models import CALVIN

    O, A, k = lattice.orientations, tr.NUM_ACTIONS, 5
    C = O + 2
    k0 = np.zeros((3, 3, C, C), np.float32)
    k0[1, 1] = np.eye(C)
    k1 = np.zeros((C, (A + 1) * O), np.float32)
    b1 = np.zeros((A + 1) * O, np.float32)
    ch = lambda a, o: a * O + o
    true = np.zeros((A, O, O, k, k), np.float32)
    offsets = lattice.forward_offsets()
    for o in range(O):
        k1[o, ch(FORWARD, o)] = M_LOGIT
        k1[O, ch(TURN_RIGHT, o)] = k1[O, ch(TURN_LEFT, o)] = M_LOGIT
        k1[O + 1, ch(DONE, o)] = M_LOGIT
        b1[ch(BACKWARD, o)] = -M_LOGIT
        b1[ch(A, o)] = M_LOGIT / 2  # the threshold
        dr, dc = offsets[o]
        true[FORWARD, o, o, 2 + dr, 2 + dc] = 1.0
        true[TURN_RIGHT, o, (o - 1) % O, 2, 2] = 1.0
        true[TURN_LEFT, o, (o + 1) % O, 2, 2] = 1.0
        true[BACKWARD, o, o, 2, 2] = true[DONE, o, o, 2, 2] = 1.0
    r = np.where(true > 0, -0.01, 0.0).astype(np.float32)
    r[DONE] = np.where(true[DONE] > 0, 1.0, 0.0)
    params = {"params": {
        "availability_hidden": {"kernel": jnp.asarray(k0), "bias": jnp.zeros(C)},
        "availability_logits": {"kernel": jnp.asarray(k1[None, None]), "bias": jnp.asarray(b1)},
        "motion_weights": jnp.asarray(np.where(true > 0, 10.0, -10.0).astype(np.float32)),
        "motion_reward": jnp.asarray(r), "fail_reward": jnp.float32(5.0)}}
    model = CALVIN(num_actions=A, terminal_action=DONE, iterations=iterations, num_orientations=O, hidden=C,
                   motion_size=k)
    return model, params


def true_lattice_map(lattice, walls, target):
    """(N, N, 10): the long forward move's legality per orientation, turns' legality, goal."""
    from envs.maze3d_lattice import LATTICE_FORWARD, LATTICE_TURN_RIGHT, lattice_problem

    legal, _, goal = lattice_problem(lattice, walls, target)
    channels = [legal[LATTICE_FORWARD, o] for o in range(lattice.orientations)]
    channels += [legal[LATTICE_TURN_RIGHT, 0], goal]
    return jnp.stack(channels, axis=-1).astype(jnp.float32)


@pytest.mark.slow
def test_calvin_with_true_lattice_model_reaches_the_target_in_the_3d_mazes():
    """P = the lattice's true moves, A = their legality on the true map, reward at the goal:
    CALVIN's greedy closed-loop episodes in Maze3D (its noisy continuous motion, the action
    read at the lattice state of the pose, replanned every step with K = 20 backups warm-started
    from the last step's V, the thesis' embodied K) end with done at the target. Checks the
    lattice's conventions (orientation, heading, forward offsets, row/column) against the
    environment through the 5 x 5 embodied planner."""
    from envs.maze3d import Maze3D, params_for_size
    from jaxplan.planners.models import scores_at

    params = params_for_size(3, None)
    config = tr.Planner3DConfig(size=3).resolved()
    lattice = config.lattice()
    model, weights = oracle_calvin(lattice, iterations=20)
    env = Maze3D(3, num_levels=0)
    levels = tr.sample_levels(jax.random.key(5), 16, params)

    def episode(n, walls, target, start):
        state = env.initial_state(jax.random.key(0), params).replace(walls=walls, target=target, pose=start)
        maps = true_lattice_map(lattice, walls, target)[None]

        def cond(c):
            return ~c[1] & (c[0].time < params.max_steps)

        def body(c):
            st, _, _, v, t = c
            plan = model.apply(weights, maps, v0=v[None], warm=jnp.reshape(t > 0, (1,)))
            action = jnp.argmax(scores_at(plan.scores[0], lattice.state_of(st.pose)))
            st, _, terminated, truncated, info = env.transition(jax.random.fold_in(jax.random.key(n), t), st,
                                                                action, params)
            return st, terminated | truncated, info["success"], plan.value[0], t + 1

        v0 = jnp.zeros((lattice.orientations, lattice.size, lattice.size))
        out = jax.lax.while_loop(cond, body, (state, jnp.array(False), jnp.array(False), v0, jnp.int32(0)))
        return out[2], out[4]

    success, steps = jax.device_get(jax.jit(jax.vmap(episode))(jnp.arange(16), levels.walls, levels.target,
                                                               levels.start))
    assert success.mean() >= 0.9, (success, steps)
    optimal = np.asarray(tr.optimal_steps(config, levels))
    assert np.median(steps[success] - 1 - optimal[success]) <= 0.25 * np.median(optimal[success]) + 2
