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
``steps_scale`` (float, multiplies it), ``eval_envs`` (int), ``n_options`` (int) and, for
the MuJoCo settings, ``backend`` ("mjx" or "c": the physics engine, envs/mjx/c_physics.py;
default MJX on accelerators, C on a CPU). The backend that ran is in each record's
configuration (``env_kwargs``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from jaxplan.agents.config import ALGORITHMS, MUJOCO_TASKS, SETTINGS, TrainConfig, setting_config  # noqa: F401 (the runner reads SETTINGS)
from jaxplan.agents import saved
from jaxplan.agents.train import make_train
from jaxplan.errors import ConfigError
from jaxplan.runner import report, stats
from jaxplan.runner.api import Configuration, ConfigurationResult, RunContext

VARIANTS: tuple[str, ...] = ("default", "authors")  # "authors": PPOC only (config.ALGORITHM_VARIANTS)
OPTIONS: dict[str, type] = {"total_steps": int, "steps_scale": float, "eval_envs": int, "n_options": int}
LABELS = {"ppo": "PPO", "ppoc": "PPOC", "soap": "SOAP", "ppoem": "PPOEM", "ppo-lstm": "PPO-LSTM", "dac": "DAC", "a2c": "A2C"}


def training_config(algorithm: str, setting: str, options: Mapping[str, Any], variant: str = "default") -> TrainConfig:
    """The thesis' configuration for (algorithm, setting) in form ``variant``, adjusted by
    the preset options."""
    unknown = sorted(set(options) - set(OPTIONS) - {"backend"})
    if unknown:
        raise ConfigError(f"unknown option {unknown[0]!r}; allowed: {', '.join(OPTIONS)}, backend")
    options = dict(options)
    backend = options.pop("backend", None)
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
    if setting in MUJOCO_TASKS:
        overrides["env_kwargs"] = (("backend", mujoco_backend(backend)),)
    elif backend is not None:
        raise ConfigError(f"option backend applies to the MuJoCo settings only ({', '.join(MUJOCO_TASKS)}), not {setting}")
    config = setting_config(algorithm, setting, **overrides)
    steps = int(options.get("total_steps", config.total_steps))
    steps = max(int(round(steps * float(options.get("steps_scale", 1.0)))), config.rollout_size)
    return config.replace(total_steps=steps).validate()


def config_of(cfg: Configuration) -> TrainConfig:
    """The training config of a configuration of this suite."""
    return training_config(cfg.algorithm, cfg.setting, cfg.options, cfg.variant)


def evaluate_saved(run_dir: Path, label: str, *, cache_dir: Path, episodes_seed: int | None = None) -> dict[str, Any]:
    """``jaxplan evaluate``: the saved agents' greedy returns (``saved.evaluate_saved``);
    nothing is read from ``cache_dir``."""
    return saved.evaluate_saved(run_dir, label, config_of, episodes_seed)


def render_saved(run_dir: Path, label: str, out_dir: Path, *, cache_dir: Path, episodes_seed: int | None = None) -> list[Path]:
    """``jaxplan render``: an MP4 of one greedy episode of the first seed's saved agent."""
    from jaxplan.runner.video import write_mp4

    frames, _ = saved.episode_frames(run_dir, label, config_of, 0, episodes_seed)
    return [write_mp4(Path(out_dir) / f"{label.replace('/', '__')}.mp4", frames)]


def mujoco_backend(backend: Any) -> str:
    """The physics backend of a MuJoCo setting: ``backend`` or the machine's default."""
    from envs.mjx.base import BACKENDS, check_backend

    if backend is not None and backend not in BACKENDS:
        raise ConfigError(f"option backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    return check_backend(backend)


def resume_options(cfg: Configuration) -> dict[str, Any]:
    """What a configuration runs with (the runner's resume key): the preset options, with a
    MuJoCo setting's backend resolved when the preset names none, so that a sweep resumed
    on another kind of machine does not reuse configurations the other engine ran, and the
    whole training config, so that one resumed after a change of the setting's
    hyperparameters (``setting_config``) is run again rather than kept."""
    options = dict(cfg.options)
    if cfg.setting in MUJOCO_TASKS and "backend" not in options:
        options["backend"] = mujoco_backend(None)
    options["training"] = dataclasses.asdict(config_of(cfg))
    return options


def validate_configuration(cfg: Configuration) -> None:
    """Raise ConfigError for a bad (algorithm, variant) pair or option before anything runs."""
    config_of(cfg)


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

        env = gymnasium.make(env_name, **{k: v for k, v in env_kwargs if k != "backend"})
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
    config = config_of(cfg)
    ctx.progress(f"{cfg.label}: {config.n_updates} updates of {config.rollout_size} steps, {len(cfg.seeds)} seeds")
    run = ctx.run_seeds(make_train(config), cfg.seeds, seed_batch=cfg.seed_batch)
    out = dict(run.outputs)
    saved.keep(ctx.out_dir, cfg, out.pop("model"))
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


def curve_rows(extra: Mapping[str, Any], seeds: Sequence[int]):
    """curves.csv rows of one configuration: per seed, the mean return of the last 100
    training episodes at each curve step (environment steps)."""
    for seed, row in zip(seeds, extra.get("curve_return") or ()):
        for step, value in zip(extra.get("curve_steps") or (), row):
            if value is not None:
                yield seed, int(step), "return", value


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
    """One learning-curve PNG per setting: per agent, the mean over seeds and its pointwise
    95% bootstrap band (``jaxplan.runner.stats.curve_band``)."""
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
        seeds = set()
        for algorithm, extra in sorted(runs, key=lambda r: ALGORITHMS.index(r[0]) if r[0] in ALGORITHMS else 99):
            steps = np.asarray(extra["curve_steps"], float)
            curves = np.array([[np.nan if v is None else v for v in row] for row in extra["curve_return"]], float)
            seeds.add(curves.shape[0])
            mean, low, high = stats.curve_band(curves)
            line, = ax.plot(steps, mean, label=LABELS.get(algorithm, algorithm), lw=1.5)
            ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2, lw=0)
        n = f"{min(seeds)}-{max(seeds)}" if len(seeds) > 1 else str(next(iter(seeds)))
        ax.set_xlabel("environment steps")
        ax.set_ylabel("episode return (mean of last 100)")
        ax.set_title(f"{setting}: mean over {n} seeds, {stats.CONFIDENCE:.0%} bootstrap band ({preset_name} preset)",
                     fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        fig.savefig(Path(out_dir) / f"curves_{setting}.png")
        plt.close(fig)


def normalised_scores(records: Sequence[Mapping[str, Any]]) -> tuple[dict[str, dict[str, list[float]]], dict[str, tuple[float, str, float]]]:
    """Per-seed normalised scores (thesis, tab:ppoem/scores_normalised): (return - random) /
    (best - random) per setting, random = this run's random-policy mean return (over all
    its records of the setting), best = the best agent's mean return here. Returns
    ({algorithm: {setting: scores}}, {setting: (random, best agent, best mean)}); settings
    without a random return (records from before it was measured) or where no agent beats
    random are left out."""
    by: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        if r["variant"] == "default":
            by.setdefault((r["setting"], r["algorithm"]), []).append(r["metrics"])
    scores: dict[str, dict[str, list[float]]] = {}
    anchors: dict[str, tuple[float, str, float]] = {}
    for s in dict.fromkeys(k[0] for k in by):
        rand = [m.get("random_return") for (s2, _), ms in by.items() if s2 == s for m in ms]
        rand = [float(v) for v in rand if v is not None]
        means = {a: float(np.mean(vals)) for (s2, a), ms in by.items() if s2 == s
                 if (vals := [m["return"] for m in ms if m.get("return") is not None])}
        if not rand or not means:
            continue
        random_mean = float(np.mean(rand))
        best = max(means, key=means.get)
        span = means[best] - random_mean
        if span <= 0:
            continue
        anchors[s] = (random_mean, best, means[best])
        for (s2, a), ms in by.items():
            if s2 == s:
                scores.setdefault(a, {})[s] = [(m["return"] - random_mean) / span for m in ms if m.get("return") is not None]
    order = {a: i for i, a in enumerate(ALGORITHMS)}
    return dict(sorted(scores.items(), key=lambda kv: order.get(kv[0], 99))), anchors


def profile_scores(records: Sequence[Mapping[str, Any]], suite: Any) -> tuple[dict[str, list[list[float]]], str]:
    """The performance profile's scores: normalised scores per agent and setting (the table
    metric where there are no normalised scores)."""
    scores, _ = normalised_scores(records)
    if len(scores) < 2:
        return report.default_profile_scores(records, suite)
    return {a: list(t.values()) for a, t in scores.items()}, "normalised score"


def format_table(records: Sequence[Mapping[str, Any]], suite: Any, preset_name: str,
                 ran_options: Mapping[str, Any] | None = None) -> str:
    """The runner's table (measured beside published, intervals, probability of
    improvement), then normalised scores (thesis, tab:ppoem/scores_normalised) per agent
    and setting with intervals, aggregated over settings (mean and IQM), beside the thesis'
    own normalised scores."""
    text = report.generic_table(list(records), suite, preset_name, ran_options)
    scores, anchors = normalised_scores(records)
    if len(scores) < 2:  # a score against the best of one agent says nothing
        return text
    settings = list(anchors)
    pct = f"{stats.CONFIDENCE:.0%}"
    lines = [
        "",
        "## Normalised scores",
        "",
        "Per seed, (return - random) / (best - random) in each setting: random = a uniformly random",
        "policy's mean return in this run (100 episodes per seed), best = the best agent's mean return",
        f"here, so the best agent's mean is 1. Cells: measured mean [{pct} bootstrap interval] / the",
        "thesis' own normalised score (its tab:ppoem/scores_normalised, best = the thesis' best agent).",
        f"Over settings: the mean and the IQM of an agent's normalised seeds pooled over the settings,",
        f"with {pct} stratified bootstrap intervals (seeds resampled within each setting), beside the",
        "thesis' average over its settings (†: the thesis' average over these settings only, where",
        "this run has fewer settings than the thesis). * fewer than 5 seeds: the interval is wide.",
        "",
        "Random return / best agent (its mean return): " + "; ".join(
            f"{s} {anchors[s][0]:.2f} / {LABELS.get(anchors[s][1], anchors[s][1])} ({anchors[s][2]:.2f})" for s in settings) + ".",
        "",
        "| agent | seeds | " + " | ".join(settings) + f" | mean over settings [{pct} CI] | IQM [{pct} CI] | thesis mean |",
        "|---|---|" + "---|" * (len(settings) + 3),
    ]
    for a, per_setting in scores.items():
        cells = []
        for s in settings:
            v = per_setting.get(s, [])
            if not v:
                cells.append("-")
                continue
            m, lo, hi = stats.interval([v])
            ci = report.interval_text(lo, hi, len(v), 1.0, 2)
            pub = suite.published_normalised_value(a, s)
            cells.append(f"{m:.2f}" + (f" {ci}" if ci != "-" else "") + f" / {'-' if pub is None else f'{pub:.2f}'}")
        tasks = [per_setting[s] for s in settings if per_setting.get(s)]
        n = min(len(t) for t in tasks)
        aggregate = []
        for statistic in ("mean", "iqm"):
            m, lo, hi = stats.interval(tasks, statistic)
            ci = report.interval_text(lo, hi, n, 1.0, 2)
            aggregate.append(f"{m:.2f}" + (f" {ci}" if ci != "-" else ""))
        seeds = sorted({len(t) for t in tasks})
        lines.append(f"| {LABELS.get(a, a)} | {'-'.join(map(str, seeds))} | " + " | ".join(cells + aggregate)
                     + f" | {_thesis_mean(suite, a, settings)} |")
    return text + "\n".join(lines) + "\n"


def _thesis_mean(suite: Any, algorithm: str, settings: Sequence[str]) -> str:
    """The thesis' class average of ``algorithm`` where this run has all the thesis'
    settings; else its average over ``settings`` (marked †); "-" without numbers."""
    table = suite.published_normalised.get(algorithm, {})
    thesis_settings = {s for s in table if s != "mean"}
    if thesis_settings and thesis_settings <= set(settings) and "mean" in table:
        return f"{float(table['mean']):.2f}"
    here = [v for s in settings if (v := suite.published_normalised_value(algorithm, s)) is not None]
    return f"{float(np.mean(here)):.2f} †" if here else "-"
