"""Which part of a seed decides whether fully observable VIN leaves its loss plateau
(results/calvin-2d/NOTES.md, "VIN's seed split").

    python -m benchmarks.vin_plateau swap 0 2 [--mazes 2000 --epochs 20]
        seed 0's initial parameters with seed 2's batch order, and seed 2's with seed 0's;
    python -m benchmarks.vin_plateau shift 0 1 4 --delta 0.01
        the seeds' own start with every value-kernel weight (q_value_kernel) raised by delta;
    python -m benchmarks.vin_plateau graft 0 2 --groups q_value_kernel q_reward_kernel
        seed 0's start (and batch order) with those parameter groups taken from seed 2's,
        beside seed 0's own start (each group named by a piece of its parameter path);
    python -m benchmarks.vin_plateau scale 0 1 2 --factor 0
        the seeds' own start with the policy layer's initial weights multiplied by factor.

Both train VIN on calvin-2d's fully observable mazes with whole-episode batches (the
fo-thesis network: hidden 150, K = 40, batch 128, Adam 5e-3) through the suite's own
``planner_config``, ``load_data``, ``training.init_state`` and ``training.train_epoch``, and
print each epoch's validation loss per run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.planners import suite, training as tr
from jaxplan.runner.api import Configuration
from jaxplan.runner.bench import default_cache_dir
from jaxplan.runner.seeds import seed_keys

OPTIONS = {"train_mazes": 2000, "val_mazes": 200, "test_mazes": 200, "curve_mazes": 10, "epochs": 20,
           "batch_size": 128, "batching": "episode", "hidden": 150, "rollout_batch": 100}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=("swap", "shift", "graft", "scale"))
    ap.add_argument("seeds", type=int, nargs="+")
    ap.add_argument("--mazes", type=int, default=OPTIONS["train_mazes"])
    ap.add_argument("--epochs", type=int, default=OPTIONS["epochs"])
    ap.add_argument("--delta", type=float, default=0.01)
    ap.add_argument("--factor", type=float, default=0.0)
    ap.add_argument("--groups", nargs="+", default=["q_value_kernel"])
    ap.add_argument("--cache", type=Path, default=None)
    args = ap.parse_args()
    if args.mode in ("swap", "graft") and len(args.seeds) != 2:
        ap.error(f"{args.mode} takes two seeds")
    seeds = tuple(args.seeds)
    options = {**OPTIONS, "train_mazes": args.mazes, "epochs": args.epochs}
    cfg = Configuration(suite="calvin-2d", preset="vin-plateau", algorithm="vin", setting="fully-observable",
                        variant="standard", seeds=seeds, options=options)
    config, data = suite.planner_config(cfg)
    train, val, _, curve = suite.load_data(config, data, args.cache or default_cache_dir())
    state = jax.jit(jax.vmap(lambda k: tr.init_state(jax.random.wrap_key_data(k), config, train.maps[0])))(
        seed_keys(seeds))
    def restart(params, **fields):  # the run starts from ``params`` with a fresh optimiser
        return state.replace(params=params, best_params=params,
                             opt_state=jax.vmap(config.resolved().optimizer().init)(params), **fields)

    if args.mode == "swap":
        state = state.replace(seed_key=state.seed_key[::-1])  # each run trains in the other seed's order
        runs = [f"seed {seeds[0]} parameters, seed {seeds[1]} order", f"seed {seeds[1]} parameters, seed {seeds[0]} order"]
    elif args.mode == "graft":
        def graft(path, x):  # run 0: seed A with seed B's groups; run 1: seed A as drawn
            grafted = any(g in jax.tree_util.keystr(path) for g in args.groups)
            return jnp.stack([x[1] if grafted else x[0], x[0]])

        params = jax.tree_util.tree_map_with_path(graft, state.params)
        state = restart(params, seed_key=jnp.stack([state.seed_key[0], state.seed_key[0]]))
        runs = [f"seed {seeds[0]} with seed {seeds[1]}'s {', '.join(args.groups)}", f"seed {seeds[0]} as drawn"]
    elif args.mode == "scale":
        params = jax.tree_util.tree_map_with_path(
            lambda path, x: x * args.factor if "['policy'" in jax.tree_util.keystr(path) else x, state.params)
        state = restart(params)
        runs = [f"seed {s}, policy layer x {args.factor}" for s in seeds]
    else:
        params = jax.tree_util.tree_map_with_path(
            lambda path, x: x + args.delta if "q_value_kernel" in jax.tree_util.keystr(path) else x, state.params)
        state = restart(params)
        runs = [f"seed {s}, value kernel + {args.delta}" for s in seeds]
    print("validation loss per epoch:", "; ".join(runs))
    epoch = jax.jit(jax.vmap(lambda s: tr.train_epoch(s, config, train, val, curve)))
    for e in range(config.epochs):
        state, m = epoch(state)
        print(e + 1, np.round(np.asarray(jax.device_get(m.val_loss)), 3), flush=True)


if __name__ == "__main__":
    main()
