"""Suites vin-gridworld and gppn-protocol: the baselines on their own papers' tasks
(docs/reference.md#gridworld-protocols), an independent check of ``jaxplan.planners.models``.

One configuration = (planner, setting, variant):

- planner: ``vin`` or ``gppn`` (``models.make_model``, 2D; only the 8 move scores are used:
  neither task has a ``done`` action);
- setting: ``obstacles-8`` / ``obstacles-16`` (Tamar et al.'s obstacle gridworlds,
  ``envs.obstacle_grid``) or ``maze-15`` (the 15x15 Wilson mazes of calvin-2d,
  ``envs.datasets``);
- variant: ``demonstrations`` (Tamar et al.: the loss at every pose of ``trajectories``
  shortest-path demonstrations per map) or ``all-cells`` (the GPPN paper: the loss at every
  free cell that reaches the goal, against the uniform distribution over its optimal moves).

A map is the same at every step of an episode, so training runs the planner once per map and
takes the cross-entropy of its 8 move scores at every labelled cell: the loss of a batch is
sum_{map, cell, a} y[a, cell] (-log softmax(scores)[a, cell]) / sum y, with y the label
counts (``obstacle_grid.demonstration_labels``) or distributions (``optimal_labels``).
Optimiser: RMSprop as PyTorch defines it (decay 0.99, eps 1e-6 added to the root), after an
optional global-norm clip; the parameters of the last epoch are evaluated.

Evaluation on fresh maps, one plan per map, greedy moves (``obstacle_grid.follow_policy``):
``rollout_success`` (Tamar et al.'s test: one random start per map, the goal reached within
``obstacle_grid.step_limit`` moves), and over all start states of every map
``pct_success`` (the goal reached at all, the GPPN paper's %Suc), ``pct_optimal`` (along a
shortest path, %Opt) and ``pct_success_limited`` (within the step limit); each the mean over
maps of the per-map shares, as the GPPN code averages. Also ``val_loss`` / ``val_accuracy``
(the share of labelled poses whose highest-scoring move is a labelled one) after the last
epoch, and the measured ``epoch_seconds`` (all seeds together).

Options (``[presets.NAME.options]``; a sub-table named after a setting, then one named
after a planner, override them): train_maps, val_maps, test_maps, epochs, batch_maps,
learning_rate, clip_norm (0: none), optimizer ("rmsprop" or "adam"), hidden,
vin_q_channels, iterations, gppn_kernel, trajectories, data_seed, eval_chunk (maps per
planner call in evaluation), corner_rule (false, both references' rule: a move is legal iff
its destination is free; true: the project's corner rule, ``envs.grid.legal_moves``),
costs ("euclidean", Tamar et al.'s, the default on obstacle grids, or "unit", the GPPN
authors', the default on the mazes), lr_schedule ("constant", or "cosine": decay to 0
over all updates).

The last epoch's parameters are kept (``RUN/models/``); ``jaxplan evaluate`` and ``jaxplan
render`` use them (``saved_gridworld``).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from envs import datasets, obstacle_grid
from envs.navigation import level_maps
from jaxplan.errors import ConfigError
from jaxplan.planners.models import make_model
from jaxplan.planners.suite import timed_compile
from jaxplan.runner.api import Configuration, ConfigurationResult, RunContext
from jaxplan.runner.models import configuration_meta, save_models
from jaxplan.runner.seeds import first_seed_batch, map_seed_batches, seed_keys

ALGORITHMS = ("vin", "gppn")
OBSTACLE_SETTINGS = {"obstacles-8": 8, "obstacles-16": 16}
MAZE_SETTING = "maze-15"
SETTINGS = (*OBSTACLE_SETTINGS, MAZE_SETTING)
VARIANTS = ("demonstrations", "all-cells")
OPTIMIZERS = ("rmsprop", "adam")
COSTS = ("euclidean", "unit")
LR_SCHEDULES = ("constant", "cosine")
MOVES = obstacle_grid.MOVES

# Defaults: Tamar et al.'s data and network (5000 maps, 7 demonstrations, l_h 150, l_q 10);
# the all-cells variant and the mazes change some below (``options_for``).
# Tamar et al.'s K per map size (10 for 8x8, 20 for 16x16); on the mazes the project's
# fully observable K (docs/reference.md#planners: VIN 40, GPPN 20).
DEFAULT_ITERATIONS = {"obstacles-8": {"vin": 10, "gppn": 10}, "obstacles-16": {"vin": 20, "gppn": 20},
                      MAZE_SETTING: {"vin": 40, "gppn": 20}}
DEFAULTS = {"train_maps": 5000, "val_maps": 500, "test_maps": 1000, "epochs": 30, "batch_maps": 12,
            "learning_rate": 0.005, "clip_norm": 0.0, "optimizer": "rmsprop", "hidden": 150, "vin_q_channels": 10,
            "gppn_kernel": 9, "trajectories": obstacle_grid.TRAJECTORIES, "data_seed": 0, "eval_chunk": 50,
            "corner_rule": False, "costs": "euclidean", "lr_schedule": "constant"}
_POSITIVE_INTS = ("train_maps", "val_maps", "test_maps", "epochs", "batch_maps", "hidden", "vin_q_channels",
                  "iterations", "gppn_kernel", "trajectories", "eval_chunk")


@dataclass(frozen=True)
class StaticConfig:
    """What fixes one training run (hashable: static under jit)."""

    algorithm: str
    iterations: int
    hidden: int
    vin_q_channels: int
    gppn_kernel: int
    optimizer: str
    learning_rate: float
    clip_norm: float
    epochs: int
    batch_maps: int
    eval_chunk: int
    corner_rule: bool
    unit_cost: bool
    decay_steps: int = 0  # > 0: cosine decay of the learning rate to 0 over this many updates

    def model(self):
        return make_model(self.algorithm, False, self.iterations, hidden=self.hidden,
                          vin_q_channels=self.vin_q_channels, gppn_kernel=self.gppn_kernel)

    def tx(self) -> optax.GradientTransformation:
        lr = optax.cosine_decay_schedule(self.learning_rate, self.decay_steps) if self.decay_steps else self.learning_rate
        if self.optimizer == "rmsprop":  # PyTorch's RMSprop: alpha 0.99, eps outside the root
            opt = optax.rmsprop(lr, decay=0.99, eps=1e-6, eps_in_sqrt=False)
        else:
            opt = optax.adam(lr, eps=1e-6)
        return optax.chain(optax.clip_by_global_norm(self.clip_norm), opt) if self.clip_norm > 0 else opt


def options_for(cfg: Configuration) -> dict[str, Any]:
    """Defaults, the preset options, the setting's sub-table, the planner's; checked."""
    if cfg.algorithm not in ALGORITHMS or cfg.setting not in SETTINGS or cfg.variant not in VARIANTS:
        raise ConfigError(f"{cfg.label}: unknown configuration; planners {ALGORITHMS}, settings {SETTINGS}, "
                          f"variants {VARIANTS}")
    if cfg.setting == MAZE_SETTING and cfg.variant != "all-cells":
        raise ConfigError(f"{cfg.label}: the {MAZE_SETTING} mazes have no demonstrations here; use the variant all-cells")
    merged: dict[str, Any] = dict(DEFAULTS)
    merged["iterations"] = DEFAULT_ITERATIONS[cfg.setting][cfg.algorithm]
    if cfg.variant == "all-cells":
        merged.update(clip_norm=40.0, learning_rate=0.001, batch_maps=32)  # the GPPN code's defaults
    if cfg.setting == MAZE_SETTING:
        merged.update(vin_q_channels=40, costs="unit")  # the project's VIN on these mazes (docs/reference.md#planners)
    merged.update(cfg.layered_options(ALGORITHMS, SETTINGS))
    for k, v in merged.items():
        if k not in DEFAULTS and k != "iterations":
            raise ConfigError(f"{cfg.suite}: unknown option {k!r}; allowed: {', '.join(sorted([*DEFAULTS, 'iterations']))}")
        if k in _POSITIVE_INTS and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ConfigError(f"{cfg.suite}: option {k} must be a positive integer, got {v!r}")
        if k == "data_seed" and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
            raise ConfigError(f"{cfg.suite}: option data_seed must be a non-negative integer, got {v!r}")
        if k == "learning_rate" and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise ConfigError(f"{cfg.suite}: option learning_rate must be a positive number, got {v!r}")
        if k == "clip_norm" and (isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0):
            raise ConfigError(f"{cfg.suite}: option clip_norm must be a number >= 0 (0: no clipping), got {v!r}")
        if k == "corner_rule" and not isinstance(v, bool):
            raise ConfigError(f"{cfg.suite}: option corner_rule must be true or false, got {v!r}")
        if k == "costs" and v not in COSTS:
            raise ConfigError(f"{cfg.suite}: option costs must be one of {', '.join(COSTS)}, got {v!r}")
        if k == "lr_schedule" and v not in LR_SCHEDULES:
            raise ConfigError(f"{cfg.suite}: option lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {v!r}")
        if k == "optimizer" and v not in OPTIMIZERS:
            raise ConfigError(f"{cfg.suite}: option optimizer must be one of {', '.join(OPTIMIZERS)}, got {v!r}")
    return merged


def validate_configuration(cfg: Configuration) -> None:
    options_for(cfg)


def resume_options(cfg: Configuration) -> dict[str, Any]:
    return options_for(cfg)


def static_config(cfg: Configuration) -> tuple[StaticConfig, dict[str, Any]]:
    o = options_for(cfg)
    derived = ("algorithm", "unit_cost", "decay_steps")
    fields = {f.name: o[f.name] for f in dataclasses.fields(StaticConfig) if f.name not in derived}
    fields["unit_cost"] = o["costs"] == "unit"
    updates = o["epochs"] * _batches(o["train_maps"], o["batch_maps"])[0]
    fields["decay_steps"] = updates if o["lr_schedule"] == "cosine" else 0
    fields["learning_rate"], fields["clip_norm"] = float(fields["learning_rate"]), float(fields["clip_norm"])
    return StaticConfig(algorithm=cfg.algorithm, **fields), o


# ------------------------------------------------------------------------------ data


@struct.dataclass
class MapSet:
    """Maps with per-cell move labels: maps (N, H, W, 2) [wall, goal] as the planners take
    them, labels (N, 8, H, W) float32, walls (N, H, W) bool, target (N, 2), distance and
    limit (N, H, W) (``obstacle_grid.map_facts``), start (N, 2): one random start per map
    (Tamar et al.'s test)."""

    maps: jax.Array
    labels: jax.Array
    walls: jax.Array
    target: jax.Array
    distance: jax.Array
    limit: jax.Array
    start: jax.Array

    @property
    def num_maps(self) -> int:
        return int(self.maps.shape[0])


@partial(jax.jit, static_argnames=("corner_rule", "unit_cost"))
def _facts(keys: jax.Array, walls: jax.Array, target: jax.Array, corner_rule: bool, unit_cost: bool):
    distance, limit = jax.vmap(lambda w, t: obstacle_grid.map_facts(w, t, corner_rule, unit_cost))(walls, target)
    return distance, limit, jax.vmap(obstacle_grid.random_start)(keys, distance)


def _map_set(key: jax.Array, walls, target, labels, config: StaticConfig) -> MapSet:
    walls, target = jnp.asarray(walls, bool), jnp.asarray(target, jnp.int32)
    facts = partial(_facts, corner_rule=config.corner_rule, unit_cost=config.unit_cost)
    distance, limit, start = obstacle_grid.in_chunks(facts, jax.random.split(key, walls.shape[0]), walls, target)
    return MapSet(maps=level_maps(walls, target), labels=jnp.asarray(labels, jnp.float32), walls=walls,
                  target=target, distance=distance, limit=limit, start=start)


def _labels(variant: str, config: StaticConfig, walls, target, demonstrations=None):
    if variant == "demonstrations":
        return obstacle_grid.demonstration_labels(demonstrations)
    labels = jax.jit(jax.vmap(lambda w, t: obstacle_grid.optimal_labels(w, t, config.corner_rule, config.unit_cost)))
    return obstacle_grid.in_chunks(labels, jnp.asarray(walls, bool), jnp.asarray(target, jnp.int32))


def load_data(setting: str, variant: str, o: Mapping[str, Any], config: StaticConfig,
              cache_dir: Path) -> tuple[MapSet, MapSet, MapSet]:
    """Training, validation and test maps of a configuration (from ``data_seed``; shared by
    the seeds). Obstacle grids: three disjoint seeds of ``make_gridworld_dataset``; mazes:
    calvin-2d's cached training and validation mazes and its test tasks (their starts and
    expert paths unused: every cell is labelled)."""
    seed = int(o["data_seed"])
    keys = jax.random.split(jax.random.key(10_000 + seed), 3)
    if setting in OBSTACLE_SETTINGS:
        size = OBSTACLE_SETTINGS[setting]
        sets = []
        for i, num in enumerate((o["train_maps"], o["val_maps"], o["test_maps"])):
            d = obstacle_grid.make_gridworld_dataset(3 * seed + i, num, size, o["trajectories"], config.corner_rule)
            sets.append(_map_set(keys[i], d.walls, d.target, _labels(variant, config, d.walls, d.target, d), config))
        return tuple(sets)
    cache = Path(cache_dir) / "datasets"
    train = datasets.load_or_make_dataset(3 * seed, o["train_maps"], cache_dir=cache)
    val = datasets.load_or_make_dataset(3 * seed + 1, o["val_maps"], cache_dir=cache)
    test = datasets.sample_tasks(jax.random.split(jax.random.key(3 * seed + 2))[0], o["test_maps"])
    return tuple(_map_set(k, d.walls, d.target, _labels(variant, config, d.walls, d.target), config)
                 for k, d in zip(keys, (train, val, test)))


# ------------------------------------------------------------------------------ training


@struct.dataclass
class State:
    params: Any
    opt_state: Any
    epoch: jax.Array
    seed_key: jax.Array  # raw key data


def move_scores(params: Any, config: StaticConfig, maps: jax.Array) -> jax.Array:
    """(B, 8, H, W): the planner's scores of the 8 moves at every cell."""
    return config.model().apply(params, maps).scores[:, :MOVES]


def batch_loss(params: Any, config: StaticConfig, maps: jax.Array, labels: jax.Array):
    """(loss, (accuracy numerator, labelled weight)) of a batch of maps (module docstring)."""
    logp = jax.nn.log_softmax(move_scores(params, config, maps), axis=1)
    weight = labels.sum(axis=1)  # (B, H, W): the poses labelled at each cell
    loss = -(labels * logp).sum() / jnp.maximum(weight.sum(), 1.0)
    best = jnp.argmax(logp, axis=1)
    hit = jnp.take_along_axis(labels, best[:, None], axis=1)[:, 0] > 0
    return loss, ((hit * weight).sum(), weight.sum())


def init_state(key: jax.Array, config: StaticConfig, example_maps: jax.Array) -> State:
    k_init, k_train = jax.random.split(key)
    params = config.model().init(k_init, example_maps[:1])
    return State(params=params, opt_state=config.tx().init(params), epoch=jnp.zeros((), jnp.int32),
                 seed_key=jax.random.key_data(k_train))


def _batches(n: int, b: int) -> tuple[int, int]:
    b = min(b, n)
    return max(n // b, 1), b


def train_epoch(state: State, config: StaticConfig, train: MapSet) -> tuple[State, jax.Array]:
    """One pass over the shuffled training maps in batches of ``batch_maps`` (the remainder
    dropped); returns the new state and the mean training loss."""
    tx = config.tx()
    n, b = _batches(train.num_maps, config.batch_maps)
    order = jax.random.permutation(jax.random.fold_in(jax.random.wrap_key_data(state.seed_key), state.epoch),
                                   train.num_maps)[: n * b].reshape(n, b)

    def update(carry, idx):
        params, opt_state = carry
        (loss, _), grads = jax.value_and_grad(batch_loss, has_aux=True)(
            params, config, train.maps[idx], train.labels[idx])
        updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = jax.lax.scan(update, (state.params, state.opt_state), order)
    return State(params=params, opt_state=opt_state, epoch=state.epoch + 1, seed_key=state.seed_key), losses.mean()


def evaluate(params: Any, config: StaticConfig, maps: MapSet) -> dict[str, jax.Array]:
    """Loss, accuracy and the rollout metrics of the module docstring on ``maps``, planning
    ``eval_chunk`` maps per call."""
    N = maps.num_maps
    chunk = min(config.eval_chunk, N)
    pad = -N % chunk
    idx = jnp.concatenate([jnp.arange(N), jnp.full(pad, N - 1)]).reshape(-1, chunk)

    def one(i):
        scores = move_scores(params, config, maps.maps[i])
        logp = jax.nn.log_softmax(scores, axis=1)
        labels = maps.labels[i]
        weight = labels.sum(axis=1)
        best = jnp.argmax(scores, axis=1)
        hit = jnp.take_along_axis(labels, best[:, None], axis=1)[:, 0] > 0
        metrics = partial(obstacle_grid.path_metrics, corner_rule=config.corner_rule, unit_cost=config.unit_cost)
        paths = jax.vmap(metrics)(maps.walls[i], maps.target[i], best, maps.distance[i], maps.limit[i], maps.start[i])
        return (-(labels * logp).sum(axis=(1, 2, 3)), (hit * weight).sum(axis=(1, 2)), weight.sum(axis=(1, 2)),
                paths["success"], paths["optimal"], paths["success_limited"], paths["one_start"].astype(jnp.float32),
                (paths["starts"] > 0).astype(jnp.float32))

    out = jax.lax.map(one, idx)
    nll, hits, weight, suc, opt, lim, one_start, has = (x.reshape(-1)[:N] for x in out)
    per_map = lambda x: (x * has).sum() / jnp.maximum(has.sum(), 1.0)  # maps without a start state are left out
    return {"loss": nll.sum() / jnp.maximum(weight.sum(), 1.0), "accuracy": hits.sum() / jnp.maximum(weight.sum(), 1.0),
            "pct_success": per_map(suc), "pct_optimal": per_map(opt), "pct_success_limited": per_map(lim),
            "rollout_success": per_map(one_start)}


def train(key: jax.Array, config: StaticConfig, train_set: MapSet, val_set: MapSet, test_set: MapSet):
    """All epochs (``lax.scan``; per epoch the training loss and the validation metrics),
    then the test metrics of the last epoch's parameters. Pure in ``key``; ``jax.vmap``
    over keys trains several seeds."""
    state = init_state(key, config, train_set.maps)

    def epoch(s, _):
        s, loss = train_epoch(s, config, train_set)
        return s, (loss, evaluate(s.params, config, val_set))

    state, (losses, curve) = jax.lax.scan(epoch, state, None, length=config.epochs)
    return state, losses, curve, evaluate(state.params, config, test_set)


# ------------------------------------------------------------------------------ running


def run_configuration(cfg: Configuration, ctx: RunContext) -> ConfigurationResult:
    config, o = static_config(cfg)
    t0 = time.perf_counter()
    train_set, val_set, test_set = load_data(cfg.setting, cfg.variant, o, config, Path(ctx.cache_dir))
    ctx.progress(f"data: {train_set.num_maps} / {val_set.num_maps} / {test_set.num_maps} maps, "
                 f"{float(train_set.labels.sum()):.0f} labelled training poses ({time.perf_counter() - t0:.1f}s)")
    width = cfg.seed_batch or len(cfg.seeds)
    init = jax.jit(jax.vmap(lambda k: init_state(jax.random.wrap_key_data(k), config, train_set.maps)))
    state = map_seed_batches(init, seed_keys(cfg.seeds), width=width)
    def epoch_and_validation(s, tr, va):
        s, loss = train_epoch(s, config, tr)
        return s, loss, evaluate(s.params, config, va)

    epoch_fn = jax.vmap(epoch_and_validation, in_axes=(0, None, None))
    epoch_compiled, compile_s = timed_compile(epoch_fn, first_seed_batch(state, width), train_set, val_set)
    curve: dict[str, list[float]] = {"train_loss": [], "val_loss": [], "val_accuracy": [], "val_pct_success": [],
                                     "val_pct_optimal": []}
    epoch_seconds = []
    for e in range(config.epochs):
        t = time.perf_counter()
        state, loss, val = jax.device_get(map_seed_batches(epoch_compiled, state, train_set, val_set, width=width))
        epoch_seconds.append(time.perf_counter() - t)
        for name, v in (("train_loss", loss), ("val_loss", val["loss"]), ("val_accuracy", val["accuracy"]),
                        ("val_pct_success", val["pct_success"]), ("val_pct_optimal", val["pct_optimal"])):
            curve[name].append(float(np.mean(v)))
        ctx.progress(f"epoch {e + 1}/{config.epochs}: train loss {curve['train_loss'][-1]:.4f}, val loss "
                     f"{curve['val_loss'][-1]:.4f}, val accuracy {curve['val_accuracy'][-1]:.3f}, val %Suc "
                     f"{curve['val_pct_success'][-1]:.3f} ({epoch_seconds[-1]:.1f}s)")
    eval_fn = jax.vmap(lambda p, m: evaluate(p, config, m), in_axes=(0, None))
    eval_compiled, c = timed_compile(eval_fn, first_seed_batch(state.params, width), test_set)
    compile_s += c
    t = time.perf_counter()
    test = jax.device_get(map_seed_batches(eval_compiled, state.params, test_set, width=width))
    eval_s = time.perf_counter() - t
    sec_epoch = float(np.mean(epoch_seconds))
    metrics = [{
        "rollout_success": float(test["rollout_success"][i]),
        "pct_success": float(test["pct_success"][i]),
        "pct_optimal": float(test["pct_optimal"][i]),
        "pct_success_limited": float(test["pct_success_limited"][i]),
        "val_loss": float(val["loss"][i]),
        "val_accuracy": float(val["accuracy"][i]),
        "test_accuracy": float(test["accuracy"][i]),
        "epoch_seconds": sec_epoch,
    } for i in range(len(cfg.seeds))]
    extras = {"config": dataclasses.asdict(config), "options": dict(o), "curve": curve,
              "timing": {"seconds_per_epoch": sec_epoch, "evaluation_seconds": eval_s, "compile_seconds": compile_s},
              "labelled_training_poses": float(train_set.labels.sum())}
    if cfg.setting in OBSTACLE_SETTINGS:
        extras["data"] = obstacle_grid.dataset_statistics(obstacle_grid.make_gridworld_dataset(
            3 * int(o["data_seed"]), min(o["train_maps"], 1000), OBSTACLE_SETTINGS[cfg.setting], o["trajectories"],
            config.corner_rule))
    save_models(ctx.out_dir, cfg.label, {"params": state.params, "opt_state": state.opt_state}, configuration_meta(cfg))
    return ConfigurationResult(metrics=metrics, compile_seconds=compile_s, run_seconds=float(np.sum(epoch_seconds)) + eval_s,
                               extras=extras)


def evaluate_saved(run_dir: Path, label: str, *, cache_dir: Path, episodes_seed: int | None = None) -> dict[str, Any]:
    """``jaxplan evaluate``: the saved planners' table metric (``saved_gridworld.evaluate_saved``)."""
    from jaxplan.planners import saved_gridworld

    return saved_gridworld.evaluate_saved(run_dir, label, cache_dir=cache_dir, episodes_seed=episodes_seed)


def render_saved(run_dir: Path, label: str, out_dir: Path, *, cache_dir: Path, episodes_seed: int | None = None) -> list[Path]:
    """``jaxplan render``: seed 0's maps and walk on the first test map (``saved_gridworld.render_saved``)."""
    from jaxplan.planners import saved_gridworld

    return saved_gridworld.render_saved(run_dir, label, out_dir, cache_dir=cache_dir, episodes_seed=episodes_seed)
