"""CartPole-v1 in pure JAX, step for step the Gymnasium 1.4 original.

Mirrors ``gymnasium.envs.classic_control.cartpole.CartPoleEnv`` wrapped in
``TimeLimit(max_episode_steps=500)``: the same constants, the same explicit Euler update
(``kinematics_integrator = "euler"``), the same termination thresholds (|x| > 2.4,
|theta| > 12 degrees), the same reset distribution (every state variable uniform in
[-0.05, 0.05]), reward 1 on every step including the terminating one, and truncation
after 500 steps (``truncated`` is set on step 500 whether or not the step also
terminated, as ``TimeLimit`` does). Gymnasium integrates in float64 and returns float32
observations; here the state is float32, so long trajectories drift apart by rounding
(tests/test_cartpole.py compares one step from the same state and short episodes).

Dynamics (Barto, Sutton and Anderson 1983; Florian 2007 correction), with force
F = +-10 N, total mass m = m_c + m_p and pole half length l::

    temp      = (F + m_p l thetadot^2 sin theta) / m
    thetaacc  = (g sin theta - cos theta temp) / (l (4/3 - m_p cos^2 theta / m))
    xacc      = temp - m_p l thetaacc cos theta / m
    x' = x + tau xdot;  xdot' = xdot + tau xacc;  theta' = theta + tau thetadot;
    thetadot' = thetadot + tau thetaacc
"""

from __future__ import annotations

import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import EnvParams, Environment
from envs.spaces import Box, Discrete


@struct.dataclass
class CartPoleParams(EnvParams):
    """Physics constants (pytree leaves, so a sweep can vmap over them) and the limit.

    The defaults are Gymnasium's; ``max_steps`` (static) is CartPole-v1's 500-step limit.
    """

    gravity: float = 9.8
    masscart: float = 1.0
    masspole: float = 0.1
    length: float = 0.5  # half the pole's length
    force_mag: float = 10.0
    tau: float = 0.02  # seconds between state updates
    theta_threshold_radians: float = 12 * 2 * math.pi / 360
    x_threshold: float = 2.4
    reset_bound: float = 0.05  # reset draws each state variable from U(-bound, bound)
    max_steps: int = struct.field(pytree_node=False, default=500)


@struct.dataclass
class CartPoleState:
    x: jax.Array
    x_dot: jax.Array
    theta: jax.Array
    theta_dot: jax.Array
    time: jax.Array  # int32: steps taken in this episode


class CartPole(Environment[CartPoleState, CartPoleParams]):
    """CartPole-v1 (Gymnasium 1.4): push the cart left (0) or right (1) to keep the pole up."""

    name = "CartPole-v1"
    observation_from_state = True

    def __init__(self, max_steps: int = 500) -> None:
        self.max_steps = int(max_steps)

    @property
    def default_params(self) -> CartPoleParams:
        return CartPoleParams(max_steps=self.max_steps)

    def reset(self, key: jax.Array, params: CartPoleParams) -> tuple[jax.Array, CartPoleState]:
        bound = params.reset_bound
        x, x_dot, theta, theta_dot = jax.random.uniform(
            key, (4,), jnp.float32, minval=-bound, maxval=bound
        )
        state = CartPoleState(x, x_dot, theta, theta_dot, jnp.zeros((), jnp.int32))
        return self.get_obs(state), state

    def step(
        self, key: jax.Array, state: CartPoleState, action: jax.Array, params: CartPoleParams
    ) -> tuple[jax.Array, CartPoleState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        del key  # deterministic dynamics
        next_state = dynamics(state, action, params)
        terminated = is_terminal(next_state, params)
        truncated = next_state.time >= params.max_steps
        reward = jnp.ones((), jnp.float32)
        return self.get_obs(next_state), next_state, reward, terminated, truncated, {}

    @staticmethod
    def get_obs(state: CartPoleState, params: Optional[CartPoleParams] = None) -> jax.Array:
        """(x, x_dot, theta, theta_dot), float32 (``params`` unused)."""
        return jnp.stack([state.x, state.x_dot, state.theta, state.theta_dot]).astype(jnp.float32)

    def observation_space(self, params: CartPoleParams) -> Box:
        high = np.array(
            [params.x_threshold * 2, np.inf, params.theta_threshold_radians * 2, np.inf],
            dtype=np.float32,
        )
        return Box(low=-high, high=high, shape=(4,), dtype=jnp.float32)

    def action_space(self, params: CartPoleParams) -> Discrete:
        return Discrete(2)

    def render(self, state: CartPoleState, params: CartPoleParams) -> np.ndarray:
        """A 400 x 600 RGB picture in Gymnasium's layout (cart, pole, axle, track)."""
        import cv2

        width, height = 600, 400
        world_width = params.x_threshold * 2
        scale = width / world_width
        pole_len = scale * (2 * params.length)
        cart_w, cart_h = 50.0, 30.0
        x, theta = float(np.asarray(state.x)), float(np.asarray(state.theta))
        image = np.full((height, width, 3), 255, np.uint8)
        cart_x = x * scale + width / 2.0
        cart_y = 100.0  # from the bottom, as Gymnasium draws before flipping
        flip = lambda y: int(round(height - y))  # noqa: E731
        track_y = flip(cart_y)
        cv2.line(image, (0, track_y), (width, track_y), (0, 0, 0), 1)
        cv2.rectangle(
            image,
            (int(round(cart_x - cart_w / 2)), flip(cart_y + cart_h / 2)),
            (int(round(cart_x + cart_w / 2)), flip(cart_y - cart_h / 2)),
            (0, 0, 0),
            -1,
        )
        axle = np.array([cart_x, cart_y + cart_h / 4])
        tip = axle + pole_len * np.array([math.sin(theta), math.cos(theta)])
        cv2.line(image, (int(axle[0]), flip(axle[1])), (int(tip[0]), flip(tip[1])), (202, 152, 101), 10)
        cv2.circle(image, (int(axle[0]), flip(axle[1])), 5, (129, 132, 203), -1)
        return image

    def __repr__(self) -> str:
        return f"CartPole(max_steps={self.max_steps})"


def dynamics(state: CartPoleState, action: jax.Array, params: CartPoleParams) -> CartPoleState:
    """One explicit Euler step of the cart-pole equations (module docstring)."""
    force = jnp.where(jnp.asarray(action) == 1, params.force_mag, -params.force_mag)
    total_mass = params.masspole + params.masscart
    polemass_length = params.masspole * params.length
    costheta, sintheta = jnp.cos(state.theta), jnp.sin(state.theta)
    temp = (force + polemass_length * state.theta_dot**2 * sintheta) / total_mass
    thetaacc = (params.gravity * sintheta - costheta * temp) / (
        params.length * (4.0 / 3.0 - params.masspole * costheta**2 / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    return CartPoleState(
        x=(state.x + params.tau * state.x_dot).astype(jnp.float32),
        x_dot=(state.x_dot + params.tau * xacc).astype(jnp.float32),
        theta=(state.theta + params.tau * state.theta_dot).astype(jnp.float32),
        theta_dot=(state.theta_dot + params.tau * thetaacc).astype(jnp.float32),
        time=state.time + 1,
    )


def is_terminal(state: CartPoleState, params: CartPoleParams) -> jax.Array:
    """The pole fell past 12 degrees or the cart left the track (|x| > 2.4)."""
    return (
        (state.x < -params.x_threshold)
        | (state.x > params.x_threshold)
        | (state.theta < -params.theta_threshold_radians)
        | (state.theta > params.theta_threshold_radians)
    )
