"""Training and evaluation of the planners on the first-person 3D mazes (thesis,
sec:calvin/experiments/miniworld): VIN, GPPN and CALVIN in their embodied form on the planning
lattice (``envs.maze3d_lattice``: 8 orientations, 5 x 5 motion kernels), fed by the LPN or
the CNN backbone (``jaxplan.planners.navigator3d``), trained by imitation of the expert
videos (``envs.maze3d_expert``) with the 2D losses (``jaxplan.planners.losses``).

Samples. A training sample is one time step t of one expert trajectory: the map is the
backbone's pooling of the frames t' <= t (the last ``window`` of them if set), the loss is
taken at the trajectory's lattice states, as in 2D (standard or trajectory-reweighted; L_P
on the lattice offsets with the 5 x 5 kernel). Frames are not stored: they are a pure
function of (layout, target, pose) and are rendered inside the training step
(``envs.maze3d_render``).

Batches. A batch takes ``trajectories_per_batch`` trajectories of the shuffled training set
and lays their frames end to end in a buffer of ``frame_budget`` frames (a trajectory that
does not fit whole is left out of that batch), so the image encoder runs on about as many
frames as the batch holds rather than on every trajectory padded to the longest one; then
``samples_per_batch`` time steps are drawn uniformly from the buffer's frames (uniform over
the batch's time-step samples, as 2D's time-step batches). Each sample's map pools the
points of its trajectory's frames t' <= t (at most ``max_frames`` of them: the window, or
the longest trajectory).

Evaluation: greedy closed-loop rollouts on fresh mazes (``rollout``): at every step the
new frame's points are added to running sums (the thesis' memory-efficient mapping: e_t =
e_{t-1} + e'_t, n_t = n_{t-1} + n'_t; with a window the frame leaving it is subtracted),
the plan is recomputed (V warm-started from the previous step) and the action with the
highest score at the agent's lattice state is taken in ``envs.maze3d.Maze3D``. Success
(done within the success radius) and SPL against the oracle's action count.

All pieces are pure functions of a frozen :class:`Planner3DConfig` (static) and arrays;
``train_epoch`` is one ``lax.scan`` over the batches, and ``jax.vmap`` over seed keys trains
several seeds in one program.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from envs.maze3d import DONE, NUM_ACTIONS, Maze3D, Maze3DParams, params_for_size
from envs.maze3d_expert import Maze3DDataset
from envs.maze3d_lattice import PlanningGrid, lattice_distances, planning_grid
from envs.maze3d_render import render_rgbd
from jaxplan.errors import ConfigError
from jaxplan.planners.losses import LOSS_TERMS, Batch, planner_loss
from jaxplan.planners.models import ALGORITHMS, Plan, scores_at
from jaxplan.planners.lpn import frame_sums
from jaxplan.planners.navigator3d import BACKBONES, MOTION_SIZE, Navigator3D, make_navigator
from jaxplan.planners.rollout import refill_slots, select
from jaxplan.planners.training import DEFAULT_LEARNING_RATE, LOSSES, LR_SCHEDULES, TrainState, lr_scale

# Value-iteration steps K per planner and maze size.
DEFAULT_ITERATIONS = {"calvin": {3: 40, 8: 80}, "vin": {3: 40, 8: 80}, "gppn": {3: 20, 8: 20}}
DEFAULT_WINDOW = {8: 40}  # frames pooled: the most recent 40 for 8 x 8 (thesis, sec:calvin/method/lpn_design)


@dataclass(frozen=True)
class Planner3DConfig:
    """Everything that fixes one training run on the 3D mazes (hashable: a static argument
    of jit). ``None`` fields take the defaults of the planner and maze size (``resolved``)."""

    algorithm: str = "calvin"
    backbone: str = "lpn"  # or "cnn" (the control experiment)
    size: int = 3  # rooms per side
    loss: str = "standard"
    loss_terms: tuple[str, ...] = LOSS_TERMS
    iterations: Optional[int] = None
    hidden: int = 80  # the planners' hidden layer (thesis: 80 for MiniWorld)
    channels: tuple[int, ...] = (80, 80, 80, 40)  # image encoder x 2, map encoder x 2 (thesis)
    # The CNN backbone's layers (``lpn.CNNBackbone``; None: its defaults, the thesis').
    cnn_encoder_channels: Optional[tuple[int, ...]] = None
    cnn_hidden: Optional[int] = None
    cnn_decoder_channels: Optional[tuple[int, ...]] = None
    height_bins: int = 3
    window: Optional[int] = None  # None: the size's default (all frames for 3 x 3)
    dropout: float = 0.0
    group_norm: bool = False
    image_width: int = 80
    image_height: int = 60
    vin_q_channels: int = 40
    gppn_kernel: int = 5
    gamma: float = 0.99
    motion_init_std: float = 1.0  # CALVIN's motion weights W ~ N(0, s^2) (models.CALVIN)
    beta: float = 0.1  # the reweighted loss' decay (embodied, as in 2D)
    learning_rate: Optional[float] = None
    lr_schedule: str = "constant"
    adam_eps: float = 1e-6
    clip_norm: float = 0.1
    trajectories_per_batch: int = 8
    samples_per_batch: int = 32
    frame_budget: Optional[int] = None  # None: 2 x the mean frames of that many trajectories
    epochs: int = 30
    warm_start: bool = True
    max_steps: Optional[int] = None  # rollout step limit (None: the environment's)
    rollout_batch: int = 50  # episodes run at a time

    def resolved(self) -> "Planner3DConfig":
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(f"unknown planner {self.algorithm!r}; allowed: {', '.join(ALGORITHMS)}")
        if self.backbone not in BACKBONES:
            raise ConfigError(f"unknown backbone {self.backbone!r}; allowed: {', '.join(BACKBONES)}")
        if self.loss not in LOSSES:
            raise ConfigError(f"unknown loss {self.loss!r}; allowed: {', '.join(LOSSES)}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"unknown lr_schedule {self.lr_schedule!r}; allowed: {', '.join(LR_SCHEDULES)}")
        stride = 2 ** len(self.channels[:2])  # each of the LPN's two image-encoder blocks halves the image
        if self.image_width % stride or self.image_height % stride or self.image_width < 1 or self.image_height < 1:
            raise ConfigError(f"image_width and image_height must be positive multiples of {stride}, "
                              f"got {self.image_width} x {self.image_height}")
        if "lq" not in self.loss_terms or any(t not in LOSS_TERMS for t in self.loss_terms):
            raise ConfigError(f"loss_terms must include 'lq' and be among {LOSS_TERMS}, got {self.loss_terms}")
        if len(self.channels) != 4:
            raise ConfigError(f"channels must be 4 numbers (image encoder x 2, map encoder x 2), got {self.channels}")
        for name in ("cnn_encoder_channels", "cnn_decoder_channels"):
            value = getattr(self, name)
            if value is not None and (len(value) < 1 or any(int(c) < 1 for c in value)):
                raise ConfigError(f"{name} must be one or more positive numbers, got {value}")
        return dataclasses.replace(
            self,
            loss_terms=tuple(t for t in LOSS_TERMS if t in self.loss_terms),
            channels=tuple(int(c) for c in self.channels),
            cnn_encoder_channels=None if self.cnn_encoder_channels is None else tuple(int(c) for c in self.cnn_encoder_channels),
            cnn_decoder_channels=None if self.cnn_decoder_channels is None else tuple(int(c) for c in self.cnn_decoder_channels),
            iterations=self.iterations if self.iterations is not None
            else DEFAULT_ITERATIONS[self.algorithm].get(self.size, 10 * self.size),
            window=self.window if self.window is not None else DEFAULT_WINDOW.get(self.size),
            learning_rate=self.learning_rate if self.learning_rate is not None else DEFAULT_LEARNING_RATE[self.algorithm],
        )

    def env_params(self) -> Maze3DParams:
        """The environment the rollouts run in and the frames are rendered with: fresh
        mazes, the thesis' settings for the size, this image size."""
        return params_for_size(self.size, None, width=self.image_width, height=self.image_height)

    def lattice(self) -> PlanningGrid:
        return planning_grid(self.env_params())

    def model(self) -> Navigator3D:
        c = self.resolved()
        return make_navigator(c, c.lattice(), c.env_params())

    def optimizer(self) -> optax.GradientTransformation:
        c = self.resolved()
        return optax.chain(optax.clip_by_global_norm(c.clip_norm), optax.adam(c.learning_rate, eps=c.adam_eps))


@struct.dataclass
class Trajectories:
    """Expert trajectories as the training step reads them (leading axis: trajectory).

    walls (N, 2R+1, 2R+1) bool, target (N, 2), poses (N, T, 3) float32 continuous poses,
    states (N, T, 3) int32 their lattice states (o, i, j), actions (N, T) int32, lengths (N,)."""

    walls: jax.Array
    target: jax.Array
    poses: jax.Array
    states: jax.Array
    actions: jax.Array
    lengths: jax.Array

    @property
    def count(self) -> int:
        return int(self.lengths.shape[0])


def trajectories(dataset: Maze3DDataset, lattice: PlanningGrid) -> Trajectories:
    poses = jnp.asarray(dataset.poses, jnp.float32)
    return Trajectories(
        walls=jnp.asarray(dataset.walls, bool), target=jnp.asarray(dataset.target, jnp.float32), poses=poses,
        states=lattice.state_of(poses).astype(jnp.int32), actions=jnp.asarray(dataset.actions, jnp.int32),
        lengths=jnp.asarray(dataset.lengths, jnp.int32),
    )


@dataclass(frozen=True)
class BatchShape:
    """Static sizes of a batch (``batch_shape``): trajectories, frame buffer, samples, and
    the most frames one sample pools."""

    trajectories: int
    frames: int
    samples: int
    max_frames: int


def batch_shape(config: Planner3DConfig, lengths: np.ndarray) -> BatchShape:
    """The batch sizes of ``config`` for trajectories of ``lengths`` (module docstring)."""
    config = config.resolved()
    lengths = np.asarray(lengths)
    E = min(config.trajectories_per_batch, lengths.size)
    frames = config.frame_budget or int(np.ceil(2 * E * lengths.mean()))
    frames = max(frames, int(lengths.max()))  # the longest trajectory fits alone
    longest = int(lengths.max())
    max_frames = min(config.window, longest) if config.window else longest
    return BatchShape(trajectories=E, frames=frames, samples=config.samples_per_batch, max_frames=max_frames)


def render_frames(walls: jax.Array, target: jax.Array, poses: jax.Array, params: Maze3DParams):
    """(rgb (F, H, W, 3) uint8, depth (F, H, W)) of frames f with layout walls[f]."""
    return jax.vmap(lambda w, t, p: render_rgbd(w, p, t, params))(walls, target, poses)


def sample_batch(key: jax.Array, data: Trajectories, index: jax.Array, shape: BatchShape):
    """Lay the trajectories ``index`` (E,) end to end in a frame buffer and draw samples.

    Returns (frame_traj (F,) trajectory of each buffer frame, frame_time (F,), frame_valid
    (F,), sample_frame (S,) the buffer frame of each sample, sample_start (S,) the buffer
    frame where its trajectory starts)."""
    F = shape.frames
    L = data.lengths[index]
    offset = jnp.cumsum(L) - L  # (E,) first buffer frame of each trajectory
    fits = offset + L <= F
    f = jnp.arange(F)
    slot = jnp.clip(jnp.searchsorted(offset, f, side="right") - 1, 0, index.shape[0] - 1)
    time = f - offset[slot]
    valid = (time < L[slot]) & fits[slot]
    sample = jax.random.categorical(key, jnp.where(valid, 0.0, -jnp.inf), shape=(shape.samples,))
    return index[slot], jnp.clip(time, 0, data.poses.shape[1] - 1), valid, sample, offset[slot[sample]]


def pooled_sums(features, cells, valid, sample_frame, sample_start, max_frames: int, num_cells: int):
    """Per sample s, the sums and counts of the points of buffer frames
    max(start_s, f_s - max_frames + 1) .. f_s: (S, M, C), (S, M)."""
    back = jnp.arange(max_frames)
    frames = sample_frame[:, None] - back[None, :]  # (S, W)
    inside = frames >= sample_start[:, None]
    frames = jnp.clip(frames, 0, features.shape[0] - 1)
    return jax.vmap(lambda fr, ok: frame_sums(features[fr], cells[fr], valid[fr] & ok[:, None], num_cells))(
        frames, inside)


def loss_on_batch(params: Any, config: Planner3DConfig, data: Trajectories, index: jax.Array, key: jax.Array,
                  shape: BatchShape, train: bool = True) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The configured loss of the samples of one batch of trajectories (module docstring)."""
    config = config.resolved()
    model = config.model()
    k_sample, k_dropout = jax.random.split(key)
    traj, time, frame_valid, sample, start = sample_batch(k_sample, data, index, shape)
    rgb, depth = render_frames(data.walls[traj], data.target[traj], data.poses[traj, time], config.env_params())
    rngs = {"dropout": k_dropout} if train else {}
    features, cells, valid = model.apply(params, rgb, depth, data.poses[traj, time], train,
                                         method=Navigator3D.points, rngs=rngs)
    valid = valid & frame_valid[:, None]
    sums, counts = pooled_sums(features, cells, valid, sample, start, shape.max_frames, model.num_cells)
    plan: Plan = model.apply(params, sums, counts, None, None, train, method=Navigator3D.plan, rngs=rngs)
    e = traj[sample]
    batch = Batch(maps=jnp.zeros((shape.samples, 1)), poses=data.states[e], actions=data.actions[e],
                  time=time[sample], length=data.lengths[e])
    return planner_loss(plan, batch, reweighted=config.loss == "reweighted", beta=config.beta,
                        done_action=DONE, terms=config.loss_terms, kernel_size=MOTION_SIZE,
                        sample_weight=frame_valid[sample])


def init_state(key: jax.Array, config: Planner3DConfig) -> TrainState:
    """Fresh parameters (from ``key``) and optimiser state."""
    config = config.resolved()
    model = config.model()
    k_init, k_train = jax.random.split(key)
    params = model.init(k_init, method=Navigator3D.initialise)
    opt_state = config.optimizer().init(params)
    return TrainState(params=params, opt_state=opt_state, best_params=params,
                      best_val_loss=jnp.array(jnp.inf, jnp.float32), best_epoch=jnp.array(-1, jnp.int32),
                      epoch=jnp.array(0, jnp.int32), seed_key=jax.random.key_data(k_train))


@struct.dataclass
class EpochMetrics:
    train_loss: jax.Array
    val_loss: jax.Array
    val_accuracy: jax.Array


def _num_batches(count: int, shape: BatchShape) -> int:
    return max(count // shape.trajectories, 1)


VALIDATION_KEY = 12345  # the validation samples are drawn the same way every epoch


def validation_batches(data: Trajectories, shape: BatchShape) -> tuple[jax.Array, jax.Array]:
    """(index (n, E), keys (n,)): the validation trajectories in order, with sample keys
    from a fixed key, so every epoch's validation loss is over the same samples."""
    n = _num_batches(data.count, shape)
    index = jnp.arange(n * shape.trajectories).reshape(n, shape.trajectories) % data.count
    return index, jax.random.split(jax.random.key(VALIDATION_KEY), n)


def validation_step(params: Any, config: Planner3DConfig, data: Trajectories, shape: BatchShape,
                    index: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(loss, accuracy, samples) of one validation batch, dropout off."""
    loss, m = loss_on_batch(params, config, data, index, key, shape, train=False)
    return loss, m["accuracy"], m["samples"]


def _sample_mean(losses: jax.Array, acc: jax.Array, count: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean loss and accuracy over batches, weighted by the samples each holds."""
    total = jnp.maximum(count.sum(axis=0), 1.0)
    return (losses * count).sum(axis=0) / total, (acc * count).sum(axis=0) / total


def validation_loss(params: Any, config: Planner3DConfig, data: Trajectories, shape: BatchShape):
    """Mean loss and accuracy over the validation trajectories (``validation_batches``)."""
    index, keys = validation_batches(data, shape)
    _, out = jax.lax.scan(lambda _, step: (None, validation_step(params, config, data, shape, *step)), None,
                          (index, keys))
    return _sample_mean(*out)


def epoch_steps(state: TrainState, count: int, shape: BatchShape) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(update index (n,), trajectories (n, E), keys (n,)) of one epoch: the training
    trajectories shuffled by the seed's key and the epoch (the remainder batch dropped)."""
    n = _num_batches(count, shape)
    E = shape.trajectories
    key = jax.random.fold_in(jax.random.wrap_key_data(state.seed_key), state.epoch)
    k_order, k_steps = jax.random.split(key)
    order = jax.random.permutation(k_order, count)[: n * E].reshape(n, E)
    return jnp.arange(n), order, jax.random.split(k_steps, n)


def update_step(params: Any, opt_state: Any, epoch: jax.Array, step, config: Planner3DConfig, data: Trajectories,
                shape: BatchShape) -> tuple[Any, Any, jax.Array]:
    """One Adam update on batch ``step`` = (i, trajectories, key) of epoch ``epoch``:
    (params, opt_state, loss)."""
    config = config.resolved()
    i, idx, k = step
    n = _num_batches(data.count, shape)
    (loss, _), grads = jax.value_and_grad(loss_on_batch, has_aux=True)(params, config, data, idx, k, shape)
    updates, opt_state = config.optimizer().update(grads, opt_state, params)
    scale = lr_scale(config, epoch * n + i, config.epochs * n)
    updates = jax.tree_util.tree_map(lambda u: u * scale, updates)
    return optax.apply_updates(params, updates), opt_state, loss


def end_epoch(state: TrainState, params: Any, opt_state: Any, train_loss: jax.Array, val_loss: jax.Array,
              val_accuracy: jax.Array) -> tuple[TrainState, EpochMetrics]:
    """The state after an epoch: the new parameters, and them as the best if their
    validation loss is the lowest so far (model selection)."""
    better = val_loss < state.best_val_loss
    best = jax.tree_util.tree_map(lambda new, old: jnp.where(better, new, old), params, state.best_params)
    new_state = TrainState(params=params, opt_state=opt_state, best_params=best,
                           best_val_loss=jnp.where(better, val_loss, state.best_val_loss),
                           best_epoch=jnp.where(better, state.epoch, state.best_epoch),
                           epoch=state.epoch + 1, seed_key=state.seed_key)
    return new_state, EpochMetrics(train_loss=train_loss, val_loss=val_loss, val_accuracy=val_accuracy)


def train_epoch(state: TrainState, config: Planner3DConfig, train_data: Trajectories, val_data: Trajectories,
                train_shape: BatchShape, val_shape: BatchShape) -> tuple[TrainState, EpochMetrics]:
    """One pass over the shuffled training trajectories, then the validation loss, as one
    pure function (``lax.scan`` over the updates). ``EpochRunner`` runs the same pieces
    with the updates as separate calls of one compiled step: XLA on CPU runs this model's
    step several times slower inside a loop body than as a program of its own."""
    config = config.resolved()

    def update(carry, step):
        params, opt_state, loss = update_step(*carry, state.epoch, step, config, train_data, train_shape)
        return (params, opt_state), loss

    steps = epoch_steps(state, train_data.count, train_shape)
    (params, opt_state), losses = jax.lax.scan(update, (state.params, state.opt_state), steps)
    val_loss, val_acc = validation_loss(params, config, val_data, val_shape)
    return end_epoch(state, params, opt_state, losses.mean(), val_loss, val_acc)


class EpochRunner:
    """``train_epoch`` for a stack of seeds (leading axis of the state), driven from Python:
    each update and each validation batch is one call of a compiled, seed-vmapped step
    (the same pieces as ``train_epoch``: ``epoch_steps``, ``update_step``,
    ``validation_step``, ``end_epoch``). ``compile(state)`` compiles them for a state of
    that many seeds and returns the seconds it took."""

    def __init__(self, config: Planner3DConfig, train_data: Trajectories, val_data: Trajectories,
                 train_shape: BatchShape, val_shape: BatchShape) -> None:
        self.config = config = config.resolved()
        self.train_data, self.val_data = train_data, val_data
        self.train_shape, self.val_shape = train_shape, val_shape
        self._steps = jax.vmap(lambda s: epoch_steps(s, train_data.count, train_shape))
        self._update = jax.vmap(lambda p, o, e, st, d: update_step(p, o, e, st, config, d, train_shape),
                                in_axes=(0, 0, 0, 0, None))
        self._validate = jax.vmap(lambda p, d, i, k: validation_step(p, config, d, val_shape, i, k),
                                  in_axes=(0, None, None, None))
        self._end = jax.vmap(end_epoch)
        self.compiled = None

    def compile(self, state: TrainState) -> float:
        import time as _time

        t0 = _time.perf_counter()
        steps = jax.eval_shape(self._steps, state)
        one = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((x.shape[0],) + x.shape[2:], x.dtype), steps)
        index, keys = validation_batches(self.val_data, self.val_shape)
        losses = jax.ShapeDtypeStruct(state.epoch.shape, jnp.float32)
        self.compiled = (
            jax.jit(self._steps).lower(state).compile(),
            jax.jit(self._update).lower(state.params, state.opt_state, state.epoch, one, self.train_data).compile(),
            jax.jit(self._validate).lower(state.params, self.val_data, index[0], keys[0]).compile(),
            jax.jit(self._end).lower(state, state.params, state.opt_state, losses, losses, losses).compile(),
        )
        return _time.perf_counter() - t0

    def __call__(self, state: TrainState) -> tuple[TrainState, EpochMetrics]:
        if self.compiled is None:
            self.compile(state)
        steps_fn, update_fn, validate_fn, end_fn = self.compiled
        i, order, keys = steps_fn(state)
        params, opt_state, losses = state.params, state.opt_state, []
        for b in range(i.shape[1]):
            params, opt_state, loss = update_fn(params, opt_state, state.epoch, (i[:, b], order[:, b], keys[:, b]),
                                                self.train_data)
            losses.append(loss)
        index, vkeys = validation_batches(self.val_data, self.val_shape)
        out = [validate_fn(params, self.val_data, index[b], vkeys[b]) for b in range(index.shape[0])]
        val_loss, val_acc = _sample_mean(*(jnp.stack(x) for x in zip(*out)))
        return end_fn(state, params, opt_state, jnp.stack(losses).mean(axis=0), val_loss, val_acc)


# ------------------------------------------------------------------------------ rollouts


@struct.dataclass
class Levels:
    """Test tasks: walls (N, 2R+1, 2R+1), target (N, 2), start pose (N, 3)."""

    walls: jax.Array
    target: jax.Array
    start: jax.Array

    @property
    def count(self) -> int:
        return int(self.start.shape[0])


def sample_levels(key: jax.Array, count: int, params: Maze3DParams) -> Levels:
    """``count`` fresh mazes and tasks (``Maze3D.initial_state``), level n from fold_in(key, n)."""
    env = Maze3D(params.rooms, num_levels=0)
    keys = jax.vmap(lambda n: jax.random.fold_in(key, n))(jnp.arange(count))
    states = jax.jit(jax.vmap(lambda k: env.initial_state(k, params)))(keys)
    return Levels(walls=states.walls, target=states.target, start=states.pose)


@struct.dataclass
class Outcomes:
    """How the episodes ended: success (N,) bool, steps (N,) int32 (done included), the
    final poses (N, 3), and the first level's episode for figures: poses (max_steps + 1, 3),
    its last plan's value and reward maps (O, N, N)."""

    success: jax.Array
    steps: jax.Array
    end_poses: jax.Array
    first_poses: jax.Array
    first_value: jax.Array
    first_reward: jax.Array
    first_success: jax.Array
    first_steps: jax.Array


@struct.dataclass
class _Memory:
    """What a rollout keeps of the frames seen: running sums and counts (M, C), (M,), and
    with a window the last W frames' points (W, P, C), (W, P), (W, P) in a ring."""

    sums: jax.Array
    counts: jax.Array
    ring_features: jax.Array
    ring_cells: jax.Array
    ring_valid: jax.Array


def empty_memory(n: int, num_cells: int, points: int, channels: int, window: int) -> _Memory:
    """The memory of ``n`` episodes before their first frame."""
    W = max(window, 1)
    return _Memory(sums=jnp.zeros((n, num_cells, channels)), counts=jnp.zeros((n, num_cells), jnp.int32),
                   ring_features=jnp.zeros((n, W, points, channels)), ring_cells=jnp.zeros((n, W, points), jnp.int32),
                   ring_valid=jnp.zeros((n, W, points), bool))


def remember(memory: _Memory, t: jax.Array, features: jax.Array, cells: jax.Array, valid: jax.Array,
             window: int, num_cells: int) -> _Memory:
    """The memory of n episodes after their frame t (n,) with points (n, P, C), (n, P),
    (n, P): e_t = e_{t-1} + e'_t, n_t = n_{t-1} + n'_t; with a ``window`` W (0: none) less
    frame t - W's, which the ring's slot t mod W holds until frame t replaces it."""
    add = jax.vmap(lambda f, c, v: frame_sums(f, c, v, num_cells))(features, cells, valid)
    sums, counts = memory.sums + add[0], memory.counts + add[1]
    if window:
        slot = t % window
        rows = jnp.arange(t.shape[0])
        leaving = jax.vmap(lambda f, c, v: frame_sums(f, c, v, num_cells))(
            memory.ring_features[rows, slot], memory.ring_cells[rows, slot], memory.ring_valid[rows, slot])
        sums, counts = sums - leaving[0], counts - leaving[1]
        memory = memory.replace(ring_features=memory.ring_features.at[rows, slot].set(features),
                                ring_cells=memory.ring_cells.at[rows, slot].set(cells),
                                ring_valid=memory.ring_valid.at[rows, slot].set(valid))
    return memory.replace(sums=sums, counts=counts)


def rollout(params: Any, config: Planner3DConfig, levels: Levels, key: jax.Array) -> Outcomes:
    """Greedy episodes on all levels, ``rollout_batch`` running at a time: a slot whose
    episode ends takes the next level (one ``lax.while_loop`` over steps; module
    docstring). The motion noise of level n's step t comes from fold_in(fold_in(key, n), t)."""
    config = config.resolved()
    model = config.model()
    params_env = config.env_params()
    lattice = config.lattice()
    env = Maze3D(config.size, num_levels=0)
    N = levels.count
    P = min(config.rollout_batch, N)
    limit = int(config.max_steps or params_env.max_steps)
    W = config.window or 0
    M = model.num_cells

    def frame_points(walls, target, pose):
        rgb, depth = render_frames(walls, target, pose, params_env)
        return model.apply(params, rgb, depth, pose, False, method=Navigator3D.points)

    probe = jax.eval_shape(frame_points, levels.walls[:1], levels.target[:1], levels.start[:1])
    Pn, C = probe[0].shape[1], probe[0].shape[2]

    fresh_memory = lambda n: empty_memory(n, M, Pn, C, W)

    def state_of_level(idx):
        return jax.vmap(lambda w, tg, p: env.initial_state(jax.random.key(0), params_env).replace(
            walls=w, target=tg, pose=p))(levels.walls[idx], levels.target[idx], levels.start[idx])

    slot_level = jnp.arange(P, dtype=jnp.int32)
    state = state_of_level(slot_level)
    memory = fresh_memory(P)
    probe_plan = jax.eval_shape(lambda s, c: model.apply(params, s, c, None, None, False, method=Navigator3D.plan),
                                memory.sums, memory.counts)
    value = jnp.zeros(probe_plan.value.shape, probe_plan.value.dtype)
    outcome = (jnp.zeros(N, bool), jnp.zeros(N, jnp.int32), levels.start)
    first = (jnp.zeros((limit + 1, 3), jnp.float32).at[0].set(levels.start[0]), value[0], value[0],
             jnp.array(False), jnp.zeros((), jnp.int32))
    carry = (state, memory, value, jnp.zeros(P, jnp.int32), slot_level, jnp.ones(P, bool), jnp.int32(P), outcome,
             first, jnp.array(True))

    def cond(carry):
        return jnp.any(carry[5])

    def body(carry):
        state, memory, value, t, level, active, next_level, (succ, steps, ends), first, first_running = carry
        features, cells, valid = frame_points(state.walls, state.target, state.pose)
        memory = remember(memory, t, features, cells, valid, W, M)
        plan = model.apply(params, memory.sums, memory.counts, value, config.warm_start & (t > 0), False,
                           method=Navigator3D.plan)
        lattice_state = lattice.state_of(state.pose)
        action = jax.vmap(lambda sc, s: jnp.argmax(scores_at(sc, s)))(plan.scores, lattice_state)
        keys = jax.vmap(lambda n, tt: jax.random.fold_in(jax.random.fold_in(key, n), tt))(level, t)
        nstate, _, terminated, truncated, info = jax.vmap(
            lambda k, s, a: env.transition(k, s, a, params_env))(keys, state, action)
        ended = active & (terminated | truncated | (t + 1 >= limit))
        where = jnp.where(ended, level, N)
        succ = succ.at[where].set(info["success"], mode="drop")
        steps = steps.at[where].set(t + 1, mode="drop")
        ends = ends.at[where].set(nstate.pose, mode="drop")
        poses, _, _, _, _ = first
        recorded = (poses.at[t[0] + 1].set(nstate.pose[0]), plan.value[0], plan.reward[0], info["success"][0], t[0] + 1)
        first = select(first_running, recorded, first)
        first_running = first_running & ~ended[0]
        takes, new_level, next_level = refill_slots(ended, level, next_level, N)
        state = select(takes, state_of_level(new_level), nstate)
        memory = select(takes, fresh_memory(P), memory)
        t = jnp.where(takes, 0, t + 1)
        active = (active & ~ended) | takes
        return state, memory, plan.value, t, new_level, active, next_level, (succ, steps, ends), first, first_running

    out = jax.lax.while_loop(cond, body, carry)
    (succ, steps, ends), (poses, fvalue, freward, fsucc, fsteps) = out[7], out[8]
    poses = poses[jnp.minimum(jnp.arange(limit + 1), fsteps)]
    return Outcomes(success=succ, steps=steps, end_poses=ends, first_poses=poses, first_value=fvalue, first_reward=freward,
                    first_success=fsucc, first_steps=fsteps)


def optimal_steps(config: Planner3DConfig, levels: Levels, poses: Optional[jax.Array] = None) -> jax.Array:
    """(N,) the oracle's fewest lattice actions (done excluded) from each level's start, or
    from ``poses`` (N, 3) in it (``envs.maze3d_lattice.lattice_distances`` without the
    near-wall cost)."""
    lattice = config.resolved().lattice()

    def one(walls, target, pose):
        D = lattice_distances(lattice, walls, target, near_cost=0.0)
        s = lattice.state_of(pose)
        return D[s[0], s[1], s[2]]

    poses = levels.start if poses is None else poses
    return jax.lax.map(lambda x: one(*x), (levels.walls, levels.target, poses))


def progress(optimal: jax.Array, remaining: jax.Array) -> jax.Array:
    """Mean share of the way to the target that the episodes cover: the mean over levels
    of (L*_start - L*_end) / L*_start, with L* the oracle's fewest lattice actions from the
    start and from the final pose (``optimal_steps``); 1 for an episode that ends at the
    target, about 0 for a walk that gets nowhere, negative for one that moves away. A
    graded form of "beats a random policy" that counts the failed episodes' headway too."""
    start = jnp.where(jnp.isfinite(optimal) & (optimal > 0), optimal, jnp.nan)
    share = (start - jnp.where(jnp.isfinite(remaining), remaining, start)) / start
    return jnp.nanmean(share)


@struct.dataclass
class Evaluation:
    success: jax.Array
    spl: jax.Array
    progress: jax.Array
    outcomes: Outcomes


def evaluate(params: Any, config: Planner3DConfig, levels: Levels, optimal: jax.Array, key: jax.Array) -> Evaluation:
    """Success rate, mean SPL = success * L* / max(L, L*) (L the actions before done, L*
    ``optimal``) and ``progress`` of greedy rollouts."""
    out = rollout(params, config, levels, key)
    success = out.success.astype(jnp.float32)
    taken = (out.steps - 1).astype(jnp.float32)
    longest = jnp.maximum(taken, optimal)
    ratio = jnp.where(longest > 0, optimal / jnp.where(longest > 0, longest, 1.0), 1.0)
    ratio = jnp.where(jnp.isfinite(ratio), ratio, 0.0)
    headway = progress(optimal, optimal_steps(config, levels, out.end_poses))
    return Evaluation(success=success.mean(), spl=(success * ratio).mean(), progress=headway, outcomes=out)


__all__ = [
    "BatchShape", "DEFAULT_ITERATIONS", "Evaluation", "Levels", "MOTION_SIZE", "NUM_ACTIONS", "Outcomes",
    "EpochRunner", "Planner3DConfig", "Trajectories", "batch_shape", "end_epoch", "epoch_steps", "evaluate",
    "init_state", "loss_on_batch", "optimal_steps", "progress", "rollout", "sample_levels", "train_epoch", "trajectories",
    "update_step", "validation_loss", "validation_step",
]
