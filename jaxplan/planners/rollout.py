"""Closed-loop navigation with a planner (thesis sec. "Inference time rollouts").

At every step the plan is recomputed from the observation map so far; V is warm-started
from the previous step's V (reset at the start of each episode; GPPN has no V), and the
agent takes the action with the highest score at its pose. Episodes run in
``envs.navigation.NavigationEnv``, which ends them on done, an illegal or disabled action, a
loop (its default rule, the reference's: the same cycle of poses twice in a row), or its
step limit. One ``lax.while_loop`` per batch of levels (vmapped over levels),
stopping when every episode in the batch has ended; trajectories go to fixed-size buffers.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from envs import grid
from envs.navigation import NavigationEnv
from jaxplan.planners.data import single_level_params
from jaxplan.planners.models import Plan, scores_at


@struct.dataclass
class Rollout:
    """One episode (leading level axis when batched).

    success: () bool, done pressed at the target. steps: () int32, actions taken (done
    included). failure: () int32, ``envs.navigation`` FAILURE_* code. poses: (max_steps + 1, P)
    int32, the visited poses (the last one repeated after the end). last_map: the final
    observation map (H, W, C); last_value / last_reward: the plan's V and reward map at the
    last step (for figures).
    """

    success: jax.Array
    steps: jax.Array
    failure: jax.Array
    poses: jax.Array
    last_map: jax.Array
    last_value: jax.Array
    last_reward: jax.Array


PlanFn = Callable[[jax.Array, jax.Array, jax.Array], Plan]  # (maps, v0, warm) -> Plan


def rollout_episode(env: NavigationEnv, plan_fn: PlanFn, params: Any, warm_start: bool = True) -> Rollout:
    """One greedy episode in a one-level environment (``single_level_params``, unbatched).

    ``plan_fn(maps (1, H, W, C), v0 (1, ...), warm (1,))`` returns a batch-1 ``Plan``.
    """
    max_steps = int(params.max_steps)
    obs, state = env.reset(jax.random.key(0), params)
    probe = jax.eval_shape(lambda m: plan_fn(m[None], None, None), obs["map"])
    value0 = jnp.zeros(probe.value.shape[1:], probe.value.dtype)
    poses = jnp.zeros((max_steps + 1,) + obs["pose"].shape, jnp.int32).at[0].set(obs["pose"])

    def cond(carry):
        return ~carry[2]

    def body(carry):
        obs, state, _, t, value, success, failure, poses, _, last_value, last_reward = carry
        plan = plan_fn(obs["map"][None], value[None], jnp.reshape(warm_start & (t > 0), (1,)))
        action = jnp.argmax(scores_at(plan.scores[0], obs["pose"]))
        nobs, nstate, _, terminated, truncated, info = env.step(jax.random.key(0), state, action, params)
        ended = terminated | truncated
        poses = poses.at[t + 1].set(nobs["pose"])
        return (nobs, nstate, ended, t + 1, plan.value[0], info["success"], info["failure"], poses,
                obs["map"], plan.value[0], plan.reward[0])

    init = (obs, state, jnp.array(False), jnp.zeros((), jnp.int32), value0, jnp.array(False),
            jnp.zeros((), jnp.int32), poses, obs["map"], value0, value0)
    out = jax.lax.while_loop(cond, body, init)
    _, _, _, steps, _, success, failure, poses, last_map, last_value, last_reward = out
    # Repeat the final pose over the unused tail of the buffer.
    index = jnp.minimum(jnp.arange(max_steps + 1), steps)
    poses = poses[index]
    return Rollout(success=success, steps=steps, failure=failure, poses=poses, last_map=last_map,
                   last_value=last_value, last_reward=last_reward)


def rollout_levels(
    env: NavigationEnv,
    plan_fn: PlanFn,
    walls: jax.Array,
    start: jax.Array,
    target: jax.Array,
    max_steps: int | None = None,
    warm_start: bool = True,
) -> Rollout:
    """``rollout_episode`` on every level (vmapped); leaves get a leading level axis."""
    params = single_level_params(env, walls, start, target, max_steps=max_steps)
    return jax.vmap(lambda p: rollout_episode(env, plan_fn, p, warm_start))(params)


@struct.dataclass
class Outcomes:
    """How the episodes on a set of levels ended: success (N,) bool, steps (N,) int32
    (actions taken, done included), failure (N,) int32 (``envs.navigation`` FAILURE_*)."""

    success: jax.Array
    steps: jax.Array
    failure: jax.Array


def select(mask: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``mask`` (P,) is true, else ``old``, leaf by leaf (leading axis P)."""
    return jax.tree_util.tree_map(
        lambda a, b: jnp.where(jnp.reshape(mask, mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def refill_slots(ended: jax.Array, level: jax.Array, next_level: jax.Array, count: int):
    """A pool's slots whose episode ``ended`` (P,) take the next of ``count`` levels, in slot
    order: (takes (P,), each slot's level, the next level not yet taken)."""
    rank = next_level + jnp.cumsum(ended) - 1
    takes = ended & (rank < count)
    new_level = jnp.where(takes, rank, level).astype(jnp.int32)
    return takes, new_level, next_level + jnp.sum(takes).astype(jnp.int32)


def rollout_pool(
    env: NavigationEnv,
    plan_fn: PlanFn,
    walls: jax.Array,
    start: jax.Array,
    target: jax.Array,
    pool_size: int,
    max_steps: int | None = None,
    warm_start: bool = True,
) -> tuple[Outcomes, Rollout]:
    """Greedy episodes on all N levels with ``pool_size`` episodes running at a time.

    Same episodes as ``rollout_levels`` (the policy is deterministic), but a slot whose
    episode ends takes the next level at once, so the work is about the sum of the episode
    lengths rather than (number of batches) x (longest episode in a batch): one
    ``lax.while_loop`` over steps, the planner called on the whole pool (a batch of
    ``pool_size`` maps) at every step. Returns the outcomes of all levels and the full
    ``Rollout`` (trajectory, last maps) of the first level, which slot 0 runs first.
    """
    N = walls.shape[0]
    P = min(pool_size, N)
    bank = single_level_params(env, walls, start, target, max_steps=max_steps)
    limit = int(bank.max_steps)
    level_params = lambda idx: jax.tree_util.tree_map(lambda x: x[idx], bank)
    reset = jax.vmap(lambda p: env.reset(jax.random.key(0), p))
    step = jax.vmap(lambda s, a, p: env.step(jax.random.key(0), s, a, p))

    slot_level = jnp.arange(P, dtype=jnp.int32)
    obs, state = reset(level_params(slot_level))
    probe = jax.eval_shape(lambda m: plan_fn(m, None, None), obs["map"])
    value = jnp.zeros(probe.value.shape, probe.value.dtype)
    outcome = Outcomes(success=jnp.zeros(N, bool), steps=jnp.zeros(N, jnp.int32), failure=jnp.zeros(N, jnp.int32))
    first = Rollout(success=jnp.array(False), steps=jnp.zeros((), jnp.int32), failure=jnp.zeros((), jnp.int32),
                    poses=jnp.zeros((limit + 1,) + obs["pose"].shape[1:], jnp.int32).at[0].set(obs["pose"][0]),
                    last_map=obs["map"][0], last_value=value[0], last_reward=value[0])
    carry = (obs, state, value, jnp.zeros(P, jnp.int32), slot_level, jnp.ones(P, bool), jnp.int32(P), outcome,
             first, jnp.array(True))

    def cond(carry):
        return jnp.any(carry[5])

    def body(carry):
        obs, state, value, t, level, active, next_level, out, first, first_running = carry
        plan = plan_fn(obs["map"], value, warm_start & (t > 0))
        action = jax.vmap(lambda sc, pose: jnp.argmax(scores_at(sc, pose)))(plan.scores, obs["pose"])
        params = level_params(level)
        nobs, nstate, _, terminated, truncated, info = step(state, action, params)
        ended = active & (terminated | truncated)
        # Record the finished episodes (inactive slots write out of range: dropped).
        where = jnp.where(ended, level, N)
        out = Outcomes(success=out.success.at[where].set(info["success"], mode="drop"),
                       steps=out.steps.at[where].set(t + 1, mode="drop"),
                       failure=out.failure.at[where].set(info["failure"], mode="drop"))
        # Slot 0's first episode is level 0's: keep its trajectory and last plan.
        recorded = Rollout(success=info["success"][0], steps=t[0] + 1, failure=info["failure"][0],
                           poses=first.poses.at[t[0] + 1].set(nobs["pose"][0]), last_map=obs["map"][0],
                           last_value=plan.value[0], last_reward=plan.reward[0])
        first = select(first_running, recorded, first)
        first_running = first_running & ~ended[0]
        takes, new_level, next_level = refill_slots(ended, level, next_level, N)
        fresh_obs, fresh_state = reset(level_params(new_level))
        obs = select(takes, fresh_obs, nobs)
        state = select(takes, fresh_state, nstate)
        t = jnp.where(takes, 0, t + 1)
        active = (active & ~ended) | takes
        return obs, state, plan.value, t, new_level, active, next_level, out, first, first_running

    out = jax.lax.while_loop(cond, body, carry)
    outcomes, first = out[7], out[8]
    # Repeat the final pose over the unused tail of the trajectory buffer.
    first = first.replace(poses=first.poses[jnp.minimum(jnp.arange(limit + 1), first.steps)])
    return outcomes, first


def optimal_steps(embodied: bool, walls: jax.Array, start: jax.Array, target: jax.Array) -> jax.Array:
    """Actions (done excluded) of a shortest path from ``start``: moves of a shortest
    Euclidean path (2D, ``grid.shortest_path_move_counts``) or fewest embodied actions."""
    if embodied:
        d = grid.embodied_shortest_path_lengths(walls, target)
        return d[start[0], start[1], start[2]]
    return grid.shortest_path_move_counts(walls, target)[start[0], start[1]]


def success_and_spl(rollout: "Rollout | Outcomes", optimal: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per episode: success (float) and SPL = success * L* / max(L, L*), with L the actions
    taken before done and L* the shortest path's (Anderson et al. 2018)."""
    success = rollout.success.astype(jnp.float32)
    taken = (rollout.steps - 1).astype(jnp.float32)  # a success ends with done
    longest = jnp.maximum(taken, optimal)
    ratio = jnp.where(longest > 0, optimal / jnp.where(longest > 0, longest, 1.0), 1.0)  # 0 / 0 = 1
    return success, success * ratio
