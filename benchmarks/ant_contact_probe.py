"""Does Ant-v5's contact term explain the gap to the thesis' Ant scores
(results/soap-mujoco/NOTES.md, "Ant without the contact terms")?

    python -m benchmarks.ant_contact_probe [--algorithm ppo] [--seeds 3] [--steps 1000000]

Gymnasium's Ant-v5 puts the clipped external contact forces in the observation (78 of its
105 numbers) and charges a contact cost; under MuJoCo 2 (Ant-v3, which the thesis' runs
used) those forces read as zeros, so the v3 task had neither. This trains one agent of the
soap-mujoco cpu preset, with the preset's own configuration (``jaxplan.agents.suite.
training_config``: rl-zoo's tuned entry, C MuJoCo) and the same seeds and program
(``run_seeds``), on Ant-v5 with ``include_cfrc_ext_in_observation=False`` and
``contact_cost_weight=0``, and prints each seed's return (mean of the last 100 training
episodes, the table's metric) beside the greedy return.
"""

from __future__ import annotations

import argparse

import numpy as np

from jaxplan.agents.config import TrainConfig
from jaxplan.agents.suite import training_config
from jaxplan.agents.train import make_train
from jaxplan.runner.seeds import run_seeds
from jaxplan.runner.suites import load_suite

V3_LIKE = (("include_cfrc_ext_in_observation", False), ("contact_cost_weight", 0.0))


def probe_config(algorithm: str, steps: int) -> TrainConfig:
    """The soap-mujoco cpu preset's configuration of ``algorithm`` on Ant at ``steps``
    steps, on Ant-v5 without the contact terms (``V3_LIKE``)."""
    options = {**load_suite("soap-mujoco").presets["cpu"].options, "total_steps": steps}
    config = training_config(algorithm, "ant", options)
    return config.replace(env_kwargs=tuple(config.env_kwargs) + V3_LIKE).validate()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--algorithm", default="ppo")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=1_000_000)
    args = ap.parse_args()
    config = probe_config(args.algorithm, args.steps)
    print(f"{args.algorithm} on Ant-v5 {dict(config.env_kwargs)}: {config.n_updates} updates of "
          f"{config.rollout_size} steps, seeds 0-{args.seeds - 1}", flush=True)
    run = run_seeds(make_train(config), list(range(args.seeds)), report=lambda m: print("  " + m, flush=True))
    ret, greedy = np.asarray(run.outputs["return"]), np.asarray(run.outputs["greedy_return"])
    print(f"return {ret.mean():.1f} (seeds {', '.join(f'{x:.1f}' for x in ret)}); greedy "
          f"{greedy.mean():.1f} ({', '.join(f'{x:.1f}' for x in greedy)}); compile {run.compile_seconds:.0f} s, "
          f"run {run.run_seconds:.0f} s")


if __name__ == "__main__":
    main()
