"""Run one configuration's seeds as one vmapped, jitted program, sharded over devices.

The seeds axis is sharded over every device of a 1-D mesh named ``seeds``
(``jax.sharding``); with several hosts (``jax.distributed.initialize()`` called first,
see ``init_distributed``) the mesh spans all of them. On one CPU the same code runs
unsharded. Compilation (``lower().compile()``) is timed apart from execution.

A preset's seeds run in batches of a fixed width (its ``seed_batch``, by default its seed
count) through one compiled program, so that ``--seeds 20`` reproduces the numbers of the
preset's own 5 seeds for seeds 0-4: see ``map_seed_batches``.
"""

from __future__ import annotations

import contextlib
import os
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxplan.runner import progress
from jaxplan.runner.api import SeedRun


def init_distributed() -> None:
    """Join a multi-host run when JAXPLAN_DISTRIBUTED=1 (JAX reads the coordinator env vars)."""
    if os.environ.get("JAXPLAN_DISTRIBUTED") == "1":
        jax.distributed.initialize()


def seed_keys(seeds: Sequence[int]) -> np.ndarray:
    """One PRNG key per seed, as raw uint32 data (shape (n, 2)): key i = PRNGKey(seed_i)."""
    return np.stack([np.asarray(jax.random.key_data(jax.random.key(int(s)))) for s in seeds])


def seed_batches(n: int, width: int) -> list[np.ndarray]:
    """Indices of ``n`` seeds in batches of ``width`` (the last batch padded by repeating
    its last index), e.g. n=5, width=2: [0, 1], [2, 3], [4, 4]."""
    if n < 1 or width < 1:
        raise ValueError(f"seed_batches needs n >= 1 and width >= 1, got n={n}, width={width}")
    out = []
    for start in range(0, n, width):
        idx = np.arange(start, min(start + width, n))
        out.append(np.concatenate([idx, np.full(width - idx.size, idx[-1])]))
    return out


def _real_positions(n: int, width: int) -> np.ndarray:
    """Where the ``n`` real seeds sit in the concatenated outputs of ``seed_batches``."""
    return np.concatenate([b * width + np.arange(min(width, n - b * width)) for b in range(-(-n // width))])


def first_seed_batch(seeded: Any, width: int) -> Any:
    """The first batch of ``width`` seeds of a pytree stacked over seeds (to compile with)."""
    n = jax.tree.leaves(seeded)[0].shape[0]
    idx = seed_batches(n, width)[0]
    return jax.tree.map(lambda x: x[idx], seeded)


def map_seed_batches(fn: Callable[..., Any], seeded: Any, *shared: Any, width: int) -> Any:
    """``fn(seeded, *shared)`` for a pytree ``seeded`` stacked over n seeds, evaluated
    ``width`` seeds at a time (``fn`` is compiled for that width) and stacked back.

    Why: XLA compiles a vmapped program differently for different batch widths, and the
    float rounding differs with it; RL and imitation training amplify one ulp into a
    different run. Evaluated in batches of a fixed width, a seed's numbers depend only on
    the seed and the width, not on how many other seeds run beside it (nor on its place
    in the batch: the lanes of a vmapped program are computed alike)."""
    n = jax.tree.leaves(seeded)[0].shape[0]
    batches = seed_batches(n, width)
    if len(batches) == 1 and width == n:
        return fn(seeded, *shared)
    outs = [fn(jax.tree.map(lambda x: x[idx], seeded), *shared) for idx in batches]
    pos = _real_positions(n, width)
    return jax.tree.map(lambda *xs: jnp.concatenate(xs)[pos], *outs)


def run_seeds(
    train: Callable[[jax.Array], Any], seeds: Sequence[int], repeats: int = 1, seed_batch: int | None = None,
    report: Callable[[str], None] | None = None,
) -> SeedRun:
    """``jit(vmap(train))`` over one key per seed; outputs stacked over seeds, as NumPy.

    ``train`` takes a typed PRNG key and returns a pytree of arrays. The seeds run
    ``seed_batch`` at a time (default: all at once) through one compiled program of that
    width (see ``map_seed_batches``: a seed's numbers then do not depend on how many seeds
    run); the last batch is padded by repeating its last seed. With several devices the
    width is rounded up to a multiple of the device count and each batch is sharded over
    them. With ``repeats`` > 1 all batches run that many times and ``run_seconds`` is the
    median (speed benchmarks); the outputs are those of the first run. With ``report``, a
    training loop that reports progress (``jaxplan.runner.progress``) writes its lines
    through it while it runs.
    """
    seeds = list(seeds)
    if not seeds:
        raise ValueError("run_seeds needs at least one seed")
    n = len(seeds)
    width = n if seed_batch is None else int(seed_batch)
    if width < 1:
        raise ValueError(f"seed_batch must be >= 1, got {seed_batch}")
    devices = np.array(jax.devices())
    n_dev = devices.size
    width = -(-width // n_dev) * n_dev
    keys_np = seed_keys(seeds)
    batches = [keys_np[idx] for idx in seed_batches(n, width)]

    def batched(raw_keys: jax.Array) -> Any:
        keys = jax.vmap(jax.random.wrap_key_data)(raw_keys)
        return jax.vmap(train)(keys)

    if n_dev > 1:
        mesh = Mesh(devices, ("seeds",))
        sharding = NamedSharding(mesh, PartitionSpec("seeds"))
        put = lambda k: jax.make_array_from_callback(k.shape, sharding, lambda idx: k[idx])
        fn = jax.jit(batched, in_shardings=sharding)
    else:
        put = jnp.asarray
        fn = jax.jit(batched)
    inputs = [put(k) for k in batches]

    reporting = progress.reporting(report, width) if report is not None else contextlib.nullcontext()
    with reporting:
        t0 = time.perf_counter()
        compiled = fn.lower(inputs[0]).compile()
        t1 = time.perf_counter()
        outs = [jax.block_until_ready(compiled(k)) for k in inputs]
        t2 = time.perf_counter()
    times = [t2 - t1]
    for _ in range(repeats - 1):
        t = time.perf_counter()
        for k in inputs:
            jax.block_until_ready(compiled(k))
        times.append(time.perf_counter() - t)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        outs = [multihost_utils.process_allgather(o, tiled=True) for o in outs]
    pos = _real_positions(n, width)
    host = jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[pos], *jax.device_get(outs))
    return SeedRun(outputs=host, compile_seconds=t1 - t0, run_seconds=float(np.median(times)))
