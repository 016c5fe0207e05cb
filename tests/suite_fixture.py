"""A tiny suite module for the runner tests: 'training' is a few steps of noisy SGD on a
quadratic, so the numbers depend on the seed, the algorithm and the options."""

from __future__ import annotations

import os
import signal
import time

import jax
import jax.numpy as jnp

from jaxplan.errors import ConfigError
from jaxplan.runner.api import ConfigurationResult

ALGORITHMS = ("sgd", "momentum")
SETTINGS = ("easy", "hard")
VARIANTS = ("a", "b")


def make_train(algorithm: str, setting: str, steps: int):
    scale = 1.0 if setting == "easy" else 4.0
    beta = 0.0 if algorithm == "sgd" else 0.9

    def train(key):
        x0 = jax.random.normal(key, (8,)) * scale

        def body(carry, k):
            x, v = carry
            g = 2 * x + 0.1 * jax.random.normal(k, x.shape)
            v = beta * v + g
            return (x - 0.05 * v, v), jnp.sum(x**2)

        (x, _), losses = jax.lax.scan(body, (x0, jnp.zeros_like(x0)), jax.random.split(key, steps))
        return {"loss": jnp.sum(x**2), "first_loss": losses[0]}

    return train


def run_configuration(cfg, ctx):
    steps = cfg.options.get("steps", 10)
    if not isinstance(steps, int) or steps < 1:
        raise ConfigError(f"option steps must be a positive integer, got {steps!r}")
    crash = os.environ.get("JAXPLAN_TEST_CRASH_AT")
    if crash and cfg.label == crash:
        raise KeyboardInterrupt
    if cfg.label == os.environ.get("JAXPLAN_TEST_SIGTERM_AT"):
        os.kill(os.getpid(), signal.SIGTERM)
    if cfg.label == os.environ.get("JAXPLAN_TEST_STALL_AT"):  # a deadlock's signature: no CPU used
        time.sleep(120)
    marker = os.environ.get("JAXPLAN_TEST_MARKER")
    if marker:
        with open(marker, "a") as f:
            f.write(cfg.label + "\n")
    run = ctx.run_seeds(make_train(cfg.algorithm, cfg.setting, steps), cfg.seeds, seed_batch=cfg.seed_batch)
    metrics = [{"loss": float(run.outputs["loss"][i]), "first_loss": float(run.outputs["first_loss"][i])}
               for i in range(len(cfg.seeds))]
    if cfg.label == os.environ.get("JAXPLAN_TEST_NAN_AT"):  # a diverged first seed
        metrics[0]["loss"] = float("nan")
    return ConfigurationResult(metrics, run.compile_seconds, run.run_seconds, extras={"steps": steps})
