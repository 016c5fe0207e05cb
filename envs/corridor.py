"""The corridor (T-maze) of the option-discovery chapter: a task that needs memory.

Cells ``0 .. L-1`` form a corridor; behind cell ``L-1`` lie an "up" end cell and a "down"
end cell, one of which is the goal (drawn with probability 1/2 at reset). Only cell 0
tells the agent where the goal is, so a policy must remember its first observation.

Observation: a one-hot vector over five colours (``COLOURS``):

* cell 0 shows blue if the goal is up, red if it is down;
* cells ``1 .. L-1`` show white;
* an end cell shows yellow if it is the goal, grey if it is the trap.

Actions ``{0: up, 1: down}``. Before cell ``L-1`` any action advances one cell; the
action taken at cell ``L-1`` picks the end cell; the step taken from an end cell gives
``+1`` (goal) or ``-1`` (trap) and terminates. Every episode is therefore exactly
``L + 1`` steps long and all other rewards are 0; the last step is terminal (no
bootstrap). Stepping on after termination keeps the agent in its end cell and repeats
the terminal reward (use ``envs.wrappers.AutoReset``).

Position encoding in the state: ``0 .. L-1`` corridor cells, ``L`` the up end cell,
``L + 1`` the down end cell.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import EnvParams, Environment
from envs.spaces import Box, Discrete
from jaxplan.errors import ConfigError

COLOURS: tuple[str, ...] = ("blue", "red", "white", "yellow", "grey")
BLUE, RED, WHITE, YELLOW, GREY = range(len(COLOURS))
UP, DOWN = 0, 1

# RGB of each colour in ``render`` (index = colour id).
COLOUR_RGB: np.ndarray = np.array(
    [[40, 80, 230], [220, 40, 40], [245, 245, 245], [250, 220, 30], [128, 128, 128]],
    dtype=np.uint8,
)
_BACKGROUND_RGB = (20, 20, 20)
_AGENT_RGB = (30, 170, 60)


@struct.dataclass
class CorridorParams(EnvParams):
    """``length`` L (static: it fixes the episode length L + 1) and ``max_steps``.

    ``max_steps`` (static) truncates an episode that reaches it before terminating; with
    ``max_steps >= L + 1`` (the default from ``Corridor.default_params``) it never does.
    """

    length: int = struct.field(pytree_node=False, default=10)


@struct.dataclass
class CorridorState:
    position: jax.Array  # int32: 0..L-1 corridor, L up end cell, L+1 down end cell
    goal_up: jax.Array  # bool: the goal is the up end cell
    time: jax.Array  # int32: steps taken in this episode


def colour_of(position: jax.Array, goal_up: jax.Array, length: int) -> jax.Array:
    """The colour id (index into ``COLOURS``) that ``position`` shows."""
    end_is_goal = jnp.where(position == length, goal_up, ~goal_up)
    return jnp.select(
        [position == 0, position < length],
        [jnp.where(goal_up, BLUE, RED), WHITE],
        jnp.where(end_is_goal, YELLOW, GREY),
    ).astype(jnp.int32)


def _colour_py(position: int, goal_up: bool, length: int) -> int:
    """``colour_of`` for Python scalars (used by ``render``, off the device)."""
    if position == 0:
        return BLUE if goal_up else RED
    if position < length:
        return WHITE
    return YELLOW if (position == length) == goal_up else GREY


class Corridor(Environment[CorridorState, CorridorParams]):
    """Corridor of length L (thesis, sec:ppoem/experiments/corridor;
    docs/reference.md#option-agents); see the module docstring.

    ``Corridor(length, max_steps)`` only fixes ``default_params``; reset and step read
    everything from ``params``.
    """

    name = "Corridor"
    observation_from_state = True

    def __init__(self, length: int = 10, max_steps: int | None = None) -> None:
        if int(length) < 1:
            raise ConfigError(f"corridor length must be >= 1, got {length}")
        if max_steps is not None and int(max_steps) < 1:
            raise ConfigError(f"corridor max_steps must be >= 1, got {max_steps}")
        self.length = int(length)
        self.max_steps = int(max_steps) if max_steps is not None else self.length + 1

    @property
    def default_params(self) -> CorridorParams:
        return CorridorParams(length=self.length, max_steps=self.max_steps)

    def reset(self, key: jax.Array, params: CorridorParams) -> tuple[jax.Array, CorridorState]:
        if params.length < 1:
            raise ConfigError(f"corridor length must be >= 1, got {params.length}")
        state = CorridorState(
            position=jnp.zeros((), jnp.int32),
            goal_up=jax.random.bernoulli(key, 0.5),
            time=jnp.zeros((), jnp.int32),
        )
        return self.get_obs(state, params), state

    def step(
        self, key: jax.Array, state: CorridorState, action: jax.Array, params: CorridorParams
    ) -> tuple[jax.Array, CorridorState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        del key  # deterministic transitions
        length = params.length
        at_end = state.position >= length
        end_cell = jnp.where(jnp.asarray(action) == UP, length, length + 1)
        position = jnp.where(
            at_end,
            state.position,
            jnp.where(state.position == length - 1, end_cell, state.position + 1),
        ).astype(jnp.int32)
        reached_goal = (state.position == length) == state.goal_up
        reward = jnp.where(at_end, jnp.where(reached_goal, 1.0, -1.0), 0.0).astype(jnp.float32)
        time = state.time + 1
        terminated = at_end
        truncated = (time >= params.max_steps) & ~terminated
        next_state = CorridorState(position=position, goal_up=state.goal_up, time=time)
        return self.get_obs(next_state, params), next_state, reward, terminated, truncated, {}

    def get_obs(self, state: CorridorState, params: CorridorParams) -> jax.Array:
        colour = colour_of(state.position, state.goal_up, params.length)
        return jax.nn.one_hot(colour, len(COLOURS), dtype=jnp.float32)

    def observation_space(self, params: CorridorParams) -> Box:
        return Box(low=0.0, high=1.0, shape=(len(COLOURS),), dtype=jnp.float32)

    def action_space(self, params: CorridorParams) -> Discrete:
        return Discrete(2)

    def render(self, state: CorridorState, params: CorridorParams, cell_px: int = 24) -> np.ndarray:
        """The T-maze as an RGB uint8 image of shape (3 cell_px, L cell_px, 3).

        The corridor is the middle row, the up/down end cells sit above/below cell L-1;
        every cell is painted with the colour it shows, the agent is a green disc.
        """
        import cv2

        length = params.length
        position = int(np.asarray(state.position))
        goal_up = bool(np.asarray(state.goal_up))
        image = np.empty((3 * cell_px, length * cell_px, 3), np.uint8)
        image[...] = _BACKGROUND_RGB
        cells = [(1, c, c) for c in range(length)]  # (row, column, position)
        cells += [(0, length - 1, length), (2, length - 1, length + 1)]
        margin = max(1, cell_px // 12)
        for row, column, cell_position in cells:
            colour = _colour_py(cell_position, goal_up, length)
            top_left = (column * cell_px + margin, row * cell_px + margin)
            bottom_right = ((column + 1) * cell_px - 1 - margin, (row + 1) * cell_px - 1 - margin)
            cv2.rectangle(image, top_left, bottom_right, tuple(int(v) for v in COLOUR_RGB[colour]), -1)
            if cell_position == position:
                centre = (column * cell_px + cell_px // 2, row * cell_px + cell_px // 2)
                cv2.circle(image, centre, max(2, cell_px // 4), _AGENT_RGB, -1)
        return image

    def __repr__(self) -> str:
        return f"Corridor(length={self.length}, max_steps={self.max_steps})"
