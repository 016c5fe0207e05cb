"""Optional: Stable Baselines 3 PPO on CartPole-v1 beside jaxplan's PPO, seed by seed.

Not part of jaxplan (SB3 and torch are never runtime dependencies). Run it from the SB3
virtual environment of ``benchmarks/sb3_corridor.py``::

    .venv-sb3/bin/python benchmarks/sb3_cartpole.py --seeds 20

Both train PPO with rl-zoo's tuned CartPole-v1 settings, the thesis' (8 envs, n_steps 32,
batch 256, 20 epochs, gamma 0.98, lambda 0.8, lr 1e-3 and clip 0.2 decayed linearly,
1e5 steps); the metric is the thesis' (mean return of the last 100 training episodes).
SB3 runs on Gymnasium's CartPole-v1; jaxplan runs ``jaxplan.agents`` on its pure-JAX
CartPole through the runner's ``run_seeds`` in batches of 5 seeds (the soap-classic cpu
preset's width, so its seeds 0-4 are that table's). The point is the spread over seeds:
how often each implementation fails to solve the task in this budget. Writes
``results/soap-classic/sb3_cartpole.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from sb3_corridor import PROJECT_PYTHON, git_commit, run_jax_snippet, write_json  # the script's folder is on sys.path

REPO = Path(__file__).resolve().parents[1]
SOLVED = 475.0

JAX_SNIPPET = r"""
import json, sys, time
from jaxplan.agents import make_train, setting_config
from jaxplan.runner.seeds import run_seeds
seeds, width = int(sys.argv[1]), int(sys.argv[2])
run = run_seeds(make_train(setting_config("ppo", "cartpole")), list(range(seeds)), seed_batch=width)
print(json.dumps({"returns": [float(x) for x in run.outputs["return"]], "seed_batch": width,
                  "compile_seconds": run.compile_seconds, "run_seconds": run.run_seconds}))
"""


def sb3_return(seed: int) -> float:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(1)
    env = make_vec_env("CartPole-v1", n_envs=8, seed=seed)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20,
                ent_coef=0.0, learning_rate=lambda p: p * 1e-3, clip_range=lambda p: p * 0.2, seed=seed,
                device="cpu", verbose=0)
    model.learn(total_timesteps=100_000)
    return float(np.mean([ep["r"] for ep in model.ep_info_buffer]))


def summary(returns: list[float]) -> dict:
    r = np.asarray(returns)
    return {"returns": returns, "mean": float(r.mean()), "std": float(r.std()), "min": float(r.min()),
            "solved_seeds": int((r >= SOLVED).sum()), "seeds": len(returns)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--jax-python", default=PROJECT_PYTHON)
    parser.add_argument("--out", default=str(REPO / "results" / "soap-classic" / "sb3_cartpole.json"))
    args = parser.parse_args(argv)
    if args.seeds < 1:
        print("sb3_cartpole: error: --seeds must be >= 1", file=sys.stderr)
        return 2
    import gymnasium
    import stable_baselines3
    import torch

    t0 = time.perf_counter()
    sb3 = []
    for seed in range(args.seeds):
        sb3.append(sb3_return(seed))
        print(f"SB3 seed {seed}: {sb3[-1]:.1f} ({time.perf_counter() - t0:.0f}s)", flush=True)
    jax_result = run_jax_snippet(args.jax_python, JAX_SNIPPET, args.seeds, 5)
    if jax_result is None:
        return 1
    result = {
        "task": "CartPole-v1, PPO, rl-zoo settings, 1e5 steps; metric: mean return of the last 100 training episodes",
        "solved_threshold": SOLVED,
        "sb3": summary(sb3),
        "jaxplan": {**summary(jax_result.pop("returns")), **jax_result},
        "provenance": {"git_commit": git_commit(), "command": " ".join(["benchmarks/sb3_cartpole.py", *sys.argv[1:]]),
                       "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
                                    "gymnasium": gymnasium.__version__}},
    }
    for name in ("sb3", "jaxplan"):
        s = result[name]
        print(f"{name}: mean {s['mean']:.1f} +- {s['std']:.1f}, min {s['min']:.1f}, "
              f"{s['solved_seeds']}/{s['seeds']} seeds >= {SOLVED:.0f}")
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
