"""Training of the planners: it learns, it is deterministic, and it resumes from checkpoints."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

import jax
import jax.numpy as jnp
import optax

from envs import datasets
from envs.navigation import NavigationEnv
from jaxplan.planners import suite, training as tr
from jaxplan.planners.data import make_samples, single_level_params
from jaxplan.runner.api import Configuration

SMALL = dict(height_cells=4, width_cells=4, min_moves=6)  # 9x9 mazes


@pytest.fixture(scope="module")
def small_data():
    """One generated set of 9x9 mazes split into training, validation and test mazes."""
    env = NavigationEnv("fully-observable")
    ds = datasets.make_dataset(21, 220, **SMALL)
    part = lambda a, b: jax.tree_util.tree_map(lambda x: x[a:b], ds)
    test = part(180, 220)
    return make_samples(env, part(0, 150)), make_samples(env, part(150, 180)), (test.walls, test.start, test.target)


def random_policy_success(levels, episodes_per_level=4) -> float:
    """Success of a uniformly random policy in the same environment (the baseline)."""
    env = NavigationEnv("fully-observable")
    walls, start, target = (jnp.repeat(x, episodes_per_level, axis=0) for x in levels)
    params = single_level_params(env, walls, start, target)

    def episode(p, key):
        obs, state = env.reset(key, p)

        def body(carry, k):
            state, ended, success = carry
            a = jax.random.randint(k, (), 0, env.num_actions)
            _, state2, _, term, trunc, info = env.step(k, state, a, p)
            return (state2, ended | term | trunc, success | (~ended & info["success"])), None

        (_, _, success), _ = jax.lax.scan(body, (state, jnp.array(False), jnp.array(False)),
                                          jax.random.split(key, p.max_steps))
        return success

    keys = jax.random.split(jax.random.key(0), walls.shape[0])
    return float(jnp.mean(jax.jit(jax.vmap(episode))(params, keys)))


@pytest.mark.slow  # the calvin-2d smoke preset checks that CALVIN learns in make test
def test_smoke_training_learns_fully_observable_mazes(small_data):
    train, val, test = small_data
    config = tr.PlannerConfig(algorithm="calvin", setting="fully-observable", iterations=20, hidden=32,
                              batch_size=16, learning_rate=0.01, epochs=5)
    result = jax.jit(lambda k: tr.train(k, config, train, val, test))(jax.random.key(0))
    success = float(result.evaluation.success)
    baseline = random_policy_success(test)
    assert baseline < 0.05
    assert success >= baseline + 0.5, (success, baseline, result.history.val_loss)
    assert float(result.evaluation.spl) <= success + 1e-6
    hist = np.asarray(result.history.val_loss)
    assert hist[-1] < hist[0]
    # The kept parameters are those of the epoch with the lowest validation loss.
    assert int(result.state.best_epoch) == int(np.argmin(hist))


def _tiny_config(**kw):
    base = dict(algorithm="calvin", setting="fully-observable", iterations=3, hidden=4, batch_size=16, epochs=2,
                loss="reweighted", rollout_batch=4)
    base.update(kw)
    return tr.PlannerConfig(**base)


@pytest.mark.slow  # make test: sweeps resume (test_runner)
def test_same_seed_same_numbers_seeds_vmap_and_checkpoints_resume_exactly(small_data, tmp_path):
    train, val, _ = small_data
    config = _tiny_config(algorithm="vin", epochs=1, vin_q_channels=4).resolved()
    keys = jnp.stack([jax.random.key(5), jax.random.key(6)])
    init = jax.jit(jax.vmap(lambda k: tr.init_state(k, config, train.maps[0])))
    vepoch = jax.jit(jax.vmap(lambda s: tr.train_epoch(s, config, train, val)))
    state = init(keys)
    one, m1 = vepoch(state)
    again, m1_again = vepoch(init(keys))
    for x, y in zip(jax.tree_util.tree_leaves((one, m1)), jax.tree_util.tree_leaves((again, m1_again))):
        np.testing.assert_array_equal(x, y)  # same seeds, same numbers
    assert not np.allclose(m1.train_loss[0], m1.train_loss[1])  # different seeds differ
    # A seed inside the vmapped batch trains as it does alone.
    single, m_single = jax.jit(lambda s: tr.train_epoch(s, config, train, val))(jax.tree_util.tree_map(lambda x: x[1], state))
    np.testing.assert_allclose(m_single.val_loss, m1.val_loss[1], rtol=1e-4)
    # Checkpoint round trip, then the next epoch equals the uninterrupted one.
    path = tmp_path / "ckpt"
    segments = suite.add_segment(suite.add_segment([], {"started": "a"}, 1), {"started": "b"}, 2)
    assert suite.add_segment(segments, {"started": "b"}, 3) == [{"started": "a", "epochs": [1, 1]},
                                                                {"started": "b", "epochs": [2, 3]}]
    suite.save_checkpoint(path, one, [{"val_loss": [1.0, 2.0]}], segments)
    restored, history, saved_segments = suite.load_checkpoint(path, state)
    assert history == [{"val_loss": [1.0, 2.0]}] and saved_segments == segments
    for x, y in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(restored)):
        np.testing.assert_array_equal(x, y)
    two_direct, _ = vepoch(one)
    two_resumed, _ = vepoch(restored)
    for x, y in zip(jax.tree_util.tree_leaves(two_direct), jax.tree_util.tree_leaves(two_resumed)):
        np.testing.assert_array_equal(x, y)
    assert int(two_resumed.epoch[0]) == 2
    assert suite.load_checkpoint(tmp_path / "missing", state) is None


@pytest.mark.slow
def test_cosine_schedule_equals_optax_cosine_decay_over_all_updates(small_data):
    """``lr_schedule = "cosine"`` is optax's cosine decay over epochs x updates per epoch:
    two epochs of ``train_epoch`` equal a plain loop of optax.adam(cosine_decay_schedule)
    over the same batches, and differ from the constant learning rate."""
    train, val, _ = small_data
    config = _tiny_config(lr_schedule="cosine", learning_rate=0.05).resolved()
    state0 = tr.init_state(jax.random.key(3), config, train.maps[0])
    epoch = jax.jit(lambda s, c: tr.train_epoch(s, c, train, val), static_argnums=1)
    state = epoch(epoch(state0, config)[0], config)[0]
    flat = dataclasses.replace(config, lr_schedule="constant")
    constant = epoch(epoch(state0, flat)[0], flat)[0]

    n, b = tr._batches(train.num_samples, config.batch_size)
    tx = optax.chain(optax.clip_by_global_norm(config.clip_norm),
                     optax.adam(optax.cosine_decay_schedule(config.learning_rate, config.epochs * n), eps=config.adam_eps))
    params, opt_state = state0.params, tx.init(state0.params)
    grad = jax.jit(jax.grad(lambda p, idx: tr.loss_on_batch(p, config, train.batch(idx))[0]))
    for e in range(config.epochs):
        key = jax.random.fold_in(jax.random.wrap_key_data(state0.seed_key), e)
        order = jax.random.permutation(key, train.num_samples)[: n * b].reshape(n, b)
        for idx in order:
            updates, opt_state = tx.update(grad(params, idx), opt_state, params)
            params = optax.apply_updates(params, updates)
    for x, y, c in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(params),
                       jax.tree_util.tree_leaves(constant.params)):
        # Scaling Adam's step afterwards rounds differently from a scheduled Adam; two
        # epochs of training carry that to about 1e-5 in a few weights.
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-4)
    assert not all(np.allclose(x, c, rtol=1e-3) for x, c in
                   zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(constant.params)))


class Killed(Exception):
    pass


@dataclass
class FakeContext:
    out_dir: Path
    cache_dir: Path
    kill_after_epoch: int | None = None
    fresh: bool = False
    messages: list = field(default_factory=list)
    segment: dict = field(default_factory=lambda: {"started": "now", "git_commit": "c"})

    def progress(self, message: str) -> None:
        self.messages.append(message)
        if self.kill_after_epoch is not None and message.startswith(f"epoch {self.kill_after_epoch}/"):
            raise Killed(message)

    def run_seeds(self, train, seeds):  # pragma: no cover - not used by this suite
        raise NotImplementedError


@pytest.fixture
def tiny_suite_options(small_data, monkeypatch):
    """The planner suite on a slice of ``small_data`` (load_data patched); its options."""
    train, val, test = small_data
    sub = lambda s, n: s.replace(maps=s.maps[:n], episode=s.episode[:n], time=s.time[:n])
    test = tuple(x[:4] for x in test)
    monkeypatch.setattr(suite, "load_data", lambda config, data, cache: (sub(train, 64), sub(val, 16), test, None))
    return dict(train_mazes=12, val_mazes=4, test_mazes=4, epochs=2, hidden=4, iterations=3, batch_size=16,
                rollout_batch=4)


@pytest.mark.slow  # make test: sweeps resume (test_runner)
def test_run_configuration_resumes_after_a_kill(tmp_path, tiny_suite_options):
    options = tiny_suite_options
    cfg = Configuration("calvin-2d", "test", "vin", "fully-observable", "standard", (0, 1), options)
    ctx = FakeContext(tmp_path / "out", tmp_path / "cache", kill_after_epoch=1)
    with pytest.raises(Killed):
        suite.run_configuration(cfg, ctx)
    config, data = suite.planner_config(cfg)
    assert suite.checkpoint_path(ctx.cache_dir, config, data, (0, 1)).exists()
    ctx2 = FakeContext(tmp_path / "out", tmp_path / "cache", segment={"started": "later", "git_commit": "d"})
    result = suite.run_configuration(cfg, ctx2)
    assert result.extras["training_segments"] == [{**ctx.segment, "epochs": [1, 1]}, {**ctx2.segment, "epochs": [2, 2]}]
    assert any(m.startswith("resumed from") and m.endswith("after epoch 1") for m in ctx2.messages), ctx2.messages
    assert [m.split(":")[0] for m in ctx2.messages if m.startswith("epoch")] == ["epoch 2/2"]
    assert not suite.checkpoint_path(ctx.cache_dir, config, data, (0, 1)).exists()
    assert len(result.metrics) == 2
    for m in result.metrics:
        assert 0.0 <= m["success"] <= 1.0 and 0.0 <= m["spl"] <= m["success"] + 1e-9
        assert 0.0 <= m["collision_share"] <= 1.0
    assert result.extras["curve"]["epoch"] == [1, 2]
    fig = result.extras["figure"]
    assert np.asarray(fig["map"]).shape == (9, 9, 2) and fig["agent"][0] == np.asarray(fig["expert"])[0].tolist()
    # The figures render from these extras.
    suite.write_artifacts([], tmp_path / "out", "test", options, {cfg.label: result.extras})
    assert (tmp_path / "out" / "figures" / "vin__fully-observable__standard.png").stat().st_size > 1000
    assert (tmp_path / "out" / "training_curves.png").exists()


@pytest.mark.slow
def test_a_fresh_run_ignores_the_checkpoint_of_a_killed_one(tmp_path, tiny_suite_options):
    cfg = Configuration("calvin-2d", "test", "vin", "fully-observable", "standard", (0,), tiny_suite_options)
    with pytest.raises(Killed):
        suite.run_configuration(cfg, FakeContext(tmp_path / "out", tmp_path / "cache", kill_after_epoch=1))
    ctx = FakeContext(tmp_path / "out", tmp_path / "cache", fresh=True)
    suite.run_configuration(cfg, ctx)
    assert not any(m.startswith("resumed from") for m in ctx.messages), ctx.messages
    assert [m.split(":")[0] for m in ctx.messages if m.startswith("epoch")] == ["epoch 1/2", "epoch 2/2"]


@pytest.mark.slow
def test_a_seeds_numbers_do_not_depend_on_how_many_seeds_run(tmp_path, tiny_suite_options):
    """With a fixed seed_batch, seed 2 trained beside seeds 0 and 1 (batches [0, 1], [2, 2])
    gives the same numbers as seed 2 alone ([2, 2])."""
    options = tiny_suite_options
    run = lambda seeds: suite.run_configuration(
        Configuration("calvin-2d", "test", "calvin", "fully-observable", "reweighted", seeds, options, 2),
        FakeContext(tmp_path / "out", tmp_path / "cache"))
    three, alone = run((0, 1, 2)), run((2,))
    assert len(three.metrics) == 3 and len(alone.metrics) == 1
    for name in ("success", "spl", "val_loss", "best_epoch"):
        assert three.metrics[2][name] == alone.metrics[0][name], name
    assert three.metrics[0]["val_loss"] != three.metrics[2]["val_loss"]


def test_options_are_checked():
    from jaxplan.errors import ConfigError

    bad = Configuration("calvin-2d", "x", "calvin", "fully-observable", "standard", (0,), {"epochs": 0})
    with pytest.raises(ConfigError):
        suite.planner_config(bad)
    with pytest.raises(ConfigError):
        suite.planner_config(Configuration("calvin-2d", "x", "calvin", "fully-observable", "standard", (0,), {"epoch": 3}))
    with pytest.raises(ConfigError):
        suite.planner_config(Configuration("calvin-ablation", "x", "vin", "partially-observable", "lq+lp", (0,), {}))
    cfg = Configuration("calvin-2d", "x", "gppn", "embodied", "reweighted", (0,), {"epochs": 3, "gppn": {"hidden": 16}})
    config, _ = suite.planner_config(cfg)
    assert (config.hidden, config.epochs, config.loss, config.beta, config.gppn_kernel, config.learning_rate) == (16, 3, "reweighted", 0.1, 5, 1e-3)
    with pytest.raises(ConfigError, match="lr_schedule must be one of constant, cosine"):
        suite.planner_config(Configuration("calvin-2d", "x", "calvin", "fully-observable", "standard", (0,),
                                           {"lr_schedule": "linear"}))
    config, _ = suite.planner_config(Configuration("calvin-2d", "x", "calvin", "fully-observable", "standard", (0,),
                                                   {"calvin": {"lr_schedule": "cosine"}}))
    assert config.lr_schedule == "cosine"
    config, _ = suite.planner_config(Configuration("calvin-ablation", "x", "calvin", "partially-observable", "lq+la", (0,), {}))
    assert config.loss_terms == ("lq", "la") and config.loss == "reweighted" and config.iterations == 60


@pytest.mark.slow
def test_visibility_option_reaches_the_training_maps():
    """``visibility`` (a suite option) selects the view rule of the partially observable
    maps the planners train on; a bad value is a one-line ConfigError."""
    from jaxplan.errors import ConfigError

    with pytest.raises(ConfigError, match="visibility must be one of ray, shadow"):
        suite.planner_config(Configuration("calvin-2d", "x", "calvin", "partially-observable", "standard", (0,),
                                           {"visibility": "cone"}))
    configs = {}
    for rule in ("ray", "shadow"):
        opts = {"partially-observable": {"visibility": rule}} if rule == "shadow" else {}
        configs[rule], _ = suite.planner_config(
            Configuration("calvin-2d", "x", "calvin", "partially-observable", "standard", (0,), opts))
    assert configs["ray"].visibility == "ray" and configs["shadow"].visibility == "shadow"
    data = datasets.make_dataset(5, 6, height_cells=3, width_cells=3, min_moves=4)  # test_planners.py's mazes
    maps = {rule: np.asarray(make_samples(c.env(), data).maps) for rule, c in configs.items()}
    assert maps["ray"].shape == maps["shadow"].shape
    assert not np.array_equal(maps["ray"], maps["shadow"])


@pytest.mark.parametrize("loss", ["standard", "reweighted"])
@pytest.mark.slow  # the calvin-2d smoke preset trains with episode batches
def test_an_episode_batch_takes_the_loss_of_all_its_time_step_samples(small_data, loss):
    """``batching = "episode"``: one planner call per fully observable episode, with the
    loss of every one of its time steps. Times the samples it holds, an episode batch's
    loss (and each of L_Q, L_A, L_P and the accuracy) equals the sum of the time-step
    losses of the same samples, computed one map per sample by ``planner_loss``."""
    train, _, _ = small_data
    config = _tiny_config(loss=loss, iterations=6, hidden=8).resolved()
    params = tr.init_state(jax.random.key(1), config, train.maps[0]).params
    episodes = np.array([3, 0, 7])
    by_episode = jax.jit(lambda p, i: tr.loss_on_batch(p, config, train.episode_batch(i)))(params, episodes)[1]
    samples = np.flatnonzero(np.isin(np.asarray(train.episode), episodes))
    by_sample = jax.jit(lambda p, i: tr.loss_on_batch(p, config, train.batch(i)))(params, samples)[1]
    count = int(np.asarray(train.lengths)[episodes].sum())
    assert float(by_episode["samples"]) == count == samples.size
    for name in ("loss", "lq", "la", "lp", "accuracy"):
        np.testing.assert_allclose(float(by_episode[name]), float(by_sample[name]), rtol=2e-5, err_msg=name)
    assert float(by_episode["lp"]) > 0 and float(by_episode["la"]) > 0


@pytest.mark.slow
def test_episode_batches_cover_the_epoch_with_about_batch_size_samples(small_data):
    train, val, _ = small_data
    config = _tiny_config(batching="episode", batch_size=40, epochs=1).resolved()
    units, n, b, _ = tr.batching_of(config, train)
    mean_length = train.num_samples / train.num_episodes
    assert units == train.num_episodes and n == train.num_episodes // b
    assert abs(b * mean_length - 40) <= mean_length / 2 + 1e-9
    state = tr.init_state(jax.random.key(2), config, train.maps[0])
    new, m = jax.jit(lambda s: tr.train_epoch(s, config, train, val))(state)
    assert np.isfinite(float(m.val_loss)) and float(m.val_loss) < float(m.train_loss) * 10
    assert not np.allclose(jax.tree_util.tree_leaves(new.params)[0], jax.tree_util.tree_leaves(state.params)[0])


def test_episode_batching_needs_fully_observable_maps():
    from jaxplan.errors import ConfigError

    with pytest.raises(ConfigError, match="batching 'episode' needs the fully-observable setting"):
        _tiny_config(setting="partially-observable", batching="episode").resolved()
    with pytest.raises(ConfigError, match="batching must be one of time-step, episode"):
        suite.planner_config(Configuration("calvin-2d", "x", "calvin", "fully-observable", "standard", (0,),
                                           {"batching": "maze"}))
