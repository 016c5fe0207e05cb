"""The loop rules of the navigation env (``envs.navigation``) and their state.

Loop (``loop_rule``, docs/reference.md#planners: "a loop (the same pose sequence repeating)"):

- ``"repeat"`` (default; the CALVIN reference's ``check_repeat`` with offset 5): after a
  move or turn to pose p_n (path p_0..p_n, p_0 the start), let r >= 5 be the smallest
  distance with p_{n-r} = p_n; a loop when the path has more than 10 poses, such an r
  exists, and the last r poses equal the r before them (p_{n-j} = p_{n-r-j}, j < r): the
  agent has gone round the same cycle twice (an oscillation of period q < 5 is caught once
  it has run 2 r steps, r the first multiple of q >= 5). A planner that warm-starts its
  value map can leave a pose it revisits, so a single revisit does not end the episode.
  State: ``RepeatState``, the last (max_steps + 1) // 2 + 1 pose indices o*H*W + r*W + c
  and a run counter per distance, updated elementwise each step (``repeat_step``).
- ``"revisit"`` (cheaper, stricter): the agent arrives at a pose it has occupied before
  without any new cell having been seen since that visit (the observation is then the one
  at that visit). Fully observable: any revisit. State: one bit per pose, the poses visited
  since a new cell was last seen, O(8 H W) bits (``pose_bit_set``, ``revisit_step``).

Poses are given as indices in [0, poses) (the env numbers them o*H*W + r*W + c).
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
from flax import struct

from envs.bits import ROW_BITS, word_bit
from jaxplan.errors import ConfigError

LOOP_RULES = ("repeat", "revisit")
REPEAT_OFFSET = 5  # check_repeat's offset: cycles shorter than this are caught as multiples


def checked_loop_rule(rule: str) -> str:
    """``rule`` if it is one of ``LOOP_RULES`` (checked where it is used too: params changed
    with ``replace(loop_rule=...)``, as ``envs.registry.make`` does, skip ``make_params``)."""
    if rule not in LOOP_RULES:
        raise ConfigError(f"unknown loop_rule {rule!r}; allowed: {', '.join(LOOP_RULES)}")
    return rule


# --------------------------------------------------------------------------- "revisit"


def pose_bit_set(index: jax.Array, num_words: int) -> jax.Array:
    """The set {index} as ``num_words`` uint32 words (bit i % 32 of word i // 32), built
    elementwise (no scatter): the "revisit" rule's state after the first pose."""
    mask = jnp.left_shift(jnp.uint32(1), (index % ROW_BITS).astype(jnp.uint32))
    words = jnp.arange(num_words, dtype=index.dtype)
    return jnp.where(words == index // ROW_BITS, mask, jnp.uint32(0))


def revisit_step(visited: jax.Array, index: jax.Array, grew: Optional[jax.Array]) -> tuple[jax.Array, jax.Array]:
    """Arrive at pose ``index``: the new visited set and whether the "revisit" rule holds.

    ``grew``: whether the view showed a new cell on arrival (None when fully observable): a
    new cell empties the set first, so only a revisit since the view last grew counts."""
    revisit = word_bit(visited[index // ROW_BITS], index % ROW_BITS)
    if grew is not None:
        revisit = revisit & ~grew
        visited = jnp.where(grew, jnp.zeros_like(visited), visited)
    return visited | pose_bit_set(index, visited.shape[0]), revisit


# --------------------------------------------------------------------------- "repeat"


def repeat_sizes(max_steps: int, poses: int) -> tuple[int, Any, Any, Any]:
    """Buffer length M and dtypes (poses, runs, times) of the "repeat" rule's state.

    A loop needs 2 r <= n + 1 <= max_steps + 1, so only distances r <= M = (max_steps + 1) // 2
    matter (M >= REPEAT_OFFSET so that p_{n - offset} is always in the buffer). Poses are
    stored as uint8 when they fit (``repeat_start`` fills the buffer with ``poses``), else int16; run counters
    saturate at M; times are uint8 / int16 / int32 with the dtype's maximum meaning "never"."""
    M = max((max_steps + 1) // 2, REPEAT_OFFSET)
    pose_dtype = jnp.uint8 if poses < 255 else jnp.int16
    run_dtype = jnp.uint8 if M < 255 else jnp.int16
    time_dtype = jnp.uint8 if max_steps < 255 else jnp.int16 if max_steps < 2**15 - 1 else jnp.int32
    return M, pose_dtype, run_dtype, time_dtype


@struct.dataclass
class RepeatState:
    """The "repeat" loop rule's state after the path p_0..p_n (``repeat_start``, ``repeat_step``).

    head: p_n; recent: (M,) p_{n-j} at index j - 1 (j = 1..M), newest first; runs: (M,)
    runs[j - 1] = min(M, number of consecutive i >= 0 with p_{n-i} = p_{n-j-i}), i.e. the
    Z-function of the reversed path, capped; latest: (poses,) for each pose the latest
    t <= n - offset with p_t = pose (dtype max: none), or None (``repeat_start``).

    Entries the path has not reached (``recent`` at j > n, ``latest`` of a pose not yet
    seen offset steps back) may hold anything (``repeat_start`` fills them, ``repeat_restart``
    keeps an old path's), so an auto-reset need not rewrite them; ``repeat_step`` gives the
    same flags either way:
    a stale pose at j > n can only be the nearest match r if no p_{n-j} with j <= n is,
    and then 2 r <= n + 1 fails; it can raise runs[j] only along an unbroken run that
    already compares all of the path back to p_0, n - j + 1 >= j poses when 2 j <= n + 1,
    so runs[j] >= j holds anyway; a stale time in ``latest`` is taken only at distances
    r >= offset, where p_{n-r} = p_n would have rewritten it, so runs[r] = 0 < r. (While
    n < offset the step writes latest[``recent``[offset - 1]] = n - offset: the sentinel
    ``poses`` is dropped, a stale pose gets a negative time, which gives r > n, or, wrapped
    to uint8, r < 0 or "never".)"""

    head: jax.Array
    recent: jax.Array
    runs: jax.Array
    latest: Optional[jax.Array] = None


def repeat_start(index: jax.Array, max_steps: int, poses: int, table: Optional[bool] = None) -> RepeatState:
    """The state of the path p_0 = ``index`` (a pose index in [0, poses)).

    ``table``: keep ``latest`` (one time per pose) to find r with a gather, or find r with a
    min over ``recent``. Default: the table when poses <= 4 (M + 1) (the 2D 15x15 mazes; the
    embodied mazes' 8 x 225 poses take the min)."""
    M, pose_dtype, run_dtype, time_dtype = repeat_sizes(max_steps, poses)
    head = jnp.asarray(index).astype(pose_dtype)
    never = jnp.iinfo(time_dtype).max
    if table is None:
        table = poses <= 4 * (M + 1)
    latest = jnp.full((poses,), never, time_dtype) if table else None
    return RepeatState(head, jnp.full((M,), poses, pose_dtype), jnp.zeros((M,), run_dtype), latest)


def repeat_restart(state: RepeatState, index: jax.Array) -> RepeatState:
    """The state of the path p_0 = ``index``, reusing ``state``'s buffers: ``repeat_step``
    then gives what it gives after ``repeat_start(index, ...)`` of the same sizes, since
    what the old path left in them cannot change a flag (``RepeatState``). An auto-reset that keeps
    the buffers skips rewriting them (``envs.navigation.NavigationEnv.reset_reusing``)."""
    return state.replace(head=jnp.asarray(index).astype(state.head.dtype))


def repeat_step(state: RepeatState, index: jax.Array, n: jax.Array, offset: int = REPEAT_OFFSET) -> tuple[RepeatState, jax.Array]:
    """Append p_n = ``index`` to the path; also say if the "repeat" rule holds at n.

    The rule (module docstring): with r >= offset the smallest distance such that
    p_{n-r} = p_n, true iff n + 1 > 2 offset, such an r exists, 2 r <= n + 1, and
    p_{n-j} = p_{n-r-j} for j < r. Incremental, O(M) elementwise work: r = n - latest[p_n]
    (latest is updated with p_{n-offset}, read off ``recent``; without the table, a min over
    ``recent``), and the last condition is runs[r] >= r, where runs is the Z-function of the
    reversed path, which a new pose updates elementwise: runs'[r] = runs[r] + 1 if
    p_n = p_{n-r} else 0. (A buffer of the path indexed by time, searched and shifted each
    step, does the same with two reductions and a dynamic slice, which costs more per step;
    see ``jaxplan bench env-speed``.)
    """
    M = state.runs.shape[0]
    n = jnp.asarray(n, jnp.int32)
    p = jnp.asarray(index).astype(state.recent.dtype)
    recent = jnp.concatenate([state.head[None], state.recent[:-1]])  # p_{n-j} at j - 1
    match = recent == p
    runs = jnp.where(match, jnp.minimum(state.runs, M - 1) + 1, 0).astype(state.runs.dtype)
    if state.latest is None:  # the nearest earlier p_n at distance >= offset: a min over the buffer
        distance = jnp.arange(1, M + 1)
        r = jnp.min(jnp.where(match & (distance >= offset), distance, M + 1))
        found = r <= M
        latest = None
    else:
        lagged = recent[offset - 1].astype(jnp.int32)  # p_{n - offset} (n < offset: see RepeatState)
        latest = state.latest.at[lagged].set(jnp.asarray(n - offset).astype(state.latest.dtype), mode="drop")
        last = latest[jnp.asarray(index, jnp.int32)].astype(jnp.int32)
        r = n - last
        found = (last != jnp.iinfo(state.latest.dtype).max) & (r >= offset)
    periodic = runs[jnp.clip(r - 1, 0, M - 1)].astype(jnp.int32) >= r
    return RepeatState(p, recent, runs, latest), (n + 1 > 2 * offset) & found & (2 * r <= n + 1) & periodic
