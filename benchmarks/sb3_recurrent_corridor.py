"""Optional: sb3-contrib's RecurrentPPO on the corridor with the thesis' own configuration,
beside jaxplan's PPO-LSTM on the same seeds and budget.

The thesis' PPO-LSTM numbers (corridor L = 3 / 10 / 20: 0.99 / 0.37 / 0.00) come from
sb3-contrib's RecurrentPPO with the SOAP authors' ``benchmark/config/ppo_lstm.yml``
entries ``corridor-l3/l10/l20``: 1 env, n_steps 64, batch 256, gae_lambda 1.0, ent 0 and
otherwise RecurrentPPO's defaults (10 epochs, gamma 0.99, lr 3e-4, clip 0.2), policy
``MlpLstmPolicy`` with ``lstm_hidden_size=64, enable_critic_lstm=True,
net_arch=dict(pi=[64], vf=[64]), activation_fn=ReLU, ortho_init=False``. This script runs
exactly that on ``benchmarks/sb3_corridor.NumpyCorridor`` (the semantics of
``envs/corridor.py``), one seed at a time, scored like the suite: the mean return of the
last 100 training episodes. With ``--jax-python`` (default: the project's venv) it also
trains jaxplan's ``ppo-lstm`` on the same lengths and seeds, vmapped, and writes both to
``results/soap-corridor/sb3_recurrent_ppo.json``.

Not part of jaxplan (torch, SB3 and sb3-contrib are never runtime dependencies)::

    .venv-sb3/bin/pip install -r benchmarks/requirements-sb3.txt
    .venv-sb3/bin/python benchmarks/sb3_recurrent_corridor.py --lengths 3 10 20 --seeds 5
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

# the script's folder is on sys.path
from sb3_corridor import PROJECT_PYTHON, STEPS, NumpyCorridor, git_commit, run_jax_snippet, write_json

REPO = Path(__file__).resolve().parents[1]


def recurrent_ppo_return(length: int, seed: int) -> tuple[float, float]:
    """(mean return of the last 100 training episodes, training seconds) of one seed."""
    import torch
    from sb3_contrib import RecurrentPPO

    torch.set_num_threads(1)
    policy_kwargs = dict(ortho_init=False, activation_fn=torch.nn.ReLU, lstm_hidden_size=64,
                         enable_critic_lstm=True, net_arch=dict(pi=[64], vf=[64]))
    model = RecurrentPPO("MlpLstmPolicy", NumpyCorridor(length), n_steps=64, batch_size=256, gae_lambda=1.0,
                         ent_coef=0.0, policy_kwargs=policy_kwargs, seed=seed, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=STEPS[length])
    seconds = time.perf_counter() - start
    returns = [ep["r"] for ep in model.ep_info_buffer]  # the last 100 episodes (SB3's Monitor buffer)
    return float(np.mean(returns)), seconds


JAX_SNIPPET = r"""
import json, sys, jax, numpy as np
from jaxplan.agents import make_train, setting_config
length, seeds = int(sys.argv[1]), int(sys.argv[2])
config = setting_config("ppo-lstm", f"corridor-{length}")
keys = jax.vmap(jax.random.key)(np.arange(seeds))
out = jax.jit(jax.vmap(make_train(config)))(keys)
print(json.dumps([float(r) for r in np.asarray(out["return"])]))
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", type=int, nargs="+", default=[3, 10, 20], choices=sorted(STEPS))
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--jax-python", default=PROJECT_PYTHON)
    parser.add_argument("--out", default=str(REPO / "results" / "soap-corridor" / "sb3_recurrent_ppo.json"))
    args = parser.parse_args(argv)
    if args.seeds < 1:
        print("sb3_recurrent_corridor: error: --seeds must be >= 1", file=sys.stderr)
        return 2
    import sb3_contrib
    import stable_baselines3
    import torch

    result = {
        "what": "mean return of the last 100 training episodes, per seed (seeds 0..N-1)",
        "config": "SOAP authors' ppo_lstm.yml corridor-l{L} entries (see module docstring)",
        "provenance": {"git_commit": git_commit(),
                       "command": " ".join(["benchmarks/sb3_recurrent_corridor.py", *sys.argv[1:]])},
        "versions": {"sb3-contrib": sb3_contrib.__version__, "stable-baselines3": stable_baselines3.__version__,
                     "torch": torch.__version__, "python": platform.python_version()},
        "lengths": {},
    }
    for length in args.lengths:
        runs = [recurrent_ppo_return(length, seed) for seed in range(args.seeds)]
        entry = {"total_steps": STEPS[length], "recurrent_ppo": [r for r, _ in runs],
                 "recurrent_ppo_mean": float(np.mean([r for r, _ in runs])),
                 "recurrent_ppo_seconds": [s for _, s in runs]}
        if args.jax_python:
            ours = run_jax_snippet(args.jax_python, JAX_SNIPPET, length, args.seeds)
            if ours is None:
                return 1
            entry.update(jaxplan_ppo_lstm=ours, jaxplan_ppo_lstm_mean=float(np.mean(ours)))
        result["lengths"][str(length)] = entry
        print(f"corridor-{length}: RecurrentPPO {entry['recurrent_ppo_mean']:.2f} "
              f"{[round(r, 2) for r in entry['recurrent_ppo']]}"
              + (f"; jaxplan ppo-lstm {entry['jaxplan_ppo_lstm_mean']:.2f}" if args.jax_python else ""), flush=True)
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
