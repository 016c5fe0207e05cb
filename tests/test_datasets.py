"""Task sampling, expert datasets and their on-disk cache."""

from __future__ import annotations

import os
import types
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from envs import datasets
from envs.maze import wilson_maze
from test_maze import _assert_perfect
from test_oracles import (
    _check_2d_expert,
    _check_embodied_expert,
    dijkstra_2d,
    dijkstra_embodied,
)

SMALL = dict(height_cells=3, width_cells=3, min_moves=4)  # 7x7 grids: quick to compile
BATCH = dict(batch_size=4)  # one compiled batch shape serves all the small datasets
# The module-scoped datasets below are built once, on one test worker.
pytestmark = pytest.mark.xdist_group("datasets")


@pytest.fixture(scope="module")
def tasks_2d():
    return datasets.sample_tasks(jax.random.PRNGKey(0), 16)


@pytest.fixture(scope="module")
def tasks_embodied():
    return datasets.sample_tasks(jax.random.PRNGKey(0), 16, embodied=True)


def test_sample_tasks_2d_meets_the_thesis_setting(tasks_2d):
    walls, start, target = (np.asarray(x) for x in (tasks_2d.walls, tasks_2d.start, tasks_2d.target))
    assert walls.shape == (16, 15, 15) and walls.dtype == bool
    assert start.shape == target.shape == (16, 2)
    assert start.dtype == target.dtype == np.int32
    for m, s, t in zip(walls, start, target):
        _assert_perfect(m, 7, 7)
        assert not m[tuple(s)] and not m[tuple(t)]
        _, moves = dijkstra_2d(m, t)
        assert moves[tuple(s)] >= 15
    assert len({m.tobytes() for m in walls}) == 16


@pytest.mark.slow
def test_sample_tasks_embodied(tasks_embodied, tasks_2d):
    tasks = tasks_embodied
    walls, start, target = (np.asarray(x) for x in (tasks.walls, tasks.start, tasks.target))
    assert start.shape == (16, 3)
    assert set(start[:, 0]) <= set(range(8)) and len(set(start[:, 0])) > 1
    for m, s, t in zip(walls, start, target):
        _assert_perfect(m, 7, 7)
        _, moves = dijkstra_2d(m, t)
        assert moves[tuple(s[1:])] >= 15
        assert dijkstra_embodied(m, t)[tuple(s)] >= 15


def test_sample_tasks_is_deterministic(tasks_2d):
    again = datasets.sample_tasks(jax.random.PRNGKey(0), 16)
    for x, y in zip(jax.tree.leaves(tasks_2d), jax.tree.leaves(again)):
        np.testing.assert_array_equal(x, y)
    other = datasets.sample_tasks(jax.random.PRNGKey(1), 16)
    assert not np.array_equal(other.walls, tasks_2d.walls)


@pytest.mark.slow
def test_new_style_and_legacy_keys_give_the_same_tasks():
    a = datasets.sample_tasks(jax.random.key(3), 4, **SMALL)
    b = datasets.sample_tasks(jax.random.PRNGKey(3), 4, **SMALL)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_pair_draws_are_uniform_over_far_pairs():
    """One draw accepted w.p. q(t) / (F - min_moves): accepted (target, start) pairs must be
    uniform over all pairs at least min_moves moves apart (chi-square)."""
    walls = np.asarray(wilson_maze(jax.random.PRNGKey(5), 3, 3))
    min_moves = 4
    free = [tuple(c) for c in np.argwhere(~walls)]
    moves = {t: dijkstra_2d(walls, t)[1] for t in free}
    far_pairs = [(t, s) for t in free for s in free if moves[t][s] >= min_moves]
    keys = jax.random.split(jax.random.PRNGKey(6), 30000)
    accepted, target, start = jax.jit(jax.vmap(
        lambda k: datasets._draw_pair(k, jnp.asarray(walls), min_moves, False)
    ))(keys)
    accepted = np.asarray(accepted)
    pairs = Counter(
        (tuple(t), tuple(s)) for t, s in zip(np.asarray(target)[accepted], np.asarray(start)[accepted])
    )
    assert set(pairs) <= set(far_pairs)
    observed = np.array([pairs[p] for p in far_pairs])
    assert observed.sum() / len(far_pairs) > 20  # enough samples per cell
    assert scipy.stats.chisquare(observed).pvalue > 1e-3
    # The acceptance rate is the exact share of far pairs, relative to the bound.
    bound = len(free) * (len(free) - min_moves)
    rate = accepted.mean()
    expected = len(far_pairs) / bound
    assert abs(rate - expected) < 4 * np.sqrt(expected * (1 - expected) / len(keys))


@pytest.mark.slow  # compiles the sampler traced, apart from the eager calls the other tests share
def test_sample_tasks_under_jit_and_vmap():
    keys = jax.random.split(jax.random.PRNGKey(8), 2)
    fn = lambda k: datasets.sample_tasks(k, 4, **SMALL)
    batched = jax.jit(jax.vmap(fn))(keys)
    for n in range(2):
        for b, single in zip(jax.tree.leaves(batched), jax.tree.leaves(fn(keys[n]))):
            np.testing.assert_array_equal(b[n], single)


# --- Datasets ----------------------------------------------------------------------------


def _trajectory(ds, n):
    return types.SimpleNamespace(poses=ds.poses[n], actions=ds.actions[n], length=ds.lengths[n], success=True)


@pytest.fixture(scope="module")
def small_dataset():
    return datasets.make_dataset(0, 10, **SMALL, **BATCH)  # batches of 4, the last padded


def test_make_dataset_contents(small_dataset):
    ds = small_dataset
    N, T = ds.actions.shape
    assert N == 10 and T == 18  # default max_len = 2 h w
    assert ds.poses.shape == (10, T, 2) and ds.lengths.shape == (10,)
    for n in range(N):
        traj = _trajectory(ds, n)
        _check_2d_expert(ds.walls[n], ds.start[n], ds.target[n], traj, T)
        assert ds.lengths[n] >= 4 + 1


@pytest.mark.slow
def test_make_dataset_is_deterministic_and_batch_size_free(small_dataset):
    same = datasets.make_dataset(0, 10, **SMALL, **BATCH)
    for name in ("walls", "target", "start", "poses", "actions", "lengths"):
        np.testing.assert_array_equal(getattr(same, name), getattr(small_dataset, name))
    other = datasets.make_dataset(1, 10, **SMALL, **BATCH)
    assert not np.array_equal(other.walls, small_dataset.walls)
    prefix = datasets.make_dataset(0, 4, **SMALL)  # one batch of 4
    for name in ("walls", "start", "poses", "lengths"):
        np.testing.assert_array_equal(getattr(prefix, name), getattr(small_dataset, name)[:4])


@pytest.mark.slow
def test_work_pool_schedule_does_not_change_the_tasks(small_dataset):
    """All 10 tasks in one pool with chunks of 2 (many rounds per stage) give the tasks that
    batches of 4 with chunks of 32 (one round per stage) gave."""
    keys = jax.vmap(jax.random.split)(datasets._task_keys(jax.random.key(0), 10))[:, 0]
    pool = jax.jit(datasets._sample_pool, static_argnums=(1, 2, 3, 4, 5))
    walls, start, target, _ = pool(keys, 3, 3, 4, False, 2)
    np.testing.assert_array_equal(walls, small_dataset.walls)
    np.testing.assert_array_equal(start, small_dataset.start)
    np.testing.assert_array_equal(target, small_dataset.target)


@pytest.mark.slow  # make test: the thesis setting of sample_tasks (2D), above
def test_make_dataset_thesis_size_2d_and_embodied(tasks_2d):
    ds = datasets.make_dataset(0, 16)
    assert ds.walls.shape == (16, 15, 15) and ds.poses.shape[-1] == 2
    assert (ds.lengths >= 16).all() and (ds.actions[np.arange(16), ds.lengths - 1] == 8).all()
    emb = datasets.make_dataset(0, 16, embodied=True)
    assert emb.poses.shape[-1] == 3 and emb.start.shape == (16, 3)
    for n in range(16):
        traj = _trajectory(emb, n)
        _check_embodied_expert(emb.walls[n], emb.start[n], emb.target[n], traj)
        assert emb.lengths[n] >= 16
    stats = datasets.dataset_statistics(ds)
    assert stats["min_transitions"] >= 16 and 0.0 < stats["diagonal_share"] < 1.0


def test_make_dataset_rejects_cut_expert_paths(monkeypatch, small_dataset):
    """An expert that did not reach done within max_len is an error, not a silent row."""
    real = datasets._experts

    def one_cut(*args, **kwargs):
        traj = real(*args, **kwargs)
        return traj.replace(success=traj.success.at[3].set(False))

    monkeypatch.setattr(datasets, "_experts", one_cut)
    with pytest.raises(ValueError, match="max_len"):
        datasets.make_dataset(0, 10, **SMALL, **BATCH)


def test_dataset_statistics_by_hand():
    ds = datasets.Dataset(
        walls=np.zeros((2, 3, 3), bool), target=np.zeros((2, 2), np.int32),
        start=np.zeros((2, 2), np.int32),
        poses=np.zeros((2, 4, 2), np.int32),
        actions=np.array([[1, 0, 8, 8], [3, 5, 2, 8]], np.int32),  # diagonals: 1; 3, 5
        lengths=np.array([3, 4], np.int32),
    )
    stats = datasets.dataset_statistics(ds)
    assert stats == dict(num_mazes=2, mean_transitions=3.5, min_transitions=3, max_transitions=4,
                         diagonal_share=3 / 5)
    emb = datasets.Dataset(
        walls=ds.walls, target=ds.target, start=np.zeros((2, 3), np.int32),
        poses=np.array([[[1, 0, 0], [1, 0, 0], [2, 0, 0], [2, 0, 0]]] * 2, np.int32),
        actions=np.array([[0, 3, 0, 4], [0, 4, 4, 4]], np.int32),
        lengths=np.array([4, 2], np.int32),
    )
    stats = datasets.dataset_statistics(emb)
    assert stats["diagonal_share"] == 2 / 3 and stats["mean_transitions"] == 3.0


# --- Cache -------------------------------------------------------------------------------


def _assert_same(a, b):
    for name in ("walls", "target", "start", "poses", "actions", "lengths"):
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))


def test_cache_hit_returns_the_same_data_without_regenerating(tmp_path, monkeypatch, small_dataset):
    first = datasets.load_or_make_dataset(0, 10, cache_dir=tmp_path, **SMALL, **BATCH)
    _assert_same(first, small_dataset)
    files = sorted(os.listdir(tmp_path))
    assert len(files) == 1 and files[0].endswith(".npz")  # no temporary file left behind

    def no_generation(*args, **kwargs):
        raise AssertionError("regenerated although cached")

    monkeypatch.setattr(datasets, "make_dataset", no_generation)
    second = datasets.load_or_make_dataset(0, 10, cache_dir=tmp_path, **SMALL, **BATCH)
    _assert_same(second, small_dataset)
    _, meta = datasets.load_dataset(tmp_path / files[0])
    assert meta["params"]["seed"] == 0 and meta["format_version"] == datasets.FORMAT_VERSION
    assert meta["stats"]["num_mazes"] == 10
    with pytest.raises(AssertionError, match="regenerated"):  # other parameters: a miss
        datasets.load_or_make_dataset(1, 10, cache_dir=tmp_path, **SMALL, **BATCH)


def test_cache_keys_and_locations(tmp_path, monkeypatch):
    base = dict(seed=0, num_mazes=10, embodied=False, max_len=18, **SMALL)
    p0 = datasets.dataset_cache_path(tmp_path, **base)
    assert p0 == datasets.dataset_cache_path(tmp_path, **dict(reversed(list(base.items()))))
    assert p0 != datasets.dataset_cache_path(tmp_path, **{**base, "seed": 1})
    assert p0 != datasets.dataset_cache_path(tmp_path, **{**base, "embodied": True})
    monkeypatch.setattr(datasets, "FORMAT_VERSION", datasets.FORMAT_VERSION + 1)
    assert p0 != datasets.dataset_cache_path(tmp_path, **base)
    monkeypatch.setattr(datasets, "FORMAT_VERSION", datasets.FORMAT_VERSION - 1)
    assert p0 == datasets.dataset_cache_path(tmp_path, **base)
    monkeypatch.setattr(datasets, "generator_digest", lambda: "changed generator code")
    assert p0 != datasets.dataset_cache_path(tmp_path, **base)
    monkeypatch.setenv("JAXPLAN_CACHE", str(tmp_path / "env"))
    assert datasets.default_cache_dir() == tmp_path / "env"
    assert datasets.dataset_cache_path(None, **base).parent == tmp_path / "env"
    monkeypatch.delenv("JAXPLAN_CACHE")
    assert datasets.default_cache_dir() == datasets.Path.home() / ".cache" / "jaxplan"


def test_corrupt_cache_file_is_regenerated(tmp_path, small_dataset):
    path = datasets.dataset_cache_path(tmp_path, seed=0, num_mazes=10, embodied=False, max_len=18, **SMALL)
    path.write_bytes(b"not an npz file")
    _assert_same(datasets.load_or_make_dataset(0, 10, cache_dir=tmp_path, **SMALL, **BATCH), small_dataset)
    _assert_same(datasets.load_dataset(path)[0], small_dataset)


def test_load_or_make_dataset_takes_make_datasets_keywords_only(tmp_path):
    with pytest.raises(TypeError, match="load_or_make_dataset: .*bogus"):
        datasets.load_or_make_dataset(0, 1, cache_dir=tmp_path, bogus=1)
    assert not any(tmp_path.iterdir())
