"""First-person 3D mazes (the thesis' MiniWorld setting, sec:calvin/benchmark/miniworld and
sec:calvin/experiments/miniworld), in pure JAX: ``Maze3D-v0``.

Layout: a perfect maze of R x R rooms (R = ``size``, 3 or 8 in the thesis) from
``envs.maze.wilson_maze`` on MiniWorld's Maze floor plan (rooms of side ``room_size``,
walls of thickness ``gap_size`` between them, open passages the full room width;
``envs.maze3d_geometry``). The target is a red box (side ``box_size``) in one room, the
agent a disc of radius ``agent_radius`` in another; both are placed uniformly inside their
rooms, away from the room's walls, and the heading is uniform.

Pose and actions. The pose is continuous, (x, y, theta) with theta the heading from the +x
axis towards +y (the top-down frame is drawn like an image, y downwards, so a left turn
decreases theta). Actions are the embodied grid's (``envs.grid.EMBODIED_*``, the thesis'
embodied setting): 0 forward, 1 backward, 2 turn right, 3 turn left, 4 done. A turn adds
+-(turn_step + turn_noise * e), e ~ N(0, 1); a move displaces the agent by
+-forward_step F + forward_noise (e1, e2), F = (cos theta, sin theta), e1, e2 ~ N(0, 1)
(Gaussian noise on translation and rotation, as the thesis). Defaults: MiniWorld's
``MazeS3Fast`` steps (0.7, 45 degrees) with 10% noise. Collisions: the move is tried at
``collision_substeps`` evenly spaced points along it and stops at the last point before the
first one where the disc would overlap a wall or the box, so the agent never ends a step
inside a wall and cannot tunnel through one (the spacing is below the wall thickness plus
the disc's diameter).

Episode: done ends it, with success (reward 1) iff the agent's centre is within
``success_radius`` of the box centre; with ``success_on_near`` (the thesis' relaxation for
the RL baselines) it also ends with success as soon as the agent is that near. Truncation
after ``max_steps`` steps (300 for 3 x 3, 1000 for 8 x 8, as the thesis).
``info["success"]``.

Observation: ``{"rgb": uint8 (H, W, 3), "depth": float32 (H, W), "pose": float32 (3,)}``
rendered by ``envs.maze3d_render`` (exact ray casting; depth along the optical axis), default
80 x 60 (MiniWorld's size); the pose is given, as the thesis assumes a known camera pose.
``get_obs(state, params)`` is the observation (``observation_from_state``).

Levels: ``params.walls`` is a bank of layouts (reset draws one uniformly, a gather), or
None for a fresh Wilson maze at every reset. The layout and the target are kept in the
state, so rendering reads only the state. The planning lattice (30 x 30 / 80 x 80, 8
orientations) is ``envs.maze3d_lattice.planning_grid(params)``.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import grid
from envs import maze as maze_lib
from envs.core import EnvParams, Environment
from envs.hashing import draw_index
from envs.maze3d_geometry import disc_collides, extent, room_centre
from envs.maze3d_render import render_rgbd
from envs.spaces import Box, Dict, Discrete
from jaxplan.errors import ConfigError

FORWARD = grid.EMBODIED_FORWARD
BACKWARD = grid.EMBODIED_BACKWARD
TURN_RIGHT = grid.EMBODIED_TURN_RIGHT
TURN_LEFT = grid.EMBODIED_TURN_LEFT
DONE = grid.EMBODIED_DONE
NUM_ACTIONS = grid.NUM_EMBODIED_ACTIONS
ACTION_NAMES = ("forward", "backward", "turn_right", "turn_left", "done")

MAX_STEPS = {3: 300, 8: 1000}  # thesis, sec:calvin (inference-time rollouts)
LATTICE_SIZE = {3: 30, 8: 80}  # thesis, sec:calvin/experiments/miniworld
DEFAULT_NUM_LEVELS = 1024


@struct.dataclass(kw_only=True)
class Maze3DParams(EnvParams):
    """Geometry, motion, camera and episode rules (world units: MiniWorld's metres).

    walls: (L, 2R+1, 2R+1) bool level bank, or None (a fresh maze per reset). Static:
    ``rooms`` R, ``width`` / ``height`` of the image, ``success_on_near``,
    ``collision_substeps``, ``lattice_size`` (the planning lattice's side), ``max_steps``.
    """

    walls: Optional[jax.Array] = None
    room_size: float = 3.0
    gap_size: float = 0.25
    wall_height: float = 2.74
    forward_step: float = 0.7
    turn_step: float = math.pi / 4
    forward_noise: float = 0.07
    turn_noise: float = math.radians(4.5)
    agent_radius: float = 0.4
    cam_height: float = 1.5
    fov_y: float = math.radians(60.0)
    box_size: float = 0.8
    success_radius: float = 1.5
    rooms: int = struct.field(pytree_node=False, default=3)
    width: int = struct.field(pytree_node=False, default=80)
    height: int = struct.field(pytree_node=False, default=60)
    success_on_near: bool = struct.field(pytree_node=False, default=False)
    collision_substeps: int = struct.field(pytree_node=False, default=4)
    lattice_size: int = struct.field(pytree_node=False, default=30)

    @property
    def extent(self) -> float:
        return extent(self.rooms, self.room_size, self.gap_size)


@struct.dataclass
class Maze3DState:
    """pose (3,) float32 (x, y, theta); time int32 steps taken; walls (2R+1, 2R+1) bool the
    episode's layout; target (2,) float32 box centre; level int32 bank index (-1 if fresh)."""

    pose: jax.Array
    time: jax.Array
    walls: jax.Array
    target: jax.Array
    level: jax.Array


def wrap_angle(theta: jax.Array) -> jax.Array:
    """theta in [-pi, pi)."""
    return (theta + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _place_in_room(key: jax.Array, room: jax.Array, margin, params: Maze3DParams) -> jax.Array:
    """A uniform point of room ``room`` at least ``margin`` from its walls."""
    centre = room_centre(room, params.rooms, params.room_size, params.gap_size)
    half = params.room_size / 2.0 - margin
    return centre + jax.random.uniform(key, (2,), minval=-half, maxval=half)


def collides(walls: jax.Array, xy: jax.Array, target: jax.Array, params: Maze3DParams) -> jax.Array:
    """The agent's disc at ``xy`` overlaps a wall or the target box."""
    return disc_collides(
        walls, xy[0], xy[1], params.agent_radius, params.room_size, params.gap_size,
        target, params.box_size / 2.0,
    )


def move(walls: jax.Array, pose: jax.Array, target: jax.Array, action: jax.Array,
         noise: jax.Array, params: Maze3DParams) -> jax.Array:
    """The pose after ``action`` with standard normal ``noise`` (3,) = (e1, e2, e_turn)
    (module docstring; zeros give the noise-free motion). Pure function of its inputs."""
    action = jnp.asarray(action, jnp.int32)
    theta = pose[2]
    turn = jnp.where(action == TURN_RIGHT, 1.0, jnp.where(action == TURN_LEFT, -1.0, 0.0))
    new_theta = wrap_angle(theta + turn * (params.turn_step + params.turn_noise * noise[2]))
    sign = jnp.where(action == FORWARD, 1.0, jnp.where(action == BACKWARD, -1.0, 0.0))
    moving = sign != 0
    heading = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    delta = sign * params.forward_step * heading + jnp.where(moving, params.forward_noise, 0.0) * noise[:2]
    n = params.collision_substeps
    fractions = jnp.arange(1, n + 1, dtype=jnp.float32) / n
    points = pose[None, :2] + fractions[:, None] * delta[None, :]  # (n, 2)
    blocked = jax.vmap(lambda p: collides(walls, p, target, params))(points)
    first_blocked = jnp.argmax(jnp.concatenate([blocked, jnp.ones((1,), bool)]))  # n if none
    reached = jnp.concatenate([pose[None, :2], points])[first_blocked]  # the last free point
    xy = jnp.where(moving, reached, pose[:2])
    return jnp.concatenate([xy, new_theta[None]]).astype(jnp.float32)


class Maze3D(Environment[Maze3DState, Maze3DParams]):
    """First-person 3D maze of ``size`` x ``size`` rooms (module docstring).

    ``Maze3D(size, num_levels)`` fixes ``default_params``: a bank of ``num_levels`` Wilson
    mazes (key 0; 0 means a fresh maze at every reset), the thesis' step limit and lattice.
    """

    observation_from_state = True

    def __init__(self, size: int = 3, num_levels: int = DEFAULT_NUM_LEVELS, render_scale: int = 24) -> None:
        if int(size) < 2:
            raise ConfigError(f"Maze3D size must be >= 2 rooms, got {size}")
        if int(num_levels) < 0:
            raise ConfigError(f"num_levels must be >= 0, got {num_levels}")
        self.size = int(size)
        self.num_levels = int(num_levels)
        self.render_scale = int(render_scale)
        self.name = f"Maze3D-{self.size}x{self.size}"

    def __repr__(self) -> str:
        return f"Maze3D(size={self.size})"

    @property
    def default_params(self) -> Maze3DParams:
        return _default_params(self.size, self.num_levels)

    # ----------------------------------------------------------------- spaces
    def observation_space(self, params: Maze3DParams) -> Dict:
        H, W = params.height, params.width
        e, g = float(params.extent), float(params.gap_size)
        max_depth = float(np.float32(math.hypot(e + 2 * g, e + 2 * g) + max(float(params.wall_height), 1.0)))
        pose_low = np.array([0.0, 0.0, -math.pi], np.float32)
        pose_high = np.array([e, e, math.pi], np.float32)
        return Dict({
            "rgb": Box(low=0, high=255, shape=(H, W, 3), dtype=jnp.uint8),
            "depth": Box(low=0.0, high=max_depth, shape=(H, W), dtype=jnp.float32),
            "pose": Box(low=pose_low, high=pose_high, shape=(3,), dtype=jnp.float32),
        })

    def action_space(self, params: Maze3DParams) -> Discrete:
        return Discrete(NUM_ACTIONS)

    # ----------------------------------------------------------------- dynamics
    def get_obs(self, state: Maze3DState, params: Maze3DParams) -> dict[str, jax.Array]:
        rgb, depth = render_rgbd(state.walls, state.pose, state.target, params)
        return {"rgb": rgb, "depth": depth, "pose": state.pose}

    def reset(self, key: jax.Array, params: Maze3DParams) -> tuple[dict[str, jax.Array], Maze3DState]:
        state = self.initial_state(key, params)
        return self.get_obs(state, params), state

    def initial_state(self, key: jax.Array, params: Maze3DParams) -> Maze3DState:
        """``reset`` without the observation: a layout (bank draw or fresh maze), a task
        (``sample_task``) and a uniform heading."""
        k_level, k_rooms, k_target, k_start, k_theta = jax.random.split(key, 5)
        R = params.rooms
        if params.walls is None:
            walls = maze_lib.wilson_maze(k_level, R, R)
            level = jnp.asarray(-1, jnp.int32)
        else:
            level = draw_index(k_level, params.walls.shape[0])
            walls = params.walls[level]
        target, start = sample_task(k_rooms, k_target, k_start, params)
        theta = jax.random.uniform(k_theta, (), minval=-jnp.pi, maxval=jnp.pi)
        return Maze3DState(
            pose=jnp.concatenate([start, theta[None]]).astype(jnp.float32),
            time=jnp.zeros((), jnp.int32),
            walls=jnp.asarray(walls, bool),
            target=target.astype(jnp.float32),
            level=level,
        )

    def transition(self, key: jax.Array, state: Maze3DState, action: jax.Array, params: Maze3DParams):
        """``step`` without the observation: (state, reward, terminated, truncated, info)."""
        action = jnp.asarray(action, jnp.int32)
        noise = jax.random.normal(key, (3,))
        pose = move(state.walls, state.pose, state.target, action, noise, params)
        near = jnp.linalg.norm(pose[:2] - state.target) <= params.success_radius
        is_done = action == DONE
        success = is_done & near  # done does not move the agent
        terminated = is_done
        if params.success_on_near:
            success = success | near
            terminated = terminated | near
        time = state.time + 1
        truncated = (time >= params.max_steps) & ~terminated
        new_state = state.replace(pose=pose, time=time)
        return new_state, success.astype(jnp.float32), terminated, truncated, {"success": success}

    def step(self, key: jax.Array, state: Maze3DState, action: jax.Array, params: Maze3DParams):
        new_state, reward, terminated, truncated, info = self.transition(key, state, action, params)
        return self.get_obs(new_state, params), new_state, reward, terminated, truncated, info

    # ----------------------------------------------------------------- rendering
    def render(self, state: Maze3DState, params: Maze3DParams) -> np.ndarray:
        """Top-down map (walls, target box, agent, view cone) beside the first-person frame."""
        from envs.maze3d_draw import render_side_by_side  # OpenCV drawing, outside jit

        return render_side_by_side(state, params, self.render_scale)


def sample_task(k_rooms: jax.Array, k_target: jax.Array, k_start: jax.Array, params: Maze3DParams):
    """(target (2,), start (2,)): the box uniformly in a uniform room, the agent uniformly in
    another room, each away from its room's walls by its radius (plus a small margin)."""
    num_rooms = params.rooms * params.rooms
    k1, k2 = jax.random.split(k_rooms)
    target_room = jax.random.randint(k1, (), 0, num_rooms)
    start_room = (target_room + 1 + jax.random.randint(k2, (), 0, num_rooms - 1)) % num_rooms
    margin = 0.05
    target = _place_in_room(k_target, target_room, params.box_size / 2.0 + margin, params)
    start = _place_in_room(k_start, start_room, params.agent_radius + margin, params)
    return target, start


def make_levels(key: jax.Array, num_levels: int, rooms: int) -> jax.Array:
    """(num_levels, 2R+1, 2R+1) Wilson mazes, level n from ``fold_in(key, n)``."""
    keys = jax.vmap(lambda n: jax.random.fold_in(key, n))(jnp.arange(num_levels))
    return jax.jit(jax.vmap(lambda k: maze_lib.wilson_maze(k, rooms, rooms)))(keys)


def params_for_size(size: int, walls: Optional[jax.Array] = None, **overrides: Any) -> Maze3DParams:
    """The thesis' settings for ``size`` x ``size`` rooms (step limit, lattice), with ``walls``."""
    max_steps = MAX_STEPS.get(size, 16 * size * size)
    lattice = LATTICE_SIZE.get(size, 10 * size)
    fields = dict(walls=walls, rooms=size, max_steps=max_steps, lattice_size=lattice)
    fields.update(overrides)
    return Maze3DParams(**fields)


@functools.lru_cache(maxsize=8)
def _default_params(size: int, num_levels: int) -> Maze3DParams:
    # Computed eagerly even when first asked for inside a trace: the cache outlives the
    # trace, and a cached tracer would leak into the next program that reads it.
    with jax.ensure_compile_time_eval():
        walls = make_levels(jax.random.key(0), num_levels, size) if num_levels > 0 else None
        return params_for_size(size, walls)


__all__ = [
    "ACTION_NAMES", "BACKWARD", "DONE", "FORWARD", "LATTICE_SIZE", "MAX_STEPS", "Maze3D",
    "Maze3DParams", "Maze3DState", "NUM_ACTIONS", "TURN_LEFT", "TURN_RIGHT", "collides",
    "make_levels", "move", "params_for_size", "sample_task", "wrap_angle",
]
