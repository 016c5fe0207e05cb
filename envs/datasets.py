"""Maze navigation tasks and expert-trajectory datasets (thesis,
sec:calvin/experiments/gridworld; docs/reference.md#planners).

A task is a Wilson maze with a random target and a random start at least ``min_moves``
expert moves from it (the thesis: a minimum topological distance equal to the environment
size, 15). A dataset is one task per maze with one expert trajectory each: 4000 training
mazes and 1000 validation mazes in the reference setup.

Task sampling is exact rejection sampling of (target, start) pairs, done inside JAX:
draw a target uniformly among the free cells, compute the expert move counts from every
cell to it, accept the target with probability q / F (q = free cells at least ``min_moves``
moves away, F = free cells), then draw the start uniformly among those q cells. This is the
same distribution as "draw target and start uniformly, retry until far enough", with one
oracle call per target draw (the acceptance uses the exact bound q <= F - ``min_moves``).
A maze where no target is accepted after ``MAX_TARGET_DRAWS`` draws (its longest paths
are too short) is replaced by a new maze.

Embodied tasks add a uniformly random start orientation; they satisfy both the 2D
condition and "at least ``min_moves`` embodied actions" (checked with the pose-space
oracle; a failing task is resampled).
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import tempfile
from functools import partial
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import grid, maze
from jaxplan.code_digest import KERNEL_MODULES, NATIVE_SOURCES, source_digest

FORMAT_VERSION = 1  # bump when the file layout changes
# The code that generates a dataset: its digest is part of the cache key (jaxplan.code_digest).
GENERATOR_MODULES = ("envs.datasets", "envs.maze", "envs.grid") + KERNEL_MODULES


def generator_digest() -> str:
    """Digest of the generating code (``GENERATOR_MODULES`` and the native kernels)."""
    return source_digest(GENERATOR_MODULES, NATIVE_SOURCES)
MAX_TARGET_DRAWS = 64
# Tasks per compiled call of the task sampler (sample_tasks and make_dataset, outside traced
# code). The last call pads to this size, so one compiled program serves every number of tasks
# of a maze shape, within a process and, through JAX's persistent compilation cache, across
# processes. Two work-pool rounds.
DEFAULT_BATCH_SIZE = 64
MAZE_CELLS = 7  # the thesis' 15x15 mazes: 7x7 cells and the walls between them
MIN_EXPERT_MOVES = 15  # the thesis' minimum start-target distance, the maze's size
VMAP_CHUNK = 32  # tasks vmapped together per work-pool round: small chunks keep the VI
# arrays in cache, and each chunk's fixed-point loops stop at its own slowest maze


@struct.dataclass
class Tasks:
    """A batch of navigation tasks (leading axis N)."""

    walls: jax.Array  # (N, H, W) bool, True = wall
    start: jax.Array  # (N, 2) (row, col) or (N, 3) (o, row, col), int32
    target: jax.Array  # (N, 2) (row, col), int32


@struct.dataclass
class Dataset:
    """One expert trajectory per maze; ``poses[n, t]`` is the pose before ``actions[n, t]``.

    Steps t >= ``lengths[n]`` are padding (last pose repeated, action done); ``lengths``
    counts the transitions including the final done.
    """

    walls: jax.Array  # (N, H, W) bool
    target: jax.Array  # (N, 2) int32
    start: jax.Array  # (N, 2) or (N, 3) int32
    poses: jax.Array  # (N, T, 2) or (N, T, 3) int32
    actions: jax.Array  # (N, T) int32 (MOVES indices, or EMBODIED_* actions)
    lengths: jax.Array  # (N,) int32

    @property
    def tasks(self) -> Tasks:
        return Tasks(walls=self.walls, start=self.start, target=self.target)


def _in_interior(oracle, walls: jax.Array, target: jax.Array) -> jax.Array:
    """``oracle(walls, target)`` computed on the map without its wall border, padded back
    with inf. Exact for maps whose border is all wall (cells outside count as walls), as
    Wilson mazes are; the VI then runs on 13x13 cells instead of 15x15."""
    inner = oracle(walls[1:-1, 1:-1], target - 1)
    pad = [(0, 0)] * (inner.ndim - 2) + [(1, 1), (1, 1)]
    return jnp.pad(inner, pad, constant_values=jnp.inf)


def _uniform_index(key: jax.Array, mask: jax.Array) -> jax.Array:
    return jax.random.categorical(key, jnp.where(mask, 0.0, -jnp.inf)).astype(jnp.int32)


def _draw_pair(key: jax.Array, walls: jax.Array, min_moves: int, embodied: bool):
    """One rejection-sampling draw of (target, start) in a maze: (accepted, target, start)."""
    free = ~walls
    W = walls.shape[1]
    k_target, k_accept, k_start, k_orient = jax.random.split(key, 4)
    flat = _uniform_index(k_target, free.reshape(-1))
    target = jnp.stack([flat // W, flat % W]).astype(jnp.int32)
    move_counts = _in_interior(grid.shortest_path_move_counts, walls, target)
    far = free & jnp.isfinite(move_counts) & (move_counts >= min_moves)
    # q <= F - min_moves whenever q > 0 (the path to a far start passes min_moves nearer
    # cells), so q / (F - min_moves) is a valid acceptance probability, tighter than q / F.
    bound = jnp.maximum(free.sum() - min_moves, 1)
    accepted = jax.random.uniform(k_accept) * bound < far.sum()
    flat_start = _uniform_index(k_start, far.reshape(-1))
    start = jnp.stack([flat_start // W, flat_start % W]).astype(jnp.int32)
    if embodied:
        orientation = jax.random.randint(k_orient, (1,), 0, grid.NUM_ORIENTATIONS)
        start = jnp.concatenate([orientation.astype(jnp.int32), start])
    return accepted, target, start


# Stages of a task in the work pool.
_NEEDS_MAZE, _NEEDS_PAIR, _NEEDS_POSE_CHECK, _READY = 0, 1, 2, 3


def _sample_pool(keys, height_cells, width_cells, min_moves, embodied, chunk=VMAP_CHUNK):
    """Sample one task per key with a compacted work pool (one ``lax.while_loop``).

    Each round takes up to ``chunk`` tasks at the same stage (maze generation, then one
    (target, start) draw, then for embodied tasks the pose-space check) and runs that stage
    on them, vmapped; slow tasks (many rejected draws) do not hold back the others. Task n
    draws its randomness from ``fold_in(fold_in(keys[n], attempt), i)`` only, so the result
    does not depend on the scheduling, the chunk size or the other keys.

    Returns (walls, start, target, pose distances (N, 8, H, W) or None).
    """
    n = keys.shape[0]
    H, W = 2 * height_cells + 1, 2 * width_cells + 1
    O = grid.NUM_ORIENTATIONS
    attempt_key = jax.vmap(jax.random.fold_in)

    def rows(stage_array, stage):
        pending = stage_array == stage
        idx = jnp.nonzero(pending, size=chunk, fill_value=0)[0]
        valid = jnp.arange(chunk) < pending.sum()
        return idx, jnp.where(valid, idx, n)  # out-of-range index: scatter drops it

    def maze_round(st):
        idx, put = rows(st["stage"], _NEEDS_MAZE)
        k = attempt_key(keys[idx], st["attempt"][idx])
        walls = jax.vmap(lambda kk: maze.wilson_maze(jax.random.fold_in(kk, 0), height_cells, width_cells))(k)
        st = dict(st)
        st["walls"] = st["walls"].at[put].set(walls, mode="drop")
        st["draws"] = st["draws"].at[put].set(0, mode="drop")
        st["stage"] = st["stage"].at[put].set(_NEEDS_PAIR, mode="drop")
        return st

    def pair_round(st):
        idx, put = rows(st["stage"], _NEEDS_PAIR)
        k = attempt_key(keys[idx], st["attempt"][idx])
        k = attempt_key(k, st["draws"][idx] + 1)
        accepted, target, start = jax.vmap(
            lambda kk, w: _draw_pair(kk, w, min_moves, embodied)
        )(k, st["walls"][idx])
        draws = st["draws"][idx] + 1
        exhausted = ~accepted & (draws >= MAX_TARGET_DRAWS)  # too few long paths: new maze
        stage = jnp.where(
            accepted, _NEEDS_POSE_CHECK if embodied else _READY,
            jnp.where(exhausted, _NEEDS_MAZE, _NEEDS_PAIR),
        )
        st = dict(st)
        st["draws"] = st["draws"].at[put].set(draws, mode="drop")
        st["attempt"] = st["attempt"].at[put].add(exhausted.astype(jnp.int32), mode="drop")
        st["stage"] = st["stage"].at[put].set(stage, mode="drop")
        st["target"] = st["target"].at[put].set(target, mode="drop")
        st["start"] = st["start"].at[put].set(start, mode="drop")
        return st

    def pose_round(st):
        idx, put = rows(st["stage"], _NEEDS_POSE_CHECK)
        dist = jax.vmap(
            lambda w, t: _in_interior(grid.embodied_shortest_path_lengths, w, t)
        )(st["walls"][idx], st["target"][idx])
        s = st["start"][idx]
        d = dist[jnp.arange(chunk), s[:, 0], s[:, 1], s[:, 2]]
        ok = jnp.isfinite(d) & (d >= min_moves)
        st = dict(st)
        st["dist"] = st["dist"].at[put].set(dist, mode="drop")
        st["attempt"] = st["attempt"].at[put].add((~ok).astype(jnp.int32), mode="drop")
        st["stage"] = st["stage"].at[put].set(jnp.where(ok, _READY, _NEEDS_MAZE), mode="drop")
        return st

    st = dict(
        stage=jnp.full(n, _NEEDS_MAZE, jnp.int32),
        attempt=jnp.zeros(n, jnp.int32),
        draws=jnp.zeros(n, jnp.int32),
        walls=jnp.ones((n, H, W), bool),
        target=jnp.zeros((n, 2), jnp.int32),
        start=jnp.zeros((n, 3 if embodied else 2), jnp.int32),
        dist=jnp.zeros((n, O, H, W) if embodied else (n, 0, 0, 0), jnp.float32),
    )

    def body(st):
        # Earliest stage first (new mazes, then draws, then pose checks).
        rounds = [maze_round, pair_round] + ([pose_round] if embodied else [])
        branch = jnp.minimum(jnp.min(st["stage"]), len(rounds) - 1)
        return jax.lax.switch(branch, rounds, st)

    st = jax.lax.while_loop(lambda st: jnp.any(st["stage"] != _READY), body, st)
    return st["walls"], st["start"], st["target"], (st["dist"] if embodied else None)


@partial(jax.jit, static_argnames=("height_cells", "width_cells", "min_moves", "embodied"))
def _sample_pool_jit(keys, height_cells, width_cells, min_moves, embodied):
    """``_sample_pool`` compiled once per (batch, sizes): shared by sample_tasks and
    make_dataset. The pose distances are a dummy (N, 0, 0, 0) array for 2D tasks."""
    walls, start, target, dist = _sample_pool(keys, height_cells, width_cells, min_moves, embodied)
    return walls, start, target, (jnp.zeros((keys.shape[0], 0, 0, 0)) if dist is None else dist)


def _typed_keys(keys: jax.Array) -> jax.Array:
    """New-style key arrays (legacy uint32 keys wrapped): one compiled pool serves both, and
    ``PRNGKey(s)`` and ``key(s)`` give the same tasks."""
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
        return keys
    return jax.random.wrap_key_data(keys)


def _task_keys(key: jax.Array, num: int) -> jax.Array:
    """``fold_in(key, n)`` for n < num: task n does not depend on ``num`` (prefixes agree)."""
    key = _typed_keys(key)
    return jax.vmap(jax.random.fold_in, (None, 0))(key, jnp.arange(num))


def sample_tasks(
    key: jax.Array,
    num: int,
    height_cells: int = MAZE_CELLS,
    width_cells: int = MAZE_CELLS,
    min_moves: int = MIN_EXPERT_MOVES,
    embodied: bool = False,
) -> Tasks:
    """``num`` tasks, each on its own Wilson maze (see the module docstring).

    Start is (row, col), or (o, row, col) when ``embodied``; at least ``min_moves`` expert
    moves (done excluded) from the target. Task n depends only on ``fold_in(key, n)`` (not
    on ``num`` nor on the work-pool schedule). Pure JAX: works under ``jax.jit`` (with
    ``num``, the sizes, ``min_moves`` and ``embodied`` static) and ``jax.vmap`` over keys.
    """
    keys = _task_keys(key, num)
    if num == 0 or isinstance(keys, jax.core.Tracer):  # traced (or empty): one call of its own shape
        walls, start, target, _ = _sample_pool_jit(keys, height_cells, width_cells, min_moves, embodied)
        return Tasks(walls=walls, start=start, target=target)
    parts = [jax.tree.map(lambda x: x[:count], _sample_pool_jit(keys[take], height_cells, width_cells, min_moves,
                                                                embodied)[:3])
             for take, count in _chunks(num, DEFAULT_BATCH_SIZE)]
    walls, start, target = (jnp.concatenate(xs) for xs in zip(*parts))
    return Tasks(walls=walls, start=start, target=target)


def _chunks(num: int, batch_size: int):
    """(indices, count) per call of ``batch_size`` tasks over ``num``: the last call is padded
    with task 0, so every call has one compiled shape; its first ``count`` results are real."""
    for begin in range(0, num, batch_size):
        count = min(batch_size, num - begin)
        take = np.arange(begin, begin + count)
        if count < batch_size:
            take = np.concatenate([take, np.zeros(batch_size - count, int)])
        yield take, count


@partial(jax.jit, static_argnames=("embodied", "max_len"))
def _experts(keys, walls, start, target, pose_distances, embodied, max_len):
    """One expert trajectory per task (vmapped in chunks)."""

    def expert(args):
        key, walls, start, target, dist = args
        if embodied:
            return maze.embodied_expert_from_distances(key, walls, dist, start, target, max_len)
        dist = _in_interior(grid.shortest_path_lengths, walls, target)
        return maze.expert_from_distances(key, walls, dist, start, target, max_len)

    args = (keys, walls, start, target, pose_distances)
    return jax.lax.map(expert, args, batch_size=min(VMAP_CHUNK, keys.shape[0]))


def _default_max_len(height_cells: int, width_cells: int, embodied: bool) -> int:
    # A perfect maze has 2hw - 1 free cells, so a 2D path has at most 2hw - 2 moves (+ done).
    # Embodied paths add turns; 4hw is far above what 7x7 mazes need (checked: no path is cut).
    cells = height_cells * width_cells
    return 4 * cells if embodied else 2 * cells


def make_dataset(
    seed: int,
    num_mazes: int,
    embodied: bool = False,
    height_cells: int = MAZE_CELLS,
    width_cells: int = MAZE_CELLS,
    min_moves: int = MIN_EXPERT_MOVES,
    max_len: int | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
) -> Dataset:
    """Generate ``num_mazes`` tasks with one expert trajectory each (no cache; see
    ``load_or_make_dataset``). Deterministic in ``seed``: maze n uses
    ``fold_in(key(seed), n)`` only, so neither the batch size nor ``num_mazes`` changes it
    (a smaller dataset is a prefix of a larger one).

    Raises ValueError if ``max_len`` cuts an expert path.
    """
    if max_len is None:
        max_len = _default_max_len(height_cells, width_cells, embodied)
    keys = jax.vmap(jax.random.split)(_task_keys(jax.random.key(seed), num_mazes))
    task_keys, expert_keys = keys[:, 0], keys[:, 1]
    parts = []
    for take, count in _chunks(num_mazes, batch_size):
        walls, start, target, dist = _sample_pool_jit(
            task_keys[take], height_cells, width_cells, min_moves, embodied
        )
        traj = _experts(expert_keys[take], walls, start, target, dist, embodied, max_len)
        parts.append(jax.tree.map(lambda x: np.asarray(x)[:count], (walls, start, target, traj)))
    walls, start, target, traj = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    if not np.all(traj.success):
        bad = int(np.sum(~traj.success))
        raise ValueError(f"{bad} expert paths did not reach done within max_len={max_len}")
    return Dataset(
        walls=walls, target=target, start=start, poses=traj.poses, actions=traj.actions,
        lengths=traj.length,
    )


_MAKE_DATASET_PARAMETERS = inspect.signature(make_dataset)  # load_or_make_dataset's options


def dataset_statistics(dataset: Dataset, embodied: bool | None = None) -> dict[str, float]:
    """Mean/min/max transitions (done included) and the share of diagonal moves.

    2D: diagonal share = diagonal moves / all moves (done excluded). Embodied: forward (and
    backward) steps along a diagonal orientation / all translation steps.
    The reference (docs/reference.md#planners; 2D, its random-walk generator): mean 20.9,
    range 16-37, ~40%.
    """
    lengths = np.asarray(dataset.lengths)
    actions = np.asarray(dataset.actions)
    poses = np.asarray(dataset.poses)
    if embodied is None:
        embodied = poses.shape[-1] == 3
    valid = np.arange(actions.shape[1])[None, :] < lengths[:, None]
    if embodied:
        translating = valid & (
            (actions == grid.EMBODIED_FORWARD) | (actions == grid.EMBODIED_BACKWARD)
        )
        diagonal = translating & (poses[..., 0] % 2 == 1)
    else:
        translating = valid & (actions != grid.DONE)
        diagonal = translating & (actions % 2 == 1)
    return {
        "num_mazes": int(lengths.shape[0]),
        "mean_transitions": float(lengths.mean()),
        "min_transitions": int(lengths.min()),
        "max_transitions": int(lengths.max()),
        "diagonal_share": float(diagonal.sum() / max(translating.sum(), 1)),
    }


# --- On-disk cache -----------------------------------------------------------------------


def default_cache_dir() -> Path:
    """``$JAXPLAN_CACHE`` if set, else ``~/.cache/jaxplan``."""
    return Path(os.environ.get("JAXPLAN_CACHE") or Path.home() / ".cache" / "jaxplan")


def dataset_cache_path(cache_dir: str | os.PathLike | None = None, **params) -> Path:
    """The .npz file of a parameter set: a hash of the parameters, FORMAT_VERSION and the
    generating code's digest."""
    kind = "embodied" if params.get("embodied") else "grid"
    return cache_file(cache_dir, f"maze_{kind}", _cache_key(params))


def _cache_key(params: dict) -> dict:
    return {"format_version": FORMAT_VERSION, "code": generator_digest(), "params": params}


def cache_file(cache_dir: str | os.PathLike | None, stem: str, key: dict) -> Path:
    """``stem_HASH.npz`` under ``cache_dir`` (``default_cache_dir()`` unless given), HASH a
    digest of ``key`` (JSON, sorted keys): the cache file of every maze kind's datasets."""
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    return Path(cache_dir or default_cache_dir()) / f"{stem}_{digest}.npz"


def load_or_make_arrays(
    path: Path, key: dict, make: Callable[[], tuple[dict[str, np.ndarray], dict]]
) -> dict[str, np.ndarray]:
    """The arrays cached at ``path`` when its metadata holds every entry of ``key``; otherwise
    ``make()`` (arrays, statistics), saved there with ``key`` and the statistics as metadata.
    An unreadable or foreign file is regenerated and overwritten."""
    if path.exists():
        try:
            arrays, meta = load_arrays(path)
            if all(meta.get(name) == value for name, value in key.items()):
                return arrays
        except Exception:  # noqa: BLE001
            pass
    arrays, stats = make()
    save_arrays(path, arrays, {**key, "stats": stats})
    return arrays


_FIELDS = ("walls", "target", "start", "poses", "actions", "lengths")


def save_arrays(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict | None = None) -> None:
    """Named arrays and JSON metadata in one .npz, written atomically: a temporary file in
    the same folder, then ``os.replace`` (the dataset caches of every maze kind)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta or {})), **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_arrays(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """Read a file written by ``save_arrays``: (arrays by name, metadata)."""
    with np.load(path, allow_pickle=False) as f:
        arrays = {name: f[name] for name in f.files if name != "meta"}
        meta = json.loads(str(f["meta"]))
    return arrays, meta


def _arrays(dataset: Dataset) -> dict[str, np.ndarray]:
    return {name: np.asarray(getattr(dataset, name)) for name in _FIELDS}


def _from_arrays(arrays: dict[str, np.ndarray]) -> Dataset:
    return Dataset(**{name: arrays[name] for name in _FIELDS})


def save_dataset(dataset: Dataset, path: str | os.PathLike, meta: dict | None = None) -> None:
    save_arrays(path, _arrays(dataset), meta)


def load_dataset(path: str | os.PathLike) -> tuple[Dataset, dict]:
    """Read a file written by ``save_dataset``: (dataset, metadata)."""
    arrays, meta = load_arrays(path)
    return _from_arrays(arrays), meta


def load_or_make_dataset(seed: int, num_mazes: int, cache_dir: str | os.PathLike | None = None,
                         **options) -> Dataset:
    """``make_dataset(seed, num_mazes, **options)`` with an on-disk cache
    (``default_cache_dir()`` unless given); ``options`` are ``make_dataset``'s keywords.

    The file is keyed by the parameters that define the data (not ``batch_size``),
    ``FORMAT_VERSION`` and ``generator_digest()``, and stores them and
    ``dataset_statistics`` as metadata.
    """
    try:
        call = _MAKE_DATASET_PARAMETERS.bind(seed, num_mazes, **options)
    except TypeError as e:
        raise TypeError(f"load_or_make_dataset: {e}") from None
    call.apply_defaults()
    args = dict(call.arguments)
    batch_size = args.pop("batch_size")
    if args["max_len"] is None:
        args["max_len"] = _default_max_len(args["height_cells"], args["width_cells"], args["embodied"])
    params = {name: (bool(v) if name == "embodied" else int(v)) for name, v in args.items()}

    def make() -> tuple[dict[str, np.ndarray], dict]:
        dataset = make_dataset(**params, batch_size=batch_size)
        return _arrays(dataset), dataset_statistics(dataset, params["embodied"])

    arrays = load_or_make_arrays(dataset_cache_path(cache_dir, **params), _cache_key(params), make)
    return _from_arrays(arrays)
