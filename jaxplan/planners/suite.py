"""Benchmark suites calvin-2d, calvin-ablation and calvin-collisions (jaxplan.runner.api).

One configuration = (planner, setting, variant) trained for all seeds at once:

- planner: ``vin``, ``gppn``, ``calvin``; setting: ``fully-observable``,
  ``partially-observable``, ``embodied`` (``envs.navigation`` modes);
- variant: ``standard`` / ``reweighted`` (the loss), or for CALVIN's loss ablation
  ``lq+lp+la``, ``lq+lp``, ``lq+la`` (the loss terms kept, with the reweighted loss, as in
  the thesis' ablation table whose full-loss number is the reweighted one).

Data: ``train_mazes`` training and ``val_mazes`` validation mazes with one expert path each
(``envs.datasets.load_or_make_dataset``, cached in the run's cache folder), ``test_mazes``
fresh tasks (``envs.datasets.sample_tasks``) for the rollouts; all from ``data_seed`` and
shared by the seeds, which vary the initialisation and the sample order.

Seeds run as one vmapped program per epoch (``cfg.seed_batch`` seeds at a time, the
preset's seed count by default: ``jaxplan.runner.seeds.map_seed_batches``); after every
epoch the stacked training state is
saved under ``cache_dir/checkpoints/planners`` (keyed by configuration and seeds), so a
killed run resumes at its last finished epoch (a ``--fresh`` run ignores it); the file is
deleted once the configuration is done. (The seeds are vmapped here rather than through
``ctx.run_seeds``, so that the state can be saved between epochs; they are not sharded over
several devices.)

Metrics per seed: ``success`` and ``spl`` (fractions), ``collision_share`` (fully
observable only, else None), ``val_loss`` and ``best_epoch`` (1-based) of the selected
parameters, and the measured wall seconds, for all seeds together (so equal across seeds),
per training epoch (``epoch_seconds``: the updates, the validation loss and any curve
rollouts) and per ``rollout_batch`` test episodes (``rollout_batch_seconds``: the test
rollouts' time over ceil(test_mazes / rollout_batch)).

Options (``[presets.NAME.options]``; sub-tables named after a setting, then a planner, then
``[PLANNER.SETTING]``, override them in that order):
train_mazes, val_mazes, test_mazes, curve_mazes (rollouts after every epoch for the training
curve, 0 for none), epochs, batch_size, batching ("time-step", the default, or "episode":
whole fully observable episodes of about batch_size samples a batch, one planner call per
episode: ``training``), hidden, iterations, learning_rate, lr_schedule
("constant", the default, or "cosine" decay to 0 over the run), rollout_batch, max_steps,
data_seed, gppn_kernel, vin_q_channels, maze_cells (7: 15x15 grids), min_moves (15),
visibility ("ray", the default, or "shadow", the reference code's view rule: ``envs.visibility``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import datasets
from envs.maze import embodied_expert_trajectory, expert_trajectory
from envs.navigation import FULLY_OBSERVABLE, MODES
from envs.visibility import VISIBILITY_RULES
from jaxplan.code_digest import KERNEL_MODULES, NATIVE_SOURCES, source_digest
from jaxplan.errors import ConfigError, UserError
from jaxplan.planners import saved
from jaxplan.planners import training as tr
from jaxplan.planners.data import Samples, make_samples
from jaxplan.planners.models import ALGORITHMS as _ALGORITHMS
from jaxplan.runner.api import Configuration, ConfigurationResult, RunContext
from jaxplan.runner.models import read_tree, write_tree
from jaxplan.runner.seeds import first_seed_batch, map_seed_batches, seed_keys

ALGORITHMS = _ALGORITHMS
SETTINGS = MODES
LOSS_VARIANTS = {"standard": ("standard", ("lq", "lp", "la")), "reweighted": ("reweighted", ("lq", "lp", "la")),
                 "lq+lp+la": ("reweighted", ("lq", "lp", "la")), "lq+lp": ("reweighted", ("lq", "lp")),
                 "lq+la": ("reweighted", ("lq", "la"))}
VARIANTS = tuple(LOSS_VARIANTS)

CHECKPOINT_VERSION = 3  # 2: VIN with the reference (PyTorch) initialisers and its q biases; 3: orbax folders
# The code a training state depends on (models, losses, samples, environment, data splits,
# kernels, dataset generator): its digest is part of the checkpoint key (jaxplan.code_digest).
TRAINING_MODULES = tuple(sorted(set((
    "jaxplan.planners.suite", "jaxplan.planners.training", "jaxplan.planners.models", "jaxplan.planners.losses",
    "jaxplan.planners.data", "jaxplan.planners.rollout", "envs.navigation", "envs.visibility", "envs.loop_rule",
    "envs.bits", "envs.hashing") + KERNEL_MODULES + datasets.GENERATOR_MODULES)))
DATA_OPTIONS = {"train_mazes": 4000, "val_mazes": 1000, "test_mazes": 1000, "curve_mazes": 0, "data_seed": 0,
                "maze_cells": datasets.MAZE_CELLS, "min_moves": datasets.MIN_EXPERT_MOVES}
CONFIG_OPTIONS = ("epochs", "batch_size", "batching", "hidden", "iterations", "learning_rate", "lr_schedule",
                  "rollout_batch", "max_steps", "gppn_kernel", "vin_q_channels", "visibility")
_INT_OPTIONS = {"epochs", "batch_size", "hidden", "iterations", "rollout_batch", "max_steps", "gppn_kernel",
                "vin_q_channels", *DATA_OPTIONS}


def _options_for(cfg: Configuration) -> dict[str, Any]:
    """The preset options with the configuration's sub-tables over them
    (``Configuration.layered_options``); names and values checked."""
    merged = cfg.layered_options(ALGORITHMS, SETTINGS)
    allowed = set(DATA_OPTIONS) | set(CONFIG_OPTIONS)
    for k, v in merged.items():
        if k not in allowed:
            raise ConfigError(f"{cfg.suite}: unknown option {k!r}; allowed: {', '.join(sorted(allowed))}")
        if k in _INT_OPTIONS and (isinstance(v, bool) or not isinstance(v, int) or v < (0 if k in ("curve_mazes", "data_seed") else 1)):
            raise ConfigError(f"{cfg.suite}: option {k} must be a {'non-negative' if k in ('curve_mazes', 'data_seed') else 'positive'} integer, got {v!r}")
        if k == "visibility" and v not in VISIBILITY_RULES:
            raise ConfigError(f"{cfg.suite}: option visibility must be one of {', '.join(VISIBILITY_RULES)}, got {v!r}")
        if k == "batching" and v not in tr.BATCHINGS:
            raise ConfigError(f"{cfg.suite}: option batching must be one of {', '.join(tr.BATCHINGS)}, got {v!r}")
        if k == "lr_schedule" and v not in tr.LR_SCHEDULES:
            raise ConfigError(f"{cfg.suite}: option lr_schedule must be one of {', '.join(tr.LR_SCHEDULES)}, got {v!r}")
        if k == "learning_rate" and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise ConfigError(f"{cfg.suite}: option learning_rate must be a positive number, got {v!r}")
    return merged


def resume_options(cfg: Configuration) -> dict[str, Any]:
    """What a configuration runs with (the runner's resume key): the preset options with the
    setting's and planner's sub-tables applied, so editing one planner's options redoes
    only that planner's configurations."""
    return _options_for(cfg)


def planner_config(cfg: Configuration) -> tuple[tr.PlannerConfig, dict[str, int]]:
    """(PlannerConfig, data sizes) of a configuration."""
    if cfg.algorithm not in ALGORITHMS or cfg.setting not in SETTINGS or cfg.variant not in VARIANTS:
        raise ConfigError(f"{cfg.label}: unknown configuration; planners {ALGORITHMS}, settings {SETTINGS}, variants {VARIANTS}")
    if cfg.variant in ("lq+lp+la", "lq+lp", "lq+la") and cfg.algorithm != "calvin":
        raise ConfigError(f"{cfg.label}: the loss-term variants apply to calvin only (vin and gppn have only L_Q)")
    opts = _options_for(cfg)
    loss, terms = LOSS_VARIANTS[cfg.variant]
    fields = {k: opts[k] for k in CONFIG_OPTIONS if k in opts}
    if "learning_rate" in fields:
        fields["learning_rate"] = float(fields["learning_rate"])
    config = tr.PlannerConfig(algorithm=cfg.algorithm, setting=cfg.setting, loss=loss, loss_terms=terms, **fields).resolved()
    data = {k: int(opts.get(k, d)) for k, d in DATA_OPTIONS.items()}
    return config, data


# ------------------------------------------------------------------------------ data


def load_data(config: tr.PlannerConfig, data: Mapping[str, int], cache_dir: Path) -> tuple[Samples, Samples, Any, Any]:
    """Training and validation samples, test levels and curve levels (or None)."""
    embodied = config.embodied
    env = config.env()
    seed = data["data_seed"]
    cache = Path(cache_dir) / "datasets"
    size = dict(height_cells=data["maze_cells"], width_cells=data["maze_cells"], min_moves=data["min_moves"], embodied=embodied)
    train_set = datasets.load_or_make_dataset(3 * seed, data["train_mazes"], cache_dir=cache, **size)
    val_set = datasets.load_or_make_dataset(3 * seed + 1, data["val_mazes"], cache_dir=cache, **size)
    test_key, curve_key = jax.random.split(jax.random.key(3 * seed + 2))
    test = datasets.sample_tasks(test_key, data["test_mazes"], **size)
    curve = datasets.sample_tasks(curve_key, data["curve_mazes"], **size) if data["curve_mazes"] else None
    as_levels = lambda t: None if t is None else (t.walls, t.start, t.target)
    return make_samples(env, train_set), make_samples(env, val_set), as_levels(test), as_levels(curve)


# ------------------------------------------------------------------------------ checkpoints


def checkpoint_path(cache_dir: Path, config: tr.PlannerConfig, data: Mapping[str, int], seeds: tuple[int, ...],
                    seed_batch: int | None = None) -> Path:
    key = json.dumps({"version": CHECKPOINT_VERSION, "config": dataclasses.asdict(config), "data": dict(data),
                      "seeds": list(seeds), "seed_batch": seed_batch or len(seeds),
                      "datasets": datasets.FORMAT_VERSION, "code": source_digest(TRAINING_MODULES, NATIVE_SOURCES)},
                     sort_keys=True, default=str)
    digest = hashlib.sha256(key.encode()).hexdigest()[:20]
    return Path(cache_dir) / "checkpoints" / "planners" / f"{config.algorithm}-{config.setting}-{digest}"


def save_checkpoint(path: Path, state: tr.TrainState, history: list[dict[str, list[float]]],
                    segments: Sequence[Mapping[str, Any]] = ()) -> None:
    """The stacked state, the per-epoch history and the training segments (which invocation
    ran which epochs: ``add_segment``) as one ``jaxplan.runner.models.write_tree`` folder,
    replaced whole."""
    write_tree(path, state, {"history": history, "segments": list(segments)})


def load_checkpoint(path: Path, template: tr.TrainState) -> tuple[tr.TrainState, list[dict[str, list[float]]],
                                                                  list[dict[str, Any]]] | None:
    """The saved state (shaped like ``template``), history and training segments, or None
    if absent or not this state's."""
    if not path.exists():
        return None
    try:
        state, meta = read_tree(path, template)
    except UserError:
        return None
    return jax.tree.map(jnp.asarray, state), meta["history"], meta["segments"]


def remove_checkpoint(path: Path) -> None:
    """Delete a finished configuration's checkpoint (``save_checkpoint``)."""
    shutil.rmtree(path, ignore_errors=True)


def resume(ctx: RunContext, path: Path, state: tr.TrainState) -> tuple[tr.TrainState, list, list]:
    """(state, history, segments): the checkpoint at ``path`` when there is a usable one and
    the run is not ``--fresh`` (said in the progress), else ``state`` with no epochs."""
    restored = None if ctx.fresh else load_checkpoint(path, state)
    if restored is None:
        return state, [], []
    ctx.progress(f"resumed from {path.name} after epoch {len(restored[1])}")
    return restored


def add_segment(segments: list[dict[str, Any]], segment: Mapping[str, Any], epoch: int) -> list[dict[str, Any]]:
    """``segments`` with 1-based ``epoch`` credited to the invocation ``segment``
    (``jaxplan.runner.provenance.segment``): the last entry's epoch range grows when it is
    the same invocation, else a new entry ``{**segment, "epochs": [epoch, epoch]}`` starts."""
    if segments and {k: v for k, v in segments[-1].items() if k != "epochs"} == dict(segment):
        return segments[:-1] + [{**segments[-1], "epochs": [segments[-1]["epochs"][0], epoch]}]
    return segments + [{**segment, "epochs": [epoch, epoch]}]


# ------------------------------------------------------------------------------ running


def curve_rows(extra: Mapping[str, Any], seeds: Sequence[int]):
    """curves.csv rows of one configuration: per seed and epoch, the validation loss and
    (with curve mazes) the success rate; results from before per-seed curves were kept give
    the mean over seeds, with seed "mean"."""
    per_seed, curve = extra.get("curve_per_seed"), extra.get("curve") or {}
    epochs = curve.get("epoch") or ()
    for metric in ("val_loss", "success"):
        rows = (per_seed or {}).get(metric)
        pairs = zip(seeds, rows) if rows is not None else ([("mean", curve[metric])] if curve.get(metric) else [])
        for seed, row in pairs:
            for epoch, value in zip(epochs, row):
                if value is not None and math.isfinite(value):
                    yield seed, epoch, metric, value


def timed_compile(fn, *args):
    """(``jax.jit(fn)`` compiled for ``args``, the seconds compiling took)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def run_configuration(cfg: Configuration, ctx: RunContext) -> ConfigurationResult:
    config, data = planner_config(cfg)
    t0 = time.perf_counter()
    train_samples, val_samples, test_levels, curve_levels = load_data(config, data, Path(ctx.cache_dir))
    ctx.progress(f"data: {train_samples.num_samples} training / {val_samples.num_samples} validation samples, "
                 f"{data['test_mazes']} test mazes ({time.perf_counter() - t0:.1f}s)")

    seeds = tuple(cfg.seeds)
    width = cfg.seed_batch or len(seeds)  # seeds per compiled program (runner.seeds.map_seed_batches)
    raw_keys = seed_keys(seeds)
    init = jax.jit(jax.vmap(lambda k: tr.init_state(jax.random.wrap_key_data(k), config, train_samples.maps[0])))
    state = map_seed_batches(init, raw_keys, width=width)
    ckpt = checkpoint_path(Path(ctx.cache_dir), config, data, seeds, width)
    state, history, segments = resume(ctx, ckpt, state)

    epoch_fn = jax.vmap(lambda s, trs, vas, cl: tr.train_epoch(s, config, trs, vas, cl), in_axes=(0, None, None, None))
    compile_s = 0.0
    if len(history) < config.epochs:
        epoch_compiled, compile_s = timed_compile(epoch_fn, first_seed_batch(state, width), train_samples,
                                                   val_samples, curve_levels)
    epoch_seconds: list[float] = []
    for epoch in range(len(history), config.epochs):
        t = time.perf_counter()
        state, m = map_seed_batches(epoch_compiled, state, train_samples, val_samples, curve_levels, width=width)
        m = jax.device_get(m)
        epoch_seconds.append(time.perf_counter() - t)
        history.append({k: np.asarray(getattr(m, k), np.float64).tolist() for k in ("train_loss", "val_loss", "val_accuracy", "curve_success")})
        segments = add_segment(segments, getattr(ctx, "segment", {}), epoch + 1)
        save_checkpoint(ckpt, state, history, segments)
        curve = np.nanmean(m.curve_success) if data["curve_mazes"] else None
        ctx.progress(f"epoch {epoch + 1}/{config.epochs}: val loss {np.mean(m.val_loss):.4f}, val accuracy "
                     f"{np.mean(m.val_accuracy):.3f}" + (f", success {curve:.3f}" if curve is not None else "")
                     + f" ({epoch_seconds[-1]:.1f}s)")

    eval_fn = jax.vmap(lambda p, lv: tr.evaluate(p, config, *lv), in_axes=(0, None))
    eval_compiled, c = timed_compile(eval_fn, first_seed_batch(state.best_params, width), test_levels)
    compile_s += c
    t = time.perf_counter()
    ev = jax.device_get(map_seed_batches(eval_compiled, state.best_params, test_levels, width=width))
    eval_s = rollout_s = time.perf_counter() - t
    num_batches = -(-data["test_mazes"] // min(config.rollout_batch, data["test_mazes"]))

    collisions = None
    if config.setting == FULLY_OBSERVABLE:
        walls, _, target = test_levels
        col_fn = jax.vmap(lambda p, w, tg: tr.collision_share(tr.scores_on_full_maps(p, config, w, tg), w), in_axes=(0, None, None))
        col_compiled, c = timed_compile(col_fn, first_seed_batch(state.best_params, width), walls, target)
        compile_s += c
        t = time.perf_counter()
        collisions = np.asarray(map_seed_batches(col_compiled, state.best_params, walls, target, width=width))
        eval_s += time.perf_counter() - t

    train_s = float(np.sum(epoch_seconds))
    sec_epoch = float(np.mean(epoch_seconds)) if epoch_seconds else None
    sec_batch = rollout_s / num_batches
    metrics = []
    for i in range(len(seeds)):
        metrics.append({
            "success": float(ev.success[i]),
            "spl": float(ev.spl[i]),
            "collision_share": None if collisions is None else float(collisions[i]),
            "val_loss": float(state.best_val_loss[i]),
            "best_epoch": int(state.best_epoch[i]) + 1,
            "epoch_seconds": sec_epoch,
            "rollout_batch_seconds": float(sec_batch),
        })
    extras = {
        "config": {k: v for k, v in dataclasses.asdict(config).items()},
        "data": dict(data),
        "train_samples": train_samples.num_samples,
        "timing": {"seconds_per_epoch": sec_epoch, "epochs_timed": len(epoch_seconds),
                   "seconds_per_rollout_batch": sec_batch, "rollout_batch": min(config.rollout_batch, data["test_mazes"]),
                   "evaluation_seconds": eval_s, "compile_seconds": compile_s},
        "curve": {
            "epoch": list(range(1, len(history) + 1)),
            "val_loss": [float(np.mean(h["val_loss"])) for h in history],
            "success": [float(np.nanmean(h["curve_success"])) if data["curve_mazes"] else None for h in history],
        },
        # per seed (rows) and epoch (columns), for curves.csv
        "curve_per_seed": {
            "val_loss": np.asarray([h["val_loss"] for h in history], np.float64).T.tolist(),
            "success": (np.asarray([h["curve_success"] for h in history], np.float64).T.tolist()
                        if data["curve_mazes"] else None),
        },
        # How the test episodes ended, all seeds together (envs.navigation FAILURE_NAMES).
        "episode_ends": {name: int(np.sum(np.asarray(ev.failure) == i)) for i, name in enumerate(_failure_names())},
        "figure": figure_data(config, test_levels, ev),
        # Which invocation (commit, dirty flag, machine) trained which epochs, resumed ones included.
        "training_segments": segments,
    }
    saved.keep(ctx.out_dir, cfg, state)
    remove_checkpoint(ckpt)
    return ConfigurationResult(metrics=metrics, compile_seconds=compile_s, run_seconds=train_s + eval_s, extras=extras)


def evaluate_saved(run_dir: Path, label: str, *, cache_dir: Path, episodes_seed: int | None = None) -> dict[str, Any]:
    """``jaxplan evaluate``: the saved planners' success (``saved.evaluate_saved``)."""
    return saved.evaluate_saved(run_dir, label, cache_dir=cache_dir, episodes_seed=episodes_seed)


def render_saved(run_dir: Path, label: str, out_dir: Path, *, cache_dir: Path, episodes_seed: int | None = None) -> list[Path]:
    """``jaxplan render``: seed 0's maps and walk on the first test maze (``saved.render_saved``)."""
    return saved.render_saved(run_dir, label, out_dir, cache_dir=cache_dir, episodes_seed=episodes_seed)


def _failure_names() -> tuple[str, ...]:
    from envs.navigation import FAILURE_NAMES

    return FAILURE_NAMES


def figure_data(config: tr.PlannerConfig, test_levels: Any, ev: tr.Evaluation) -> dict[str, Any]:
    """The first test level, seed 0's rollout on it, and an expert path (JSON-ready)."""
    walls, start, target = (np.asarray(x[0]) for x in test_levels)
    first = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), ev.first)
    steps = int(first.steps)
    if config.embodied:
        expert = embodied_expert_trajectory(jax.random.key(0), walls, start, target, max_len=4 * walls.size)
    else:
        expert = expert_trajectory(jax.random.key(0), walls, start, target, max_len=walls.size)
    n = int(expert.length)
    value = np.asarray(first.last_value, np.float64)
    reward = np.asarray(first.last_reward, np.float64)
    if value.ndim == 3:  # embodied: average over orientations
        value, reward = value.mean(0), reward.mean(0)
    return {
        "setting": config.setting,
        "walls": np.asarray(walls, int).tolist(),
        "target": np.asarray(target).tolist(),
        "map": np.asarray(first.last_map, np.float64).tolist(),
        "value": value.tolist(),
        "reward": reward.tolist(),
        "agent": np.asarray(first.poses)[: steps + 1, -2:].tolist(),
        "expert": np.asarray(expert.poses)[:n, -2:].tolist(),
        "success": bool(first.success),
    }


def write_artifacts(records: list[dict[str, Any]], out_dir: Path, preset_name: str, options: Mapping[str, Any],
                    extras: Mapping[str, Any] | None = None) -> None:
    """figures/: per configuration, observation / reward / value maps of one unseen maze
    with the expert (dashed) and agent (solid) paths; training_curves.png."""
    from jaxplan.planners import figures

    figures.write_figures(Path(out_dir), extras or {})
