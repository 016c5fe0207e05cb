"""Grid navigation (the thesis' 2D maze task, docs/reference.md#planners), three modes.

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

Episode end (docs/reference.md#planners): ``terminated`` on done (success, reward +1, iff
the agent's cell is the target; orientation is ignored), on an illegal move (into a wall,
off the map, across a blocked corner; the agent does not move), on a disabled action
(backward while ``backward_enabled`` is False, as in the reference; the agent does not
move), and on a loop; ``truncated`` when ``max_steps`` steps have been taken without termination. Reward 0
otherwise. Out-of-range action indices count as illegal moves.

Loop rules (``loop_rule``: "repeat", the default, or "revisit"): ``envs.loop_rule``.

``info["failure"]`` codes (``FAILURE_*``): 0 none (running or success), 1 done away from
the target, 2 illegal move, 3 disabled action, 4 loop, 5 time limit (truncated).

Levels come from a bank in the params (walls, start, target per level); reset draws one
uniformly with its key (``envs.hashing.draw_index``): a gather, no maze generation inside
reset or step.

Speed: the wall map is also kept bit-packed (one uint32 per padded row, so W + 2R <= 32,
``envs.bits``), and so is the seen map in the state; a move reads two row words, the view five, and everything else is elementwise on a few words per env. The fully
observable map of each level is built once in the params (``maps``), so an observation is
one row copy, and the step declares that it ignores its key (``step_uses_key = False``), so
auto-reset skips a key split per env and step. An auto-reset keeps the "repeat" rule's
buffers (``reset_reusing``, ``repeat_restart``) instead of selecting fresh ones, which
would rewrite them per env and step.
"""

from __future__ import annotations

import functools
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import grid, render as render_lib
from envs.bits import ROW_BITS, pack_rows, unpack_rows, word_bit
from envs.core import EnvParams, Environment
from envs.hashing import draw_index
from envs.loop_rule import (  # LOOP_RULES, REPEAT_OFFSET, repeat_*: importable from here too
    LOOP_RULES,
    REPEAT_OFFSET,
    RepeatState,
    checked_loop_rule,
    pose_bit_set,
    repeat_restart,
    repeat_sizes,
    repeat_start,
    repeat_step,
    revisit_step,
)
from envs.spaces import Box, Dict, Discrete
from envs.visibility import DEFAULT_RADIUS, DEFAULT_RULE, checked_rule, window_visibility_rows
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

DEFAULT_MAX_STEPS = {FULLY_OBSERVABLE: 200, PARTIALLY_OBSERVABLE: 500, EMBODIED: 500}


@struct.dataclass(kw_only=True)
class NavigationParams(EnvParams):
    """A level bank and the episode rules (build it with ``NavigationEnv.make_params``).

    walls (N, H, W) bool (True = wall); start (N, 2) = (r, c), or (N, 3) = (o, r, c) in
    embodied mode; target (N, 2); wall_rows (N, H + 2R) uint32, the same walls padded by R
    wall cells and bit-packed (``envs.bits.pack_rows``; moves and views read these);
    maps (N, H, W, 2) float32, fully observable mode only, each level's observation map
    [wall, target one-hot], built once so that an observation is one row copy
    (``NavigationEnv.get_obs``). Change levels through ``make_params``, not
    ``replace(walls=...)``. Static: ``max_steps``
    (from EnvParams), ``view_radius`` R, ``backward_enabled`` (embodied), ``loop_detection``,
    ``loop_rule`` (``LOOP_RULES``, ``envs.loop_rule``), ``visibility`` (``envs.visibility``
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
        checked_loop_rule(loop_rule)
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

    def _pose_index(self, pose: jax.Array, H: int, W: int) -> jax.Array:
        """Bit index o*H*W + r*W + c of a pose in the visited set (o = 0 in the 2D modes)."""
        index = pose[-2] * W + pose[-1]
        return index + pose[0] * (H * W) if self.embodied else index

    def _pose_bits(self, pose: jax.Array, H: int, W: int) -> jax.Array:
        """The visited bit set {pose} (``envs.loop_rule.pose_bit_set``)."""
        return pose_bit_set(self._pose_index(pose, H, W), self._num_words(H, W))

    @staticmethod
    def _is_legal(params: NavigationParams, level: jax.Array, pos: jax.Array, delta: jax.Array) -> jax.Array:
        """``envs.grid.legal_moves`` for the move ``delta`` from ``pos``, from two packed row words:
        the destination is free and, for a diagonal, one of the two orthogonal neighbours it
        cuts past, (r + dr, c) or (r, c + dc), is free. Padding makes off-map cells walls."""
        R = params.view_radius
        row_here = params.wall_rows[level, pos[0] + R]
        row_next = params.wall_rows[level, pos[0] + delta[0] + R]
        col, col_next = pos[1] + R, pos[1] + delta[1] + R
        dest_ok = ~word_bit(row_here, col) & ~word_bit(row_next, col_next)
        corner_ok = ~word_bit(row_next, col) | ~word_bit(row_here, col_next)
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

    def get_obs(self, state: NavigationState, params: NavigationParams) -> dict[str, jax.Array]:
        """The observation of ``state`` (module docstring): what ``reset`` and ``step`` return.

        Fully observable: the level's row of ``params.maps``, gathered as one flat row of
        H*W*2 floats. XLA:CPU copies a whole-row gather as a block, where a gather of an
        (H, W, C) slice, or a map built elementwise from the level's walls, runs a scalar
        index computation per cell, which costs more at large batches (see
        ``jaxplan bench env-speed``)."""
        N, H, W = params.walls.shape
        if not self.partial:
            if params.maps is None:
                raise ValueError("fully observable params need maps: build them with this env's make_params")
            return {"map": params.maps.reshape(N, -1)[state.level].reshape(H, W, -1), "pose": state.pose}
        walls = params.walls[state.level]
        target = params.target[state.level]
        is_target = (jnp.arange(H)[:, None] == target[0]) & (jnp.arange(W)[None, :] == target[1])
        seen = unpack_rows(state.seen, params.view_radius, H, W)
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
        if checked_loop_rule(params.loop_rule) == "revisit":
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
        if checked_loop_rule(params.loop_rule) == "revisit":
            visited, revisit = revisit_step(visited, index, grew)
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
        return np.asarray(unpack_rows(jnp.asarray(state.seen), params.view_radius, H, W))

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

    # Eager even inside a trace: the cache outlives it (a cached tracer would leak).
    with jax.ensure_compile_time_eval():
        tasks = datasets.sample_tasks(jax.random.key(0), num_levels, embodied=(mode == EMBODIED))
        return NavigationEnv(mode, visibility=visibility).make_params(tasks)
