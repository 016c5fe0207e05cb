"""Grid navigation (the thesis' 2D maze task, planners.md "Grid task"), three modes.

- ``"fully-observable"``: 9 actions (``envs.grid.MOVES``, done = 8, corner rule); the map
  has channels [wall, target one-hot].
- ``"partially-observable"``: the same moves; the map has channels [seen wall, seen free,
  target if seen], where "seen" accumulates (logical or) the cells visible from every pose
  so far within a (2R+1)^2 window (R = 2) with occlusion (``envs.visibility``; rule
  ``visibility``: "ray", line of sight between cell centres, by default, or "shadow", the
  CALVIN reference code's angular shadow casting). The target bit stays on once the target
  cell was seen.
- ``"embodied"``: pose (o, r, c), 5 actions (forward, backward, turn right, turn left,
  done; ``envs.grid.EMBODIED_*``), the partially observable map.

Observation: ``{"map": float32 (H, W, C), "pose": int32 (2,) = (r, c) or (3,) = (o, r, c)}``.

Episode end (planners.md): ``terminated`` on done (success, reward +1, iff the agent's
cell is the target; orientation is ignored), on an illegal move (into a wall, off the map,
across a blocked corner; the agent does not move), on a disabled action (backward while
``backward_enabled`` is False, as in the reference; the agent does not move), and on a
loop; ``truncated`` when ``max_steps`` steps have been taken without termination. Reward 0
otherwise. Out-of-range action indices count as illegal moves.

Loop (``loop_rule``, planners.md "a loop (the same pose sequence repeating)"):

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
  since a new cell was last seen, O(8 H W) bits.

``info["failure"]`` codes (``FAILURE_*``): 0 none (running or success), 1 done away from
the target, 2 illegal move, 3 disabled action, 4 loop, 5 time limit (truncated).

Levels come from a bank in the params (walls, start, target per level); reset draws one
uniformly with its key: a gather, no maze generation inside reset or step.

Speed: the wall map is also kept bit-packed (one uint32 per padded row, so W + 2R <= 32,
``envs.visibility.pack_rows``), and so is the seen map in the state; a move reads two row
words, the view five, and everything else is elementwise on a few words per env. The fully
observable map of each level is built once in the params (``maps``), so an observation is
one row copy, and the step declares that it ignores its key (``step_uses_key = False``), so
auto-reset skips a key split per env and step. An auto-reset keeps the "repeat" rule's
buffers (``reset_reusing``, ``repeat_restart``) instead of selecting fresh ones, which
rewrote about 430 bytes per env and step.
"""

from __future__ import annotations

import functools
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import grid, render as render_lib
from envs.core import EnvParams, Environment
from envs.spaces import Box, Dict, Discrete
from envs.visibility import (
    DEFAULT_RADIUS,
    DEFAULT_RULE,
    ROW_BITS,
    checked_rule,
    pack_rows,
    window_visibility_rows,
)
from jaxplan.errors import ConfigError

FULLY_OBSERVABLE = "fully-observable"
PARTIALLY_OBSERVABLE = "partially-observable"
EMBODIED = "embodied"
MODES = (FULLY_OBSERVABLE, PARTIALLY_OBSERVABLE, EMBODIED)

FAILURE_NONE = 0
FAILURE_FALSE_DONE = 1
FAILURE_ILLEGAL_MOVE = 2
FAILURE_DISABLED_ACTION = 3
FAILURE_LOOP = 4
FAILURE_TIME_LIMIT = 5
FAILURE_NAMES = ("none", "false_done", "illegal_move", "disabled_action", "loop", "time_limit")

LOOP_RULES = ("repeat", "revisit")
REPEAT_OFFSET = 5  # check_repeat's offset: cycles shorter than this are caught as multiples

DEFAULT_MAX_STEPS = {FULLY_OBSERVABLE: 200, PARTIALLY_OBSERVABLE: 500, EMBODIED: 500}


def _mix32(x: jax.Array) -> jax.Array:
    """A 32-bit integer finaliser (xor-shift-multiply, "lowbias32"): a bijection of uint32
    whose output bits each depend on all input bits."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def draw_index(key: jax.Array, n: int) -> jax.Array:
    """An index in [0, n) from a PRNG key, by hashing the key's bits (int32 scalar).

    The key's data (already the output of JAX's generator when it comes from ``split`` or
    ``fold_in``) is folded through ``_mix32`` and reduced modulo n (bias <= n / 2**32).
    This costs a few integer ops instead of a threefry evaluation (``randint``'s two
    threefry draws took about 40% of an auto-reset step of the fully observable env).
    Keys made by ``jax.random.key(i)`` for consecutive seeds still give well-mixed indices.
    """
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    words = jnp.asarray(data).astype(jnp.uint32).reshape(-1)
    h = jnp.uint32(0x9E3779B9)
    for i in range(words.shape[0]):
        h = _mix32(h ^ words[i])
    return (h % jnp.uint32(n)).astype(jnp.int32)


def _bit(word: jax.Array, index: jax.Array) -> jax.Array:
    """Bit ``index`` of a uint32 word, as bool."""
    return (jnp.right_shift(word, jnp.asarray(index).astype(jnp.uint32)) & jnp.uint32(1)) != 0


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
    the buffers skips rewriting them (``NavigationEnv.reset_reusing``)."""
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
    step, did the same with two reductions and a dynamic slice; it made the fully observable
    env's auto-reset step about 1.5 times slower.)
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


@struct.dataclass(kw_only=True)
class NavigationParams(EnvParams):
    """A level bank and the episode rules (build it with ``NavigationEnv.make_params``).

    walls (N, H, W) bool (True = wall); start (N, 2) = (r, c), or (N, 3) = (o, r, c) in
    embodied mode; target (N, 2); wall_rows (N, H + 2R) uint32, the same walls padded by R
    wall cells and bit-packed (``envs.visibility.pack_rows``; moves and views read these);
    maps (N, H, W, 2) float32, fully observable mode only, each level's observation map
    [wall, target one-hot], built once so that an observation is one row copy
    (``NavigationEnv.get_obs``). Change levels through ``make_params``, not
    ``replace(walls=...)``. Static: ``max_steps``
    (from EnvParams), ``view_radius`` R, ``backward_enabled`` (embodied), ``loop_detection``,
    ``loop_rule`` (``LOOP_RULES``, module docstring), ``visibility`` (``envs.visibility``
    ``VISIBILITY_RULES``).
    """

    walls: jax.Array
    start: jax.Array
    target: jax.Array
    wall_rows: jax.Array
    maps: Optional[jax.Array] = None
    view_radius: int = struct.field(pytree_node=False, default=DEFAULT_RADIUS)
    backward_enabled: bool = struct.field(pytree_node=False, default=False)
    loop_detection: bool = struct.field(pytree_node=False, default=True)
    loop_rule: str = struct.field(pytree_node=False, default="repeat")
    visibility: str = struct.field(pytree_node=False, default=DEFAULT_RULE)

    @property
    def num_levels(self) -> int:
        return int(self.walls.shape[0])


@struct.dataclass
class NavigationState:
    """level: bank index; pose: (r, c) or (o, r, c); time: steps taken; visited (loop rule
    "revisit"): uint32 words, bit o*H*W + r*W + c set for the poses visited since the view
    last grew; repeat (loop rule "repeat"): ``RepeatState``; seen: (H + 2R,) uint32 bit-packed
    seen map (bit c + R of word r + R), None if fully observable."""

    level: jax.Array
    pose: jax.Array
    time: jax.Array
    visited: Optional[jax.Array] = None
    repeat: Optional[RepeatState] = None
    seen: Optional[jax.Array] = None


class NavigationEnv(Environment[NavigationState, NavigationParams]):
    """Grid navigation in one of ``MODES`` (module docstring)."""

    observation_from_state = True
    step_uses_key = False  # deterministic transitions

    def __init__(
        self, mode: str, render_scale: int = 16, default_num_levels: int = 1024, visibility: str = DEFAULT_RULE
    ):
        """``visibility``: the rule ``make_params`` uses unless told otherwise (``envs.visibility``)."""
        if mode not in MODES:
            raise ConfigError(f"unknown navigation mode {mode!r}; allowed: {', '.join(MODES)}")
        self.mode = mode
        self.visibility = checked_rule(visibility)
        self.render_scale = int(render_scale)
        self.default_num_levels = int(default_num_levels)
        self.name = f"Navigation-{mode}"

    def __repr__(self) -> str:
        return f"NavigationEnv({self.mode!r})"

    # ----------------------------------------------------------------- configuration
    @property
    def embodied(self) -> bool:
        return self.mode == EMBODIED

    @property
    def partial(self) -> bool:
        return self.mode != FULLY_OBSERVABLE

    @property
    def num_actions(self) -> int:
        return grid.NUM_EMBODIED_ACTIONS if self.embodied else grid.NUM_ACTIONS

    @property
    def num_channels(self) -> int:
        return 3 if self.partial else 2

    def make_params(
        self,
        tasks: Any,
        max_steps: Optional[int] = None,
        backward_enabled: bool = False,
        loop_detection: bool = True,
        view_radius: int = DEFAULT_RADIUS,
        loop_rule: str = "repeat",
        visibility: Optional[str] = None,
    ) -> NavigationParams:
        """Params from any struct with fields walls (N,H,W), start (N,2|3), target (N,2)
        (e.g. ``envs.datasets.sample_tasks``); one level (H,W), (2|3,), (2,) is also taken."""
        walls = jnp.asarray(tasks.walls, bool)
        start = jnp.asarray(tasks.start, jnp.int32)
        target = jnp.asarray(tasks.target, jnp.int32)
        if walls.ndim == 2:
            walls, start, target = walls[None], start[None], target[None]
        n = walls.shape[0]
        pose_size = 3 if self.embodied else 2
        if walls.ndim != 3 or start.shape != (n, pose_size) or target.shape != (n, 2):
            raise ValueError(
                f"{self.mode} levels need walls (N,H,W), start (N,{pose_size}), target (N,2); got "
                f"{walls.shape}, {start.shape}, {target.shape}"
            )
        if view_radius < 1:
            raise ValueError(f"view_radius must be >= 1, got {view_radius}")
        self._checked_loop_rule(loop_rule)
        visibility = checked_rule(self.visibility if visibility is None else visibility, view_radius)
        steps = int(DEFAULT_MAX_STEPS[self.mode] if max_steps is None else max_steps)
        poses = (grid.NUM_ORIENTATIONS if self.embodied else 1) * walls.shape[1] * walls.shape[2]
        if loop_rule == "repeat" and poses > np.iinfo(np.int16).max:
            raise ValueError(f"loop_rule 'repeat' stores poses as int16: {poses} poses is too many; use 'revisit'")
        return NavigationParams(
            walls=walls,
            start=start,
            target=target,
            wall_rows=pack_rows(walls, view_radius),
            maps=None if self.partial else level_maps(walls, target),
            max_steps=steps,
            view_radius=int(view_radius),
            backward_enabled=bool(backward_enabled),
            loop_detection=bool(loop_detection),
            loop_rule=loop_rule,
            visibility=visibility,
        )

    @property
    def default_params(self) -> NavigationParams:
        """A bank of ``default_num_levels`` 15x15 perfect mazes (7x7 cells), expert paths of
        at least 15 moves (``envs.datasets.sample_tasks``, key 0), built once per process;
        with this env's ``visibility`` rule."""
        return _default_params(self.mode, self.default_num_levels, self.visibility)

    def observation_space(self, params: NavigationParams) -> Dict:
        _, H, W = params.walls.shape
        if self.embodied:
            high = np.array([grid.NUM_ORIENTATIONS - 1, H - 1, W - 1], np.int32)
        else:
            high = np.array([H - 1, W - 1], np.int32)
        pose = Box(low=np.zeros_like(high), high=high, shape=high.shape, dtype=jnp.int32)
        return Dict({"map": Box(low=0.0, high=1.0, shape=(H, W, self.num_channels), dtype=jnp.float32), "pose": pose})

    def action_space(self, params: NavigationParams) -> Discrete:
        return Discrete(self.num_actions)

    # ----------------------------------------------------------------- dynamics
    def _num_poses(self, H: int, W: int) -> int:
        return (grid.NUM_ORIENTATIONS if self.embodied else 1) * H * W

    def _num_words(self, H: int, W: int) -> int:
        return -(-self._num_poses(H, W) // ROW_BITS)

    @staticmethod
    def _checked_loop_rule(rule: str) -> str:
        """``rule`` if it is one of ``LOOP_RULES`` (checked where it is used too: params changed
        with ``replace(loop_rule=...)``, as ``envs.registry.make`` does, skip ``make_params``)."""
        if rule not in LOOP_RULES:
            raise ConfigError(f"unknown loop_rule {rule!r}; allowed: {', '.join(LOOP_RULES)}")
        return rule

    def _pose_index(self, pose: jax.Array, H: int, W: int) -> jax.Array:
        """Bit index o*H*W + r*W + c of a pose in the visited set (o = 0 in the 2D modes)."""
        index = pose[-2] * W + pose[-1]
        return index + pose[0] * (H * W) if self.embodied else index

    def _pose_bits(self, pose: jax.Array, H: int, W: int) -> jax.Array:
        """The visited bit set {pose}, uint32 words, built elementwise (no scatter)."""
        index = self._pose_index(pose, H, W)
        mask = jnp.left_shift(jnp.uint32(1), (index % ROW_BITS).astype(jnp.uint32))
        words = jnp.arange(self._num_words(H, W), dtype=index.dtype)
        return jnp.where(words == index // ROW_BITS, mask, jnp.uint32(0))

    @staticmethod
    def _is_legal(params: NavigationParams, level: jax.Array, pos: jax.Array, delta: jax.Array) -> jax.Array:
        """``envs.grid.is_legal`` for the move ``delta`` from ``pos``, from two packed row words:
        the destination is free and, for a diagonal, one of the two orthogonal neighbours it
        cuts past, (r + dr, c) or (r, c + dc), is free. Padding makes off-map cells walls."""
        R = params.view_radius
        row_here = params.wall_rows[level, pos[0] + R]
        row_next = params.wall_rows[level, pos[0] + delta[0] + R]
        col, col_next = pos[1] + R, pos[1] + delta[1] + R
        dest_ok = ~_bit(row_here, col) & ~_bit(row_next, col_next)
        corner_ok = ~_bit(row_next, col) | ~_bit(row_here, col_next)
        diagonal = (delta[0] != 0) & (delta[1] != 0)
        return dest_ok & (~diagonal | corner_ok)

    @staticmethod
    def _look(params: NavigationParams, level: jax.Array, seen: jax.Array, pos: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Or the cells visible from ``pos`` into the packed seen rows; also say if any is new.

        The window's rows are padded rows r .. r + 2R, its columns bits c .. c + 2R."""
        R = params.view_radius
        size = 2 * R + 1
        window_mask = jnp.uint32((1 << size) - 1)
        col = pos[1].astype(jnp.uint32)
        walls = jnp.stack([(params.wall_rows[level, pos[0] + i] >> col) & window_mask for i in range(size)])
        # the rule is checked where it is used: ``replace(visibility=...)`` skips make_params
        visible = window_visibility_rows(walls, R, checked_rule(params.visibility)) << col  # (S,), padded columns
        # Scatter the S visible rows into the (H + 2R) seen rows elementwise (no scatter op).
        offset = jnp.arange(seen.shape[0]) - pos[0]
        add = jnp.zeros_like(seen)
        for i in range(size):
            add = add | jnp.where(offset == i, visible[i], jnp.uint32(0))
        grew = jnp.any((add & ~seen) != 0)
        # Pick the new rows with a gather: it materialises them once, where a select would let
        # XLA recompute the visibility inside every consumer (each observation cell).
        return jnp.stack([seen, seen | add])[grew.astype(jnp.int32)], grew

    @staticmethod
    def _unpack(rows: jax.Array, R: int, H: int, W: int) -> jax.Array:
        """(H, W) bool map of padded packed rows (the inverse of ``pack_rows``, cropped)."""
        return _bit(rows[R : R + H, None], jnp.arange(R, R + W, dtype=jnp.uint32)[None, :])

    def get_obs(self, state: NavigationState, params: NavigationParams) -> dict[str, jax.Array]:
        """The observation of ``state`` (module docstring): what ``reset`` and ``step`` return.

        Fully observable: the level's row of ``params.maps``, gathered as one flat row of
        H*W*2 floats. XLA:CPU copies a whole-row gather as a block, where a gather of an
        (H, W, C) slice, or a map built elementwise from the level's walls, runs a scalar
        index computation per cell: at batch 4096 the row copy was 6-9 times faster."""
        N, H, W = params.walls.shape
        if not self.partial:
            if params.maps is None:
                raise ValueError("fully observable params need maps: build them with this env's make_params")
            return {"map": params.maps.reshape(N, -1)[state.level].reshape(H, W, -1), "pose": state.pose}
        walls = params.walls[state.level]
        target = params.target[state.level]
        is_target = (jnp.arange(H)[:, None] == target[0]) & (jnp.arange(W)[None, :] == target[1])
        seen = self._unpack(state.seen, params.view_radius, H, W)
        channels = (seen & walls, seen & ~walls, seen & is_target)
        return {"map": jnp.stack(channels, axis=-1).astype(jnp.float32), "pose": state.pose}

    def reset(self, key: jax.Array, params: NavigationParams) -> tuple[dict[str, jax.Array], NavigationState]:
        """Draw a level uniformly from the bank (``draw_index``); the agent at its start pose."""
        _, H, W = params.walls.shape
        level = draw_index(key, params.walls.shape[0])
        pose = params.start[level].astype(jnp.int32)
        seen = None
        if self.partial:
            empty = jnp.zeros((H + 2 * params.view_radius,), jnp.uint32)
            seen, _ = self._look(params, level, empty, pose[-2:])
        visited = repeat = None
        if self._checked_loop_rule(params.loop_rule) == "revisit":
            visited = self._pose_bits(pose, H, W)
        else:
            repeat = repeat_start(self._pose_index(pose, H, W), params.max_steps, self._num_poses(H, W))
        state = NavigationState(level=level, pose=pose, time=jnp.zeros((), jnp.int32), visited=visited, repeat=repeat,
                                seen=seen)
        return self.get_obs(state, params), state

    def reset_reusing(
        self, key: jax.Array, state: NavigationState, params: NavigationParams
    ) -> tuple[dict[str, jax.Array], NavigationState]:
        """``reset(key, params)``, but the "repeat" rule's buffers are ``state``'s
        (``repeat_restart``): what they hold cannot change the new episode's flags
        (``RepeatState``), so the episode is the same, and ``envs.wrappers.AutoReset`` need
        not select (rewrite) them each step."""
        obs, fresh = self.reset(key, params)
        if fresh.repeat is None:
            return obs, fresh
        return obs, fresh.replace(repeat=repeat_restart(state.repeat, fresh.repeat.head))

    def step(
        self, key: jax.Array, state: NavigationState, action: jax.Array, params: NavigationParams
    ) -> tuple[dict[str, jax.Array], NavigationState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One transition (module docstring for the rules). ``key`` is unused (deterministic)."""
        del key
        action = jnp.asarray(action, jnp.int32)
        _, H, W = params.walls.shape
        pos = state.pose[-2:]
        in_range = (action >= 0) & (action < self.num_actions)

        if self.embodied:
            orientation = state.pose[0]
            is_done = action == grid.EMBODIED_DONE
            backward = action == grid.EMBODIED_BACKWARD
            translating = (action == grid.EMBODIED_FORWARD) | backward
            disabled = jnp.zeros((), bool) if params.backward_enabled else backward
            delta = grid.embodied_translation(orientation, action)
            illegal = ~disabled & ((translating & ~self._is_legal(params, state.level, pos, delta)) | ~in_range)
        else:
            is_done = action == grid.DONE
            disabled = jnp.zeros((), bool)
            delta = jnp.asarray(grid.MOVES)[jnp.clip(action, 0, grid.NUM_ACTIONS - 1)]
            illegal = (~is_done & ~self._is_legal(params, state.level, pos, delta)) | ~in_range

        acts = ~is_done & ~illegal & ~disabled  # the pose changes (a move or a turn)
        new_pos = jnp.where(acts, pos + delta, pos)
        if self.embodied:
            new_orientation = jnp.where(acts, grid.embodied_rotation(orientation, action), orientation)
            new_pose = jnp.concatenate([new_orientation[None], new_pos])
        else:
            new_pose = new_pos

        # Materialise the new pose (a gather is a fusion root): otherwise XLA re-derives the
        # whole transition in every fusion over the visited words (once per word).
        new_pose = jnp.stack([state.pose, new_pose])[acts.astype(jnp.int32)]
        seen, visited, repeat = state.seen, state.visited, state.repeat
        grew = None
        if self.partial:
            seen, grew = self._look(params, state.level, seen, new_pos)
        index = self._pose_index(new_pose, H, W)
        if self._checked_loop_rule(params.loop_rule) == "revisit":
            revisit = _bit(visited[index // ROW_BITS], index % ROW_BITS)
            if grew is not None:
                revisit = revisit & ~grew
                visited = jnp.where(grew, jnp.zeros_like(visited), visited)
            visited = visited | self._pose_bits(new_pose, H, W)
        else:
            repeat, revisit = repeat_step(repeat, index, jnp.minimum(state.time + 1, params.max_steps))
        loop = (acts & revisit) if params.loop_detection else jnp.zeros((), bool)

        success = is_done & jnp.all(pos == params.target[state.level])
        terminated = is_done | illegal | disabled | loop
        time = state.time + 1
        truncated = (time >= params.max_steps) & ~terminated
        failure = jnp.select(
            [success, is_done, disabled, illegal, loop, truncated],
            [FAILURE_NONE, FAILURE_FALSE_DONE, FAILURE_DISABLED_ACTION, FAILURE_ILLEGAL_MOVE, FAILURE_LOOP, FAILURE_TIME_LIMIT],
            FAILURE_NONE,
        ).astype(jnp.int32)

        new_state = NavigationState(level=state.level, pose=new_pose, time=time, visited=visited, repeat=repeat, seen=seen)
        info = {"success": success, "failure": failure}
        return self.get_obs(new_state, params), new_state, success.astype(jnp.float32), terminated, truncated, info

    # ----------------------------------------------------------------- rendering
    def seen_map(self, state: NavigationState, params: NavigationParams) -> np.ndarray:
        """(H, W) bool seen cells of one unbatched state (all True when fully observable)."""
        _, H, W = params.walls.shape
        if not self.partial:
            return np.ones((H, W), bool)
        rows = np.asarray(state.seen, np.uint64)[params.view_radius : params.view_radius + H]
        cols = np.arange(params.view_radius, params.view_radius + W, dtype=np.uint64)
        return ((rows[:, None] >> cols[None, :]) & np.uint64(1)).astype(bool)

    def render(self, state: NavigationState, params: NavigationParams) -> np.ndarray:
        """RGB uint8 (H*s, W*s, 3), s = ``render_scale``, of one unbatched state (NumPy):
        walls, free cells, unseen cells shaded (partial modes), target, agent (embodied: an
        arrow along its orientation)."""
        level = int(np.asarray(state.level))
        walls = np.asarray(params.walls[level], bool)
        target = tuple(int(v) for v in np.asarray(params.target[level]))
        pose = np.asarray(state.pose)
        seen = self.seen_map(state, params) if self.partial else None
        direction = tuple(int(v) for v in grid.MOVES[int(pose[0]) % grid.NUM_ORIENTATIONS]) if self.embodied else None
        return render_lib.render_grid(walls, target, (int(pose[-2]), int(pose[-1])), self.render_scale, seen=seen, direction=direction)


def level_maps(walls: jax.Array, target: jax.Array) -> jax.Array:
    """(N, H, W, 2) float32 fully observable maps [wall, target one-hot] of levels with
    walls (N, H, W) and targets (N, 2) = (r, c)."""
    _, H, W = walls.shape
    rows = jnp.arange(H)[None, :, None] == target[:, 0, None, None]
    cols = jnp.arange(W)[None, None, :] == target[:, 1, None, None]
    return jnp.stack([walls, rows & cols], axis=-1).astype(jnp.float32)


@functools.lru_cache(maxsize=8)
def _default_params(mode: str, num_levels: int, visibility: str = DEFAULT_RULE) -> NavigationParams:
    from envs import datasets  # written separately; imported lazily so this module stands alone

    tasks = datasets.sample_tasks(
        jax.random.key(0), num_levels, height_cells=7, width_cells=7, min_moves=15, embodied=(mode == EMBODIED)
    )
    return NavigationEnv(mode, visibility=visibility).make_params(tasks)
