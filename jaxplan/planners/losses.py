"""Imitation losses of the differentiable planners (thesis, sec:calvin/method/train_loss;
docs/reference.md#planners).

A training sample is one time step t of one expert episode: the map as observed at t, and
the episode's poses and expert actions (padded to a common length T). With CE the softmax
cross-entropy,

- L_Q, standard: mean over the batch of CE(scores[:, pose_t], a_t).
- L_Q, trajectory-reweighted: (1 / B) sum_b sum_{j <= t_b} beta^(t_b - j)
  CE(scores_b[:, pose_j], a_j): the past poses of the episode are extra samples under the
  map observed at t, geometrically down-weighted with their age (the reference code's
  form; the thesis writes the weight as beta^(|T| - t), the distance to the target along
  the expert path, which the same extra samples turn into this form per sample).
- L_A (CALVIN): the same cross-entropy, on the availability logits before the threshold.
- L_P (CALVIN): CE of the motion logits 10 W[a_j] (2D: over the kh x kw offsets; embodied:
  of W[a_j, o_j] jointly over (o', offset)) against the observed offset pose_{j+1} - pose_j,
  over all transitions of the episode (done stays in place); offsets outside the kernel are
  masked. Mean over the episode's transitions, then over the batch.

Episode batches (fully observable maps only, where the map is the same at every time step
of an episode): one map per episode and the loss at all of the episode's poses, with each
pose weighted by the sum of its weights over the episode's time-step samples (1 for the
standard loss; sum_{t=j}^{L-1} beta^(t - j) = (1 - beta^(L - j)) / (1 - beta) reweighted)
and L_P weighted by the episode's length, all over the number of samples the batch holds.
The loss of an epoch is then that of time-step batches over the same samples; only which
samples share a batch changes.
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from jaxplan.planners.models import Plan, scores_at

LOSS_TERMS = ("lq", "lp", "la")


@struct.dataclass
class Batch:
    """A batch of time-step samples.

    maps: (B, H, W, C) float, the observation map at the sample's time.
    poses: (B, T, P) int, the episode's poses (P = 2: (r, c); P = 3: (o, r, c)).
    actions: (B, T) int, the expert actions (the last valid one is done).
    time: (B,) int, the sample's time step t.
    length: (B,) int, the number of valid steps (actions) of the episode.
    """

    maps: jax.Array
    poses: jax.Array
    actions: jax.Array
    time: jax.Array
    length: jax.Array


@struct.dataclass
class EpisodeBatch:
    """A batch of whole episodes on fully observable maps.

    maps: (E, H, W, C) float, the episode's map (the same at every time step).
    poses: (E, T, P) int, actions: (E, T) int, length: (E,) int, as in ``Batch``.
    """

    maps: jax.Array
    poses: jax.Array
    actions: jax.Array
    length: jax.Array


def cross_entropy(logits: jax.Array, label: jax.Array) -> jax.Array:
    """-log softmax(logits)[label] over the last axis."""
    return -jnp.take_along_axis(jax.nn.log_softmax(logits, axis=-1), label[..., None], axis=-1)[..., 0]


def history_weights(time: jax.Array, num_steps: int, reweighted: bool, beta: float) -> jax.Array:
    """(B, T) weights of the episode's poses j for samples at ``time``: beta^(t - j) for
    j <= t when reweighted, else 1 at j = t only."""
    j = jnp.arange(num_steps)[None, :]
    t = time[:, None]
    if not reweighted:
        return (j == t).astype(jnp.float32)
    age = (t - j).astype(jnp.float32)
    return jnp.where(j <= t, jnp.power(jnp.float32(beta), jnp.maximum(age, 0.0)), 0.0)


def episode_weights(length: jax.Array, num_steps: int, reweighted: bool, beta: float) -> jax.Array:
    """(E, T) weights of the poses j of whole episodes of ``length``: the sum of
    ``history_weights`` over the episode's samples t < L, i.e. 1 for j < L (standard), or
    (1 - beta^(L - j)) / (1 - beta) (reweighted); 0 for j >= L."""
    j = jnp.arange(num_steps)[None, :]
    remaining = (length[:, None] - j).astype(jnp.float32)
    inside = remaining > 0
    if not reweighted:
        return inside.astype(jnp.float32)
    b = jnp.float32(beta)
    return jnp.where(inside, (1.0 - jnp.power(b, jnp.maximum(remaining, 0.0))) / (1.0 - b), 0.0)


def _scores_at_poses(scores: jax.Array, poses: jax.Array) -> jax.Array:
    """scores (B, A, ...) at every pose (B, T, P) -> (B, T, A)."""
    return jax.vmap(lambda s, ps: jax.vmap(lambda p: scores_at(s, p))(ps))(scores, poses)


def motion_targets(poses: jax.Array, actions: jax.Array, done_action: int, kernel_size: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per transition: the (orientation-and-)offset class the motion kernel should predict,
    the orientation it is conditioned on (embodied; zeros in 2D), and a mask of offsets that
    fit in the kernel. poses (B, T, P), actions (B, T) -> three (B, T) arrays."""
    nxt = jnp.concatenate([poses[:, 1:], poses[:, -1:]], axis=1)
    nxt = jnp.where((actions == done_action)[..., None], poses, nxt)
    delta = nxt[..., -2:] - poses[..., -2:]
    half = kernel_size // 2
    inside = jnp.all(jnp.abs(delta) <= half, axis=-1)
    cls = (jnp.clip(delta[..., 0], -half, half) + half) * kernel_size + jnp.clip(delta[..., 1], -half, half) + half
    if poses.shape[-1] == 3:
        cls = nxt[..., 0] * kernel_size * kernel_size + cls
        orientation = poses[..., 0]
    else:
        orientation = jnp.zeros_like(cls)
    return cls, orientation, inside


def _weighted_terms(
    plan: Plan,
    poses: jax.Array,
    actions: jax.Array,
    valid: jax.Array,
    w: jax.Array,
    count: jax.Array | int,
    lp_weight: jax.Array | None,
    done_action: int,
    terms: Sequence[str],
    kernel_size: int,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """(q (B, T, A), L_Q, L_A, L_P) of a batch whose pose j of row b has weight w[b, j], over
    ``count`` samples. L_P: the mean over each row's transitions, then the mean over rows
    (``lp_weight`` None) or their sum weighted by ``lp_weight`` (B,) over ``count``."""
    q = _scores_at_poses(plan.scores, poses)  # (B, T, A)
    lq = (w * cross_entropy(q, actions)).sum() / count
    zero = jnp.zeros((), jnp.float32)
    la = lp = zero
    if plan.availability_logits is not None and "la" in terms:
        logits = _scores_at_poses(plan.availability_logits, poses)
        la = (w * cross_entropy(logits, actions)).sum() / count
    if plan.motion_logits is not None and "lp" in terms:
        cls, orientation, inside = motion_targets(poses, actions, done_action, kernel_size)
        if plan.motion_logits.ndim == 3:  # (A, O, O*k*k)
            logits = plan.motion_logits[actions, orientation]
        else:
            logits = plan.motion_logits[actions]
        mask = (valid & inside).astype(jnp.float32)
        per_episode = (mask * cross_entropy(logits, cls)).sum(1) / jnp.maximum(mask.sum(1), 1.0)
        lp = per_episode.mean() if lp_weight is None else (lp_weight * per_episode).sum() / count
    return q, lq, la, lp


def _masked(batch) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(valid (B, T), actions, poses) with the padding past each episode's length zeroed."""
    T = batch.actions.shape[1]
    valid = jnp.arange(T)[None, :] < batch.length[:, None]
    return valid, jnp.where(valid, batch.actions, 0), jnp.where(valid[..., None], batch.poses, 0)


def _total(lq, la, lp, terms, accuracy, count) -> tuple[jax.Array, dict[str, jax.Array]]:
    total = (lq if "lq" in terms else jnp.zeros((), jnp.float32)) + la + lp
    return total, {"loss": total, "lq": lq, "la": la, "lp": lp, "accuracy": accuracy,
                   "samples": jnp.asarray(count, jnp.float32)}


def planner_loss(
    plan: Plan,
    batch: Batch,
    reweighted: bool,
    beta: float,
    done_action: int,
    terms: Sequence[str] = LOSS_TERMS,
    kernel_size: int = 3,
    sample_weight: Optional[jax.Array] = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """L_Q (+ L_A + L_P where the model has them and ``terms`` asks for them) of time-step
    samples; see module docstring. ``sample_weight`` (B,) 0/1 leaves samples out (a batch
    of fixed shape holding fewer real samples): every mean is then over the samples kept.
    Returns (total, {"loss", "lq", "la", "lp", "accuracy", "samples"})."""
    B, T = batch.actions.shape
    valid, actions, poses = _masked(batch)
    w = history_weights(batch.time, T, reweighted, beta) * valid
    if sample_weight is None:
        count, lp_weight, keep = B, None, jnp.ones((B,), jnp.float32)
    else:
        keep = jnp.asarray(sample_weight, jnp.float32)
        w = w * keep[:, None]
        count, lp_weight = jnp.maximum(keep.sum(), 1.0), keep
    q, lq, la, lp = _weighted_terms(plan, poses, actions, valid, w, count, lp_weight, done_action, terms, kernel_size)
    now = jnp.clip(batch.time, 0, T - 1)
    q_now = jnp.take_along_axis(q, now[:, None, None], axis=1)[:, 0]
    a_now = jnp.take_along_axis(actions, now[:, None], axis=1)[:, 0]
    accuracy = (keep * (jnp.argmax(q_now, -1) == a_now)).sum() / count
    return _total(lq, la, lp, terms, accuracy, count)


def episode_loss(
    plan: Plan,
    batch: EpisodeBatch,
    reweighted: bool,
    beta: float,
    done_action: int,
    terms: Sequence[str] = LOSS_TERMS,
    kernel_size: int = 3,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """``planner_loss`` of all the time-step samples of whole episodes (module docstring):
    the same terms with ``episode_weights``, over the batch's number of samples; accuracy
    over every pose."""
    T = batch.actions.shape[1]
    valid, actions, poses = _masked(batch)
    count = batch.length.sum()
    w = episode_weights(batch.length, T, reweighted, beta) * valid
    q, lq, la, lp = _weighted_terms(plan, poses, actions, valid, w, count, batch.length.astype(jnp.float32),
                                    done_action, terms, kernel_size)
    correct = (jnp.argmax(q, -1) == actions) & valid
    accuracy = correct.sum() / count
    return _total(lq, la, lp, terms, accuracy, count)
