"""How often one agent solves one setting: many seeds through the suite's own code path.

A 5-seed table (the thesis' protocol, ``soap-classic`` / ``soap-corridor`` cpu presets)
cannot tell a 3% failure rate from a 20% one, and one failed seed moves a 5-seed mean by a
fifth of its range. This script trains ``--seeds`` seeds of one agent with the thesis'
settings (``setting_config``, as the suites do) through ``run_seeds`` in batches of
``--seed-batch`` (the suites' width is 5), and writes the per-seed returns, their mean,
the share at or above ``--threshold``, and the distribution of a 5-seed mean (every
disjoint block of 5 consecutive seeds) with provenance to
``results/<suite>/seed_spread_<algorithm>[-<variant>]_<setting>.json``::

    .venv/bin/python -m benchmarks.seed_spread ppo cartpole --seeds 100 --threshold 475

A seed's numbers depend on the batch width (the compiled program's reductions round
differently at another width), not on the other seeds: seeds 0-4 at width 5 are the
cpu tables' seeds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from jaxplan.agents import make_train, setting_config
from jaxplan.agents.config import ALGORITHMS, SETTINGS
from jaxplan.errors import ConfigError
from jaxplan.runner.provenance import REPO, now, provenance
from jaxplan.runner.results import atomic_write_text, to_json
from jaxplan.runner.seeds import run_seeds


def suite_of(setting: str) -> str:
    return "soap-corridor" if setting.startswith("corridor-") else "soap-classic" if setting == "cartpole" else "soap-mujoco"


def five_seed_means(returns: np.ndarray) -> np.ndarray:
    """Means of the disjoint blocks of 5 consecutive seeds (a 5-seed table each)."""
    n = len(returns) // 5 * 5
    return returns[:n].reshape(-1, 5).mean(axis=1)


def summary(returns: np.ndarray, threshold: float) -> dict:
    blocks = five_seed_means(returns)
    return {
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "min": float(returns.min()),
        "at_or_above_threshold": int((returns >= threshold).sum()),
        "seeds": int(len(returns)),
        "failed_seeds": [int(i) for i in np.flatnonzero(returns < threshold)],
        "five_seed_means": [float(x) for x in blocks],
        "five_seed_means_at_or_above_threshold": int((blocks >= threshold).sum()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("algorithm", help=f"one of {', '.join(ALGORITHMS)}")
    parser.add_argument("setting", help=f"one of {', '.join(SETTINGS)}")
    parser.add_argument("--variant", default="default", help="the algorithm's form (e.g. ppoc: authors)")
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--seed-batch", type=int, default=5)
    parser.add_argument("--threshold", type=float, required=True, help="the target return (e.g. 475 for CartPole)")
    parser.add_argument("--out", default=str(REPO / "results"))
    args = parser.parse_args(argv)
    try:
        if args.seeds < 5 or args.seed_batch < 1:
            raise ConfigError(f"--seeds must be >= 5 and --seed-batch >= 1, got {args.seeds} and {args.seed_batch}")
        config = setting_config(args.algorithm, args.setting, variant=args.variant)
    except ConfigError as e:
        print(f"seed_spread: error: {e}", file=sys.stderr)
        return 2
    prov = provenance(["python -m benchmarks.seed_spread", *(sys.argv[1:] if argv is None else argv)])
    run = run_seeds(make_train(config), list(range(args.seeds)), seed_batch=args.seed_batch)
    returns = np.asarray(run.outputs["return"], np.float64)
    greedy = np.asarray(run.outputs["greedy_return"], np.float64)
    result = {
        "algorithm": args.algorithm, "variant": args.variant, "setting": args.setting, "seed_batch": args.seed_batch,
        "metric": "return: mean of the last 100 training episodes", "threshold": args.threshold,
        "return": summary(returns, args.threshold), "greedy_return": summary(greedy, args.threshold),
        "returns": [float(x) for x in returns], "greedy_returns": [float(x) for x in greedy],
        "provenance": {**prov, "finished": now(), "compile_seconds": run.compile_seconds,
                       "run_seconds": run.run_seconds, "seeds": list(range(args.seeds))},
    }
    form = "" if args.variant == "default" else f"-{args.variant}"
    out = Path(args.out) / suite_of(args.setting) / f"seed_spread_{args.algorithm}{form}_{args.setting}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, to_json(result) + "\n")
    s = result["return"]
    print(f"{args.algorithm} {args.setting}: mean {s['mean']:.3f} +- {s['std']:.3f} over {s['seeds']} seeds; "
          f"{s['at_or_above_threshold']} at or above {args.threshold:g}; 5-seed means "
          f"{min(s['five_seed_means']):.3f}..{max(s['five_seed_means']):.3f}, "
          f"{s['five_seed_means_at_or_above_threshold']}/{len(s['five_seed_means'])} at or above")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
