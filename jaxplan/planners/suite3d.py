"""Benchmark suite calvin-3d: the planners and RL baselines on first-person 3D mazes (thesis,
sec:calvin/experiments/miniworld, tables calvin/experiments/miniworld and
miniworld_lpn_ablation), through ``jaxplan.runner.api``.

One configuration = (algorithm, setting, variant): planner ``vin``, ``gppn``, ``calvin``
(variant the backbone, ``lpn`` or ``cnn``: ``jaxplan.planners.navigator3d``; training
``jaxplan.planners.training3d``) or RL baseline ``a2c``, ``ppo`` (variant ``cnn``, their
CNN policy: ``rl_config``); setting ``maze-3x3`` / ``maze-8x8`` (rooms per side).

Data: ``train_trajectories`` and ``val_trajectories`` expert trajectories in fresh mazes
(``envs.maze3d_expert.load_or_make_dataset``, seeds 2 * data_seed and 2 * data_seed + 1,
cached in the run's cache folder; the thesis' training set is 1000 trajectories of seed 0),
and ``test_mazes`` fresh tasks for the rollouts (``training3d.sample_levels`` from key
2 * data_seed + 2); all shared by the seeds, which vary the initialisation and the sample
order.

Seeds run vmapped (``seed_batch`` at a time) through ``training3d.EpochRunner``; the stacked state is
saved after every epoch under ``cache_dir/checkpoints/planners3d`` (keyed by configuration,
seeds and code), so a killed run resumes at its last finished epoch.

Metrics per seed: ``success`` and ``spl`` (fractions) of greedy rollouts with the
parameters of the lowest validation loss; ``random_success``, a uniformly random policy's
success on the same test mazes (chance level) and ``success_above_random`` = success -
random_success; ``progress``, the mean share of the oracle's path to the target that an
episode covers (``training3d.progress``), with ``random_progress`` and
``progress_above_random`` likewise; ``val_loss``, ``best_epoch`` (1-based); ``epoch_seconds`` (all seeds
together) and ``rollout_seconds`` (the test rollouts, all seeds together). The RL
baselines': ``success`` (greedy episodes on fresh mazes, ended with success as soon as the
agent is near the target: the thesis' relaxation for them), ``train_success`` (the last 100
training episodes) and ``episodes``.

Options (``[presets.NAME.options]``; sub-tables named after a setting, then a planner, then
``[PLANNER.SETTING]``, override them in that order): the planners' ``DATA_OPTIONS`` and
``CONFIG_OPTIONS`` (``training3d.Planner3DConfig``'s fields), the RL baselines'
``RL_OPTIONS``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from envs import maze3d_expert
from envs.maze3d import NUM_ACTIONS
from jaxplan.agents import saved as agent_models
from jaxplan.code_digest import NATIVE_SOURCES, source_digest
from jaxplan.errors import ConfigError
from jaxplan.planners import saved as planner_models
from jaxplan.planners import training3d as tr
from jaxplan.planners.models import ALGORITHMS as PLANNERS
from jaxplan.planners.navigator3d import BACKBONES
from jaxplan.planners.suite import TRAINING_MODULES as TRAINING_MODULES_2D
from jaxplan.planners.suite import add_segment, remove_checkpoint, resume, save_checkpoint, timed_compile
from jaxplan.runner.api import Configuration, ConfigurationResult, RunContext
from jaxplan.runner.seeds import first_seed_batch, map_seed_batches, seed_keys

RL_AGENTS = ("a2c", "ppo")  # the thesis' RL baselines, CNN policies on the frames
ALGORITHMS = PLANNERS + RL_AGENTS
SIZES = {"maze-3x3": 3, "maze-8x8": 8}
SETTINGS = tuple(SIZES)
VARIANTS = BACKBONES  # the RL baselines run as "cnn" (their policy's torso)
RL_OPTIONS = {"total_steps": 1_000_000, "n_envs": 16, "train_levels": 0, "test_mazes": 100,
              "image_width": 80, "image_height": 60}

CHECKPOINT_VERSION = 2  # 2: orbax folders (suite.save_checkpoint)
TRAINING_MODULES = tuple(sorted(set(TRAINING_MODULES_2D + (
    "jaxplan.planners.suite3d", "jaxplan.planners.training3d", "jaxplan.planners.navigator3d",
    "jaxplan.planners.lpn") + maze3d_expert.GENERATOR_MODULES)))
DATA_OPTIONS = {"train_trajectories": 1000, "val_trajectories": 200, "test_mazes": 100, "data_seed": 0}
CONFIG_OPTIONS = ("loss", "epochs", "iterations", "hidden", "channels", "height_bins", "window", "dropout",
                  "group_norm", "image_width", "image_height", "vin_q_channels", "gppn_kernel", "learning_rate",
                  "lr_schedule", "trajectories_per_batch", "samples_per_batch", "frame_budget", "max_steps",
                  "rollout_batch", "motion_init_std", "cnn_encoder_channels", "cnn_hidden", "cnn_decoder_channels")
# Options only one backbone reads: a configuration of another backbone leaves them out of its
# resume key, so that sizing the CNN does not redo the LPN's runs.
BACKBONE_OPTIONS = {"cnn": ("cnn_encoder_channels", "cnn_hidden", "cnn_decoder_channels")}
_POSITIVE_INT = {"train_trajectories", "val_trajectories", "test_mazes", "epochs", "iterations", "hidden",
                 "height_bins", "window", "image_width", "image_height", "vin_q_channels", "gppn_kernel",
                 "trajectories_per_batch", "samples_per_batch", "frame_budget", "max_steps", "rollout_batch", "cnn_hidden"}


def _positive_ints(v: Any) -> bool:
    """Whether ``v`` is a non-empty list of positive integers (a layer-width option)."""
    return isinstance(v, list) and bool(v) and all(not isinstance(c, bool) and isinstance(c, int) and c >= 1 for c in v)


def _options_for(cfg: Configuration) -> dict[str, Any]:
    """A planner's options (``Configuration.layered_options``), names and values checked."""
    merged = cfg.layered_options(ALGORITHMS, SETTINGS)
    allowed = set(DATA_OPTIONS) | set(CONFIG_OPTIONS)
    for k, v in merged.items():
        if k not in allowed:
            raise ConfigError(f"{cfg.suite}: unknown option {k!r}; allowed: {', '.join(sorted(allowed))}")
        if k in _POSITIVE_INT and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ConfigError(f"{cfg.suite}: option {k} must be a positive integer, got {v!r}")
        if k == "data_seed" and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            raise ConfigError(f"{cfg.suite}: option data_seed must be a non-negative integer, got {v!r}")
        if k == "channels" and not (_positive_ints(v) and len(v) == 4):
            raise ConfigError(f"{cfg.suite}: option channels must be a list of 4 positive integers "
                              f"(image encoder x 2, map encoder x 2), got {v!r}")
        if k in ("cnn_encoder_channels", "cnn_decoder_channels") and not _positive_ints(v):
            raise ConfigError(f"{cfg.suite}: option {k} must be a non-empty list of positive integers, got {v!r}")
        if k == "motion_init_std" and (isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0):
            raise ConfigError(f"{cfg.suite}: option motion_init_std must be a number >= 0, got {v!r}")
        if k in ("learning_rate", "dropout") and (isinstance(v, bool) or not isinstance(v, (int, float))
                                                  or not (v > 0 if k == "learning_rate" else 0 <= v < 1)):
            raise ConfigError(f"{cfg.suite}: option {k} must be a number in "
                              f"{'(0, inf)' if k == 'learning_rate' else '[0, 1)'}, got {v!r}")
        if k == "loss" and v not in tr.LOSSES:
            raise ConfigError(f"{cfg.suite}: option loss must be one of {', '.join(tr.LOSSES)}, got {v!r}")
        if k == "lr_schedule" and v not in tr.LR_SCHEDULES:
            raise ConfigError(f"{cfg.suite}: option lr_schedule must be one of {', '.join(tr.LR_SCHEDULES)}, got {v!r}")
        if k == "group_norm" and not isinstance(v, bool):
            raise ConfigError(f"{cfg.suite}: option group_norm must be true or false, got {v!r}")
    return merged


def resume_options(cfg: Configuration) -> dict[str, Any]:
    """What a configuration runs with (the runner's resume key)."""
    if cfg.algorithm in RL_AGENTS:
        return rl_config(cfg)[1]
    others = {k for b, names in BACKBONE_OPTIONS.items() if b != cfg.variant for k in names}
    return {k: v for k, v in _options_for(cfg).items() if k not in others}


def _check_names(cfg: Configuration) -> None:
    if cfg.algorithm not in ALGORITHMS or cfg.setting not in SETTINGS or cfg.variant not in VARIANTS:
        raise ConfigError(f"{cfg.label}: unknown configuration; algorithms {', '.join(ALGORITHMS)}, settings "
                          f"{', '.join(SETTINGS)}, variants (backbones) {', '.join(VARIANTS)}")
    if cfg.algorithm in RL_AGENTS and cfg.variant != "cnn":
        raise ConfigError(f"{cfg.label}: the RL baselines {', '.join(RL_AGENTS)} run with a CNN policy: variant 'cnn'")


def planner_config(cfg: Configuration) -> tuple[tr.Planner3DConfig, dict[str, int]]:
    """(Planner3DConfig, data sizes) of a planner's configuration."""
    _check_names(cfg)
    opts = _options_for(cfg)
    fields = {k: opts[k] for k in CONFIG_OPTIONS if k in opts}
    for k in ("channels", "cnn_encoder_channels", "cnn_decoder_channels"):
        if k in fields:
            fields[k] = tuple(fields[k])
    if "learning_rate" in fields:
        fields["learning_rate"] = float(fields["learning_rate"])
    for k in ("dropout", "motion_init_std"):
        if k in fields:
            fields[k] = float(fields[k])
    config = tr.Planner3DConfig(algorithm=cfg.algorithm, backbone=cfg.variant, size=SIZES[cfg.setting],
                                **fields).resolved()
    data = {k: int(opts.get(k, d)) for k, d in DATA_OPTIONS.items()}
    return config, data


def rl_config(cfg: Configuration):
    """(TrainConfig, options) of an RL baseline: SB3's A2C or PPO with a CNN policy on
    Maze3D's RGB-D frames, with the thesis' relaxation (an episode ends with success as soon
    as the agent is near the target: ``Maze3DParams.success_on_near``); trained on a bank of
    ``train_levels`` mazes (0: a fresh maze every episode), evaluated greedily on
    ``test_mazes`` fresh ones."""
    from jaxplan.agents.config import algorithm_config

    _check_names(cfg)
    # The planners' options do not apply.
    opts = {k: v for k, v in cfg.layered_options(ALGORITHMS, SETTINGS).items() if k in RL_OPTIONS}
    for k, v in opts.items():
        if isinstance(v, bool) or not isinstance(v, int) or v < (0 if k == "train_levels" else 1):
            raise ConfigError(f"{cfg.suite}: option {k} must be a {'non-negative' if k == 'train_levels' else 'positive'} "
                              f"integer, got {v!r}")
    o = {**RL_OPTIONS, **opts}
    if o["image_width"] < 36 or o["image_height"] < 36:
        raise ConfigError(f"{cfg.suite}: the CNN policy needs images of at least 36 x 36, got "
                          f"{o['image_width']} x {o['image_height']}")
    scene = (("size", SIZES[cfg.setting]), ("success_on_near", True), ("width", o["image_width"]),
             ("height", o["image_height"]))
    config = algorithm_config(cfg.algorithm, env="Maze3D-v0", env_kwargs=scene + (("num_levels", o["train_levels"]),),
                              eval_env_kwargs=scene + (("num_levels", 0),), network="cnn", n_envs=o["n_envs"],
                              total_steps=o["total_steps"], eval_envs=o["test_mazes"])
    return config, o


def validate_configuration(cfg: Configuration) -> None:
    if cfg.algorithm in RL_AGENTS:
        rl_config(cfg)
    else:
        planner_config(cfg)


def run_rl_configuration(cfg: Configuration, ctx: RunContext) -> ConfigurationResult:
    """An RL baseline's seeds in one vmapped program (``ctx.run_seeds``); ``success`` is the
    greedy evaluation's success rate (its return: reward 1 on success only)."""
    from jaxplan.agents.train import make_train

    config, o = rl_config(cfg)
    run = ctx.run_seeds(make_train(config), cfg.seeds, seed_batch=cfg.seed_batch)
    out = dict(run.outputs)
    agent_models.keep(ctx.out_dir, cfg, out.pop("model"))
    metrics = [{"success": float(out["greedy_return"][i]), "train_success": float(out["return"][i]),
                "episodes": float(out["episodes"][i])} for i in range(len(cfg.seeds))]
    steps = config.n_updates * config.rollout_size
    extras = {"total_steps": steps, "options": o,
              "steps_per_second": steps * len(cfg.seeds) / max(run.run_seconds, 1e-9),
              "curve_steps": [int(x) for x in np.asarray(out["curve_steps"][0])],
              "curve_return": np.asarray(out["curve_return"], np.float64).tolist()}
    return ConfigurationResult(metrics, run.compile_seconds, run.run_seconds, extras=extras)


def load_data(config: tr.Planner3DConfig, data: Mapping[str, int], cache_dir: Path):
    """(training trajectories, validation trajectories, test levels)."""
    cache = Path(cache_dir) / "datasets"
    seed = data["data_seed"]
    lattice = config.lattice()
    train = maze3d_expert.load_or_make_dataset(2 * seed, data["train_trajectories"], size=config.size, cache_dir=cache)
    val = maze3d_expert.load_or_make_dataset(2 * seed + 1, data["val_trajectories"], size=config.size, cache_dir=cache)
    return tr.trajectories(train, lattice), tr.trajectories(val, lattice), test_levels(config, data)


def test_levels(config: tr.Planner3DConfig, data: Mapping[str, int]) -> tr.Levels:
    """The configuration's test mazes (from ``data_seed``; no dataset needed)."""
    return tr.sample_levels(jax.random.key(2 * data["data_seed"] + 2), data["test_mazes"], config.env_params())


def checkpoint_path(cache_dir: Path, config: tr.Planner3DConfig, data: Mapping[str, int], seeds, width) -> Path:
    key = json.dumps({"version": CHECKPOINT_VERSION, "config": dataclasses.asdict(config), "data": dict(data),
                      "seeds": list(seeds), "seed_batch": width, "datasets": maze3d_expert.FORMAT_VERSION,
                      "code": source_digest(TRAINING_MODULES, NATIVE_SOURCES)}, sort_keys=True, default=str)
    digest = hashlib.sha256(key.encode()).hexdigest()[:20]
    return Path(cache_dir) / "checkpoints" / "planners3d" / f"{config.algorithm}-{config.backbone}-{config.size}-{digest}"


def test_rollout_key(data: Mapping[str, int]) -> jax.Array:
    """The key of the test rollouts' motion noise (and of the random policy's actions)."""
    return jax.random.key(2 * data["data_seed"] + 3)


def evaluation_program(config: tr.Planner3DConfig, key: jax.Array):
    """(stacked parameters, levels, optimal steps) -> ``training3d.Evaluation`` per seed: the
    test rollouts of a configuration, as the suite runs them and ``saved3d`` reruns them."""
    return jax.vmap(lambda p, lv, opt: tr.evaluate(p, config, lv, opt, key), in_axes=(0, None, None))


def random_policy(config: tr.Planner3DConfig, levels: tr.Levels, optimal: jax.Array, key: jax.Array) -> tuple[float, float]:
    """Success and ``training3d.progress`` of a uniformly random policy on ``levels``
    (chance level; ``optimal`` the oracle's steps from each start): the same episodes as the
    planners' rollouts, with each action drawn uniformly."""
    from envs.maze3d import Maze3D

    params = config.env_params()
    env = Maze3D(config.size, num_levels=0)
    limit = int(config.max_steps or params.max_steps)

    def one(n, walls, target, start):
        state = env.initial_state(jax.random.key(0), params).replace(walls=walls, target=target, pose=start)

        def cond(c):
            return ~c[1] & (c[0].time < limit)

        def body(c):
            st, _, _ = c
            k = jax.random.fold_in(jax.random.fold_in(key, n), st.time)
            k_act, k_env = jax.random.split(k)
            action = jax.random.randint(k_act, (), 0, NUM_ACTIONS)
            st, _, terminated, truncated, info = env.transition(k_env, st, action, params)
            return st, terminated | truncated, info["success"]

        st, _, success = jax.lax.while_loop(cond, body, (state, jnp.array(False), jnp.array(False)))
        return success, st.pose

    @jax.jit
    def run(levels, optimal):
        success, ends = jax.vmap(one)(jnp.arange(levels.count), levels.walls, levels.target, levels.start)
        return success.mean(), tr.progress(optimal, tr.optimal_steps(config, levels, ends))

    success, headway = jax.device_get(run(levels, optimal))
    return float(success), float(headway)


def run_configuration(cfg: Configuration, ctx: RunContext) -> ConfigurationResult:
    if cfg.algorithm in RL_AGENTS:
        return run_rl_configuration(cfg, ctx)
    config, data = planner_config(cfg)
    t0 = time.perf_counter()
    train_data, val_data, levels = load_data(config, data, Path(ctx.cache_dir))
    train_shape = tr.batch_shape(config, np.asarray(train_data.lengths))
    val_shape = tr.batch_shape(config, np.asarray(val_data.lengths))
    ctx.progress(f"data: {train_data.count} training / {val_data.count} validation trajectories, "
                 f"{levels.count} test mazes ({time.perf_counter() - t0:.1f}s); batch {train_shape}")

    seeds = tuple(cfg.seeds)
    width = cfg.seed_batch or len(seeds)
    init = jax.jit(jax.vmap(lambda k: tr.init_state(jax.random.wrap_key_data(k), config)))
    state = map_seed_batches(init, seed_keys(seeds), width=width)
    ckpt = checkpoint_path(Path(ctx.cache_dir), config, data, seeds, width)
    state, history, segments = resume(ctx, ckpt, state)

    runner = tr.EpochRunner(config, train_data, val_data, train_shape, val_shape)
    compile_s = 0.0
    if len(history) < config.epochs:
        compile_s = runner.compile(first_seed_batch(state, width))
        ctx.progress(f"compiled the training steps ({compile_s:.1f}s)")
    epoch_seconds: list[float] = []
    for epoch in range(len(history), config.epochs):
        t = time.perf_counter()
        state, m = map_seed_batches(runner, state, width=width)
        m = jax.device_get(m)
        epoch_seconds.append(time.perf_counter() - t)
        history.append({k: np.asarray(getattr(m, k), np.float64).tolist() for k in ("train_loss", "val_loss", "val_accuracy")})
        segments = add_segment(segments, getattr(ctx, "segment", {}), epoch + 1)
        save_checkpoint(ckpt, state, history, segments)
        ctx.progress(f"epoch {epoch + 1}/{config.epochs}: train loss {np.mean(m.train_loss):.4f}, val loss "
                     f"{np.mean(m.val_loss):.4f}, val accuracy {np.mean(m.val_accuracy):.3f} ({epoch_seconds[-1]:.1f}s)")

    optimal = jax.jit(lambda lv: tr.optimal_steps(config, lv))(levels)
    rollout_key = test_rollout_key(data)
    eval_fn = evaluation_program(config, rollout_key)
    eval_compiled, c = timed_compile(eval_fn, first_seed_batch(state.best_params, width), levels, optimal)
    compile_s += c
    t = time.perf_counter()
    ev = jax.device_get(map_seed_batches(eval_compiled, state.best_params, levels, optimal, width=width))
    rollout_s = time.perf_counter() - t
    chance, chance_progress = random_policy(config, levels, optimal, rollout_key)
    ctx.progress(f"rollouts on {levels.count} mazes ({rollout_s:.1f}s): success {np.mean(ev.success):.3f}, "
                 f"progress {np.mean(ev.progress):.3f} (random policy {chance:.3f}, {chance_progress:.3f})")

    sec_epoch = float(np.mean(epoch_seconds)) if epoch_seconds else None
    metrics = [{
        "success": float(ev.success[i]),
        "spl": float(ev.spl[i]),
        "random_success": chance,
        "success_above_random": float(ev.success[i]) - chance,
        "progress": float(ev.progress[i]),
        "random_progress": chance_progress,
        "progress_above_random": float(ev.progress[i]) - chance_progress,
        "val_loss": float(state.best_val_loss[i]),
        "best_epoch": int(state.best_epoch[i]) + 1,
        "epoch_seconds": sec_epoch,
        "rollout_seconds": float(rollout_s),
    } for i in range(len(seeds))]
    extras = {
        "config": dataclasses.asdict(config),
        "data": dict(data),
        "batch": dataclasses.asdict(train_shape),
        "timing": {"seconds_per_epoch": sec_epoch, "epochs_timed": len(epoch_seconds),
                   "rollout_seconds": rollout_s, "compile_seconds": compile_s},
        "curve": {"epoch": list(range(1, len(history) + 1)),
                  "val_loss": [float(np.mean(h["val_loss"])) for h in history]},
        "curve_per_seed": {"val_loss": np.asarray([h["val_loss"] for h in history], np.float64).T.tolist()},
        "training_segments": segments,
        "figure": figure_data(config, levels, jax.tree_util.tree_map(lambda x: np.asarray(x)[0], ev.outcomes)),
        "motion": _forward_motion(config, jax.tree_util.tree_map(lambda x: np.asarray(x)[0], state.best_params)),
    }
    planner_models.keep(ctx.out_dir, cfg, state)
    remove_checkpoint(ckpt)
    return ConfigurationResult(metrics=metrics, compile_seconds=compile_s, run_seconds=sum(epoch_seconds) + rollout_s,
                               extras=extras)


def curve_rows(extra: Mapping[str, Any], seeds):
    """curves.csv rows: per seed and epoch, the planners' validation loss; per seed and
    environment step, the RL baselines' training success (mean of the last 100 episodes)."""
    for seed, row in zip(seeds, extra.get("curve_return") or ()):
        for step, value in zip(extra.get("curve_steps") or (), row):
            if value is not None and np.isfinite(value):
                yield seed, int(step), "train_success", value
    epochs = (extra.get("curve") or {}).get("epoch") or ()
    for seed, row in zip(seeds, (extra.get("curve_per_seed") or {}).get("val_loss") or ()):
        for epoch, value in zip(epochs, row):
            if value is not None and np.isfinite(value):
                yield seed, epoch, "val_loss", value


def figure_data(config: tr.Planner3DConfig, levels: tr.Levels, first: tr.Outcomes) -> dict[str, Any]:
    """The first test maze, seed 0's episode and last plan on it, and the expert's path
    from the same start (JSON-ready; ``figures3d`` renders the frames from the poses)."""
    from envs.maze3d import Maze3D
    from envs.maze3d_expert import expert_rollout

    params = config.env_params()
    lattice = config.lattice()
    state = Maze3D(config.size, num_levels=0).initial_state(jax.random.key(0), params).replace(
        walls=levels.walls[0], target=levels.target[0], pose=levels.start[0])
    expert, _ = jax.jit(lambda s: expert_rollout(jax.random.key(0), s, lattice, params, int(params.max_steps)))(state)
    steps = int(first.first_steps)
    return {
        "rooms": config.size, "image": [config.image_width, config.image_height], "cell": lattice.cell,
        "room_size": float(params.room_size), "gap_size": float(params.gap_size),
        "walls": np.asarray(levels.walls[0], int).tolist(), "target": np.asarray(levels.target[0]).tolist(),
        "agent": np.asarray(first.first_poses)[: steps + 1].tolist(),
        "expert": np.asarray(expert.poses)[: int(expert.length)].tolist(),
        "value": np.asarray(first.first_value, np.float64).mean(0).tolist(),
        "reward": np.asarray(first.first_reward, np.float64).mean(0).tolist(),
        "success": bool(first.first_success),
    }


def _forward_motion(config: tr.Planner3DConfig, params: Any) -> list | None:
    """CALVIN's learnt P(o', d | forward, o) summed over o': (8, 5, 5), or None."""
    if config.algorithm != "calvin":
        return None
    from envs.maze3d import FORWARD

    planner = config.model().planner
    w = np.asarray(params["params"]["planner"]["motion_weights"], np.float64)  # (A, O, O, k, k)
    A, O, _, k, _ = w.shape
    logits = planner.motion_temperature * w.reshape(A, O, -1)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p = (p / p.sum(-1, keepdims=True)).reshape(A, O, O, k, k)
    return p[FORWARD].sum(axis=1).tolist()


def evaluate_saved(run_dir: Path, label: str, *, cache_dir: Path, episodes_seed: int | None = None) -> dict[str, Any]:
    """``jaxplan evaluate``: the saved planners' or RL baselines' success (``saved3d``)."""
    from jaxplan.planners import saved3d

    return saved3d.evaluate_saved(run_dir, label, cache_dir=cache_dir, episodes_seed=episodes_seed)


def render_saved(run_dir: Path, label: str, out_dir: Path, *, cache_dir: Path, episodes_seed: int | None = None) -> list[Path]:
    """``jaxplan render``: seed 0's episode on the first test maze (``saved3d``)."""
    from jaxplan.planners import saved3d

    return saved3d.render_saved(run_dir, label, out_dir, cache_dir=cache_dir, episodes_seed=episodes_seed)


def write_artifacts(records, out_dir: Path, preset_name: str, options: Mapping[str, Any],
                    extras: Mapping[str, Any] | None = None) -> None:
    """figures/ and training_curves.png (``jaxplan.planners.figures3d``)."""
    from jaxplan.planners import figures3d

    figures3d.write_figures(Path(out_dir), extras or {})
