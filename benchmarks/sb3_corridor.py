"""Optional: Stable Baselines 3 PPO on the same corridor and budget, for a speed ratio.

Not part of jaxplan (SB3 and torch are never runtime dependencies). Run it from a
separate virtual environment::

    python3.11 -m venv .venv-sb3          # keep it out of git (.gitignore: .venv-sb3/)
    .venv-sb3/bin/pip install -r benchmarks/requirements-sb3.txt
    .venv-sb3/bin/python benchmarks/sb3_corridor.py --length 10 --seeds 3

SB3 trains its PPO (MlpPolicy, the thesis' corridor settings: 1 env, n_steps 64,
batch 256, 10 epochs, gamma 0.99, lambda 1, ent 0, lr 3e-4) on a NumPy corridor with
the semantics of ``envs/corridor.py``, one seed at a time; the script reports its
steps/s (median over seeds, training only). If ``--jax-python`` is given (default: the
project's ``.venv/bin/python``), the same budget is trained with jaxplan's PPO (all seeds
vmapped in one program, compile time excluded) and the ratio is written to
``results/soap-corridor/sb3_speed.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np

REPO = Path(__file__).resolve().parents[1]
PROJECT_PYTHON = str(REPO / ".venv" / "bin" / "python")  # --jax-python's default: where jaxplan is installed
# jaxplan.agents.config.CORRIDOR_STEPS, restated: this venv has neither jaxplan nor flax to import it from
STEPS = {3: 8_000, 10: 40_000, 20: 100_000}


class NumpyCorridor(gymnasium.Env):
    """envs/corridor.py in NumPy: one-hot colours (blue, red, white, yellow, grey)."""

    def __init__(self, length: int = 10):
        self.length = length
        self.observation_space = gymnasium.spaces.Box(0.0, 1.0, (5,), np.float32)
        self.action_space = gymnasium.spaces.Discrete(2)

    def _obs(self):
        if self.position == 0:
            colour = 0 if self.goal_up else 1
        elif self.position < self.length:
            colour = 2
        else:
            colour = 3 if (self.position == self.length) == self.goal_up else 4
        obs = np.zeros(5, np.float32)
        obs[colour] = 1.0
        return obs

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position, self.goal_up = 0, bool(self.np_random.integers(2))
        return self._obs(), {}

    def step(self, action):
        if self.position >= self.length:
            reward = 1.0 if (self.position == self.length) == self.goal_up else -1.0
            return self._obs(), reward, True, False, {}
        if self.position == self.length - 1:
            self.position = self.length if int(action) == 0 else self.length + 1
        else:
            self.position += 1
        return self._obs(), 0.0, False, False, {}


def git_commit() -> str:
    """HEAD of this checkout (the provenance of a result file these scripts write)."""
    return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=REPO).stdout.strip()


def run_jax_snippet(python: str, snippet: str, *args: object):
    """Run ``snippet`` with the project's Python (jaxplan lives there, not in this venv) and
    return the JSON its last output line holds; None (its stderr printed) if it failed."""
    proc = subprocess.run([python, "-c", snippet, *map(str, args)], capture_output=True, text=True, cwd=REPO,
                          env={"JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"})
    if proc.returncode != 0:
        print(proc.stderr[-2000:], file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


def write_json(path: str, result: dict) -> None:
    """Write ``result`` to ``path`` atomically (a temporary file beside it, then a rename)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(out)
    print(f"wrote {out}")


def sb3_steps_per_second(length: int, seed: int, total_steps: int) -> tuple[float, float]:
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    model = PPO("MlpPolicy", NumpyCorridor(length), n_steps=64, batch_size=256, n_epochs=10, gamma=0.99,
                gae_lambda=1.0, ent_coef=0.0, learning_rate=3e-4, seed=seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=total_steps)
    seconds = time.perf_counter() - t0
    returns = [ep["r"] for ep in model.ep_info_buffer]
    return total_steps / seconds, float(np.mean(returns)) if returns else float("nan")


JAX_SNIPPET = r"""
import json, sys, time, jax, numpy as np
from jaxplan.agents import make_train, setting_config
length, seeds = int(sys.argv[1]), int(sys.argv[2])
config = setting_config("ppo", f"corridor-{length}")
keys = jax.vmap(jax.random.key)(np.arange(seeds))
fn = jax.jit(jax.vmap(make_train(config)))
t0 = time.perf_counter(); compiled = fn.lower(keys).compile(); t1 = time.perf_counter()
out = jax.block_until_ready(compiled(keys)); t2 = time.perf_counter()
steps = config.n_updates * config.rollout_size
print(json.dumps({"compile_seconds": t1 - t0, "run_seconds": t2 - t1, "steps_per_seed": steps,
                  "steps_per_second": steps * seeds / (t2 - t1), "return": float(np.mean(out["return"]))}))
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--length", type=int, default=10, choices=sorted(STEPS))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--jax-python", default=PROJECT_PYTHON)
    parser.add_argument("--out", default=str(REPO / "results" / "soap-corridor" / "sb3_speed.json"))
    args = parser.parse_args(argv)
    total = STEPS[args.length]
    sb3 = [sb3_steps_per_second(args.length, seed, total) for seed in range(args.seeds)]
    sb3_sps = statistics.median(s for s, _ in sb3)
    print(f"SB3 PPO corridor-{args.length}: {sb3_sps:.0f} steps/s (median of {args.seeds} seeds), "
          f"returns {[round(r, 2) for _, r in sb3]}")
    result = {"length": args.length, "total_steps": total, "seeds": args.seeds,
              "sb3": {"steps_per_second_median": sb3_sps, "per_seed": [s for s, _ in sb3],
                      "returns": [r for _, r in sb3]}}
    if args.jax_python:
        jax_result = run_jax_snippet(args.jax_python, JAX_SNIPPET, args.length, args.seeds)
        if jax_result is None:
            return 1
        result["jaxplan"] = jax_result
        result["speed_ratio_jax_vs_sb3"] = jax_result["steps_per_second"] / sb3_sps
        result["speed_ratio_per_seed"] = (jax_result["steps_per_second"] / args.seeds) / sb3_sps
        print(f"jaxplan PPO corridor-{args.length}: {jax_result['steps_per_second']:.0f} steps/s summed over "
              f"{args.seeds} vmapped seeds (compile {jax_result['compile_seconds']:.1f}s excluded): "
              f"{result['speed_ratio_jax_vs_sb3']:.1f}x SB3")
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
