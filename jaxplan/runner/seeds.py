"""Run one configuration's seeds as one vmapped, jitted program, sharded over devices.

The seeds axis is sharded over every device of a 1-D mesh named ``seeds``
(``jax.sharding``); with several hosts (``jax.distributed.initialize()`` called first,
see ``init_distributed``) the mesh spans all of them. On one CPU the same code runs
unsharded. Compilation (``lower().compile()``) is timed apart from execution.
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxplan.runner.api import SeedRun


def init_distributed() -> None:
    """Join a multi-host run when JAXPLAN_DISTRIBUTED=1 (JAX reads the coordinator env vars)."""
    if os.environ.get("JAXPLAN_DISTRIBUTED") == "1":
        jax.distributed.initialize()


def seed_keys(seeds: Sequence[int]) -> np.ndarray:
    """One PRNG key per seed, as raw uint32 data (shape (n, 2)): key i = PRNGKey(seed_i)."""
    return np.stack([np.asarray(jax.random.key_data(jax.random.key(int(s)))) for s in seeds])


def run_seeds(train: Callable[[jax.Array], Any], seeds: Sequence[int], repeats: int = 1) -> SeedRun:
    """``jit(vmap(train))`` over one key per seed; outputs stacked over seeds, as NumPy.

    ``train`` takes a typed PRNG key and returns a pytree of arrays. The number of seeds is
    padded up to a multiple of the device count (the padding repeats the last seed and is
    dropped from the outputs), so every device gets an equal share. With ``repeats`` > 1
    the compiled program runs that many times and ``run_seconds`` is the median (speed
    benchmarks); the outputs are those of the first run.
    """
    seeds = list(seeds)
    if not seeds:
        raise ValueError("run_seeds needs at least one seed")
    devices = np.array(jax.devices())
    n_dev = devices.size
    n = len(seeds)
    padded = seeds + [seeds[-1]] * ((-n) % n_dev)
    keys_np = seed_keys(padded)

    def batched(raw_keys: jax.Array) -> Any:
        keys = jax.vmap(jax.random.wrap_key_data)(raw_keys)
        return jax.vmap(train)(keys)

    if n_dev > 1:
        mesh = Mesh(devices, ("seeds",))
        sharding = NamedSharding(mesh, PartitionSpec("seeds"))
        keys = jax.make_array_from_callback(keys_np.shape, sharding, lambda idx: keys_np[idx])
        fn = jax.jit(batched, in_shardings=sharding)
    else:
        keys = jnp.asarray(keys_np)
        fn = jax.jit(batched)

    t0 = time.perf_counter()
    compiled = fn.lower(keys).compile()
    t1 = time.perf_counter()
    out = jax.block_until_ready(compiled(keys))
    t2 = time.perf_counter()
    times = [t2 - t1]
    for _ in range(repeats - 1):
        t = time.perf_counter()
        jax.block_until_ready(compiled(keys))
        times.append(time.perf_counter() - t)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    host = jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], jax.device_get(out))
    return SeedRun(outputs=host, compile_seconds=t1 - t0, run_seconds=float(np.median(times)))
