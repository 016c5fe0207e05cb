"""Benchmark suite module for the option-discovery agents (``soap-corridor``, ``soap-classic``).

Implements jaxplan.runner.api: one configuration = one agent on one setting, all seeds
trained in one vmapped program (``ctx.run_seeds``). Per-seed metrics: ``return`` (mean
of the last 100 training episodes, the thesis' metric), ``greedy_return`` (greedy
evaluation after training), ``episodes`` and ``random_return`` (a uniformly random
policy's mean return over 100 episodes of the same setting, from the seed's own draws: the
0 of the normalised score (score - random) / (best - random), thesis
tab:ppoem/scores_normalised). Extras: the learning curve of every seed, throughput
(environment steps per second summed over seeds, compile time apart) and the full training
configuration.

Variants: "default" for every agent; "authors" for PPOC only, as the thesis authors' code
trains it (``jaxplan.agents.ppoc.PPOCAuthors``).

Preset options (all optional): ``total_steps`` (int, replaces the thesis' budget),
``steps_scale`` (float, multiplies it), ``eval_envs`` (int), ``n_options`` (int).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from jaxplan.agents.config import ALGORITHMS, MUJOCO_TASKS, SETTINGS, TrainConfig, setting_config  # noqa: F401 (the runner reads SETTINGS)
from jaxplan.agents.train import make_train
from jaxplan.errors import ConfigError
from jaxplan.runner.api import Configuration, ConfigurationResult, RunContext

VARIANTS: tuple[str, ...] = ("default", "authors")  # "authors": PPOC only (config.ALGORITHM_VARIANTS)
OPTIONS: dict[str, type] = {"total_steps": int, "steps_scale": float, "eval_envs": int, "n_options": int}
LABELS = {"ppo": "PPO", "ppoc": "PPOC", "soap": "SOAP", "ppoem": "PPOEM", "ppo-lstm": "PPO-LSTM", "dac": "DAC"}


def training_config(algorithm: str, setting: str, options: Mapping[str, Any], variant: str = "default") -> TrainConfig:
    """The thesis' configuration for (algorithm, setting) in form ``variant``, adjusted by
    the preset options."""
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ConfigError(f"unknown option {unknown[0]!r}; allowed: {', '.join(OPTIONS)}")
    for name, value in options.items():
        kind = OPTIONS[name]
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) if kind is float else (
            isinstance(value, int) and not isinstance(value, bool))
        if not ok or value <= 0:
            raise ConfigError(f"option {name} must be a positive {kind.__name__}, got {value!r}")
    overrides: dict[str, Any] = {"variant": variant}
    if "eval_envs" in options:
        overrides["eval_envs"] = int(options["eval_envs"])
    if "n_options" in options:
        overrides["n_options"] = int(options["n_options"])
    config = setting_config(algorithm, setting, **overrides)
    steps = int(options.get("total_steps", config.total_steps))
    steps = max(int(round(steps * float(options.get("steps_scale", 1.0)))), config.rollout_size)
    return config.replace(total_steps=steps).validate()


def validate_configuration(cfg: Configuration) -> None:
    """Raise ConfigError for a bad (algorithm, variant) pair or option before anything runs."""
    training_config(cfg.algorithm, cfg.setting, cfg.options, cfg.variant)


RANDOM_EPISODES = 100


@functools.lru_cache(maxsize=64)
def random_returns(env_name: str, env_kwargs: tuple[tuple[str, Any], ...], seeds: tuple[int, ...],
                   episodes: int = RANDOM_EPISODES) -> tuple[float, ...]:
    """Per seed, the mean undiscounted return of a uniformly random policy
    (``action_space.sample``) over ``episodes`` episodes of the environment. MuJoCo tasks use
    Gymnasium's own C-MuJoCo version (the MJX tasks match it step for step,
    tests/test_mjx_parity.py), which needs no compilation; the others run the JAX
    environment, vmapped over episodes and seeds in one program."""
    if env_name in MUJOCO_TASKS.values():
        import gymnasium

        env = gymnasium.make(env_name, **dict(env_kwargs))
        means = []
        for seed in seeds:
            env.action_space.seed(seed)
            total = 0.0
            for episode in range(episodes):
                env.reset(seed=seed * 100_003 + episode)
                done = False
                while not done:
                    _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
                    total += float(reward)
                    done = terminated or truncated
            means.append(total / episodes)
        env.close()
        return tuple(means)
    import jax
    import jax.numpy as jnp

    from envs import registry

    env, params = registry.make(env_name, **dict(env_kwargs))
    space = env.action_space(params)
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def run(key: jax.Array) -> jax.Array:
        k_reset, k_steps = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, episodes), params)

        def body(carry, k):
            state, alive, total = carry
            k_act, k_env = jax.random.split(k)
            action = jax.vmap(space.sample)(jax.random.split(k_act, episodes))
            _, state, reward, terminated, truncated, _ = step(jax.random.split(k_env, episodes), state, action, params)
            total = total + jnp.where(alive, reward, 0.0)
            return (state, alive & ~(terminated | truncated), total), None

        init = (state, jnp.ones((episodes,), bool), jnp.zeros((episodes,), jnp.float32))
        (_, _, total), _ = jax.lax.scan(body, init, jax.random.split(k_steps, int(params.max_steps)))
        return total.mean()

    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.key(s), 0x5EED))(jnp.asarray(seeds))
    return tuple(float(v) for v in jax.jit(jax.vmap(run))(keys))


def run_configuration(cfg: Configuration, ctx: RunContext) -> ConfigurationResult:
    config = training_config(cfg.algorithm, cfg.setting, cfg.options, cfg.variant)
    ctx.progress(f"{cfg.label}: {config.n_updates} updates of {config.rollout_size} steps, {len(cfg.seeds)} seeds")
    run = ctx.run_seeds(make_train(config), cfg.seeds, seed_batch=cfg.seed_batch)
    out = run.outputs
    randoms = random_returns(config.env, config.env_kwargs, tuple(int(x) for x in cfg.seeds))
    metrics = [
        {"return": float(out["return"][i]), "greedy_return": float(out["greedy_return"][i]),
         "episodes": float(out["episodes"][i]), "random_return": randoms[i]}
        for i in range(len(cfg.seeds))
    ]
    steps = config.n_updates * config.rollout_size
    extras = {
        "total_steps": steps,
        "steps_per_second": steps * len(cfg.seeds) / max(run.run_seconds, 1e-9),
        "steps_per_second_per_seed": steps / max(run.run_seconds, 1e-9),
        "curve_steps": [int(s) for s in np.asarray(out["curve_steps"][0])],
        "curve_return": [[_finite(v) for v in row] for row in np.asarray(out["curve_return"])],
        "config": _jsonable(config),
    }
    return ConfigurationResult(metrics, run.compile_seconds, run.run_seconds, extras=extras)


def _finite(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _jsonable(config: TrainConfig) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        out[f.name] = [list(x) if isinstance(x, tuple) else x for x in v] if isinstance(v, tuple) else v
    return out


def write_artifacts(records: Sequence[Mapping[str, Any]], out_dir: Path, preset_name: str,
                    options: Mapping[str, Any], extras: Mapping[str, Any] | None = None) -> None:
    """One learning-curve PNG per setting: mean over seeds and the min-max band, per agent."""
    if not extras:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_setting: dict[str, list[tuple[str, Mapping[str, Any]]]] = {}
    for label, extra in extras.items():
        algorithm, setting, _ = label.split("/")
        if "curve_return" in extra:
            by_setting.setdefault(setting, []).append((algorithm, extra))
    for setting, runs in by_setting.items():
        fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
        for algorithm, extra in sorted(runs, key=lambda r: ALGORITHMS.index(r[0]) if r[0] in ALGORITHMS else 99):
            steps = np.asarray(extra["curve_steps"], float)
            curves = np.array([[np.nan if v is None else v for v in row] for row in extra["curve_return"]], float)
            with np.errstate(all="ignore"):
                mean = np.nanmean(curves, axis=0)
                low, high = np.nanmin(curves, axis=0), np.nanmax(curves, axis=0)
            line, = ax.plot(steps, mean, label=LABELS.get(algorithm, algorithm), lw=1.5)
            ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2, lw=0)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("episode return (mean of last 100)")
        ax.set_title(f"{setting}: mean and min-max over seeds ({preset_name} preset)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        fig.savefig(Path(out_dir) / f"curves_{setting}.png")
        plt.close(fig)


def format_table(records: Sequence[Mapping[str, Any]], suite: Any, preset_name: str) -> str:
    """The runner's table (measured beside published), then normalised scores (thesis,
    tab:ppoem/scores_normalised): (score - random) / (best - random) per setting, with this
    run's random-policy score; measured scores against the best measured agent, published
    against the best published."""
    from jaxplan.runner.bench import generic_table

    text = generic_table(list(records), suite, preset_name)
    by: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        by.setdefault((r["setting"], r["algorithm"]), []).append(r["metrics"])
    settings = list(dict.fromkeys(r["setting"] for r in records))
    algorithms = [a for a in ALGORITHMS if any(k[1] == a for k in by)]
    if len(algorithms) < 2:  # a score against the best of one agent says nothing
        return text
    randoms = {s: [m.get("random_return") for (s2, _), ms in by.items() if s2 == s for m in ms] for s in settings}
    if not any(v is not None for vs in randoms.values() for v in vs):
        return text
    lines = [
        "",
        "## Normalised scores",
        "",
        "(score - random) / (best - random) per setting; random: a uniformly random policy's mean",
        "return in this run (100 episodes per seed). Measured: this run's means, best = the best",
        "measured agent here; published: the thesis' numbers, best = the best published agent.",
        "",
        "| setting | random | " + " | ".join(f"{LABELS.get(a, a)} measured / published" for a in algorithms) + " |",
        "|---|---|" + "---|" * len(algorithms),
    ]
    for s in settings:
        if not any(v is not None for v in randoms[s]):
            continue  # records from before random_return was measured
        rand = float(np.mean([v for v in randoms[s] if v is not None]))
        measured = {a: float(np.mean([m["return"] for m in by[(s, a)]])) for a in algorithms if (s, a) in by}
        published = {a: suite.published_value(a, s, "default") for a in algorithms}
        published = {a: float(v) for a, v in published.items() if v is not None}

        def norm(values: Mapping[str, float], a: str) -> str:
            if a not in values or not values:
                return "-"
            span = max(values.values()) - rand
            return "-" if span <= 0 else f"{(values[a] - rand) / span:.2f}"

        cells = [f"{norm(measured, a)} / {norm(published, a)}" for a in algorithms]
        lines.append(f"| {s} | {rand:.2f} | " + " | ".join(cells) + " |")
    return text + "\n".join(lines) + "\n"
