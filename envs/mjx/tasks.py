"""Gymnasium's v5 MuJoCo locomotion tasks, stepped with MJX (see envs/mjx/base.py).

Each class mirrors ``gymnasium.envs.mujoco.<task>_v5`` (Gymnasium 1.4.0) with its default
constructor keywords as params fields (pytree leaves unless they change the observation's
shape, which makes them static). Definitions, with ``dt = timestep * frame_skip`` and
``v_x`` the x-velocity of the named point over one step, ``(x_after - x_before) / dt``:

=============  ==========  =====================================================================
task           frame_skip  reward (reward_forward + reward_survive + reward_ctrl + reward_contact)
=============  ==========  =====================================================================
Ant            5           w_f v_x(torso xpos) + h healthy - w_c |a|^2
                           - w_k sum clip(cfrc_ext, range)^2
HalfCheetah    5           w_f v_x(qpos[0]) - w_c |a|^2
Hopper         4           w_f v_x(qpos[0]) + h healthy - w_c |a|^2
Humanoid       5           w_f v_x(mass centre of xipos) + h healthy - w_c |ctrl|^2
                           - clip(w_k sum cfrc_ext^2, range)
Reacher        2           -w_d |fingertip - target| - w_c |a|^2   (after the step, v5)
Swimmer        4           w_f v_x(qpos[0]) - w_c |a|^2
Walker2d       4           w_f v_x(qpos[0]) + h healthy - w_c |a|^2
=============  ==========  =====================================================================

``healthy`` is 0/1; ``terminated = (not healthy) and terminate_when_unhealthy``; the episode
is truncated after ``max_steps`` (1000; Reacher 50) steps, as ``TimeLimit`` does. Reset noise:
qpos uniform in ``+-reset_noise_scale`` around ``qpos0``; qvel uniform in the same range for
Hopper, Humanoid, Swimmer and Walker2d, ``reset_noise_scale * N(0, 1)`` for Ant and
HalfCheetah; Reacher draws qpos uniform in +-0.1, the target uniform in the disc of radius
0.2 and qvel uniform in +-0.005 with the target's velocity 0.

Differences from the C-MuJoCo originals: MJX computes in float32 (Gymnasium float64), and
observations are float32 (Gymnasium returns float64). Humanoid's MJCF asks for the PGS
solver, which MJX lacks; the MJX model uses Newton (same contact problem, a different
iterative solver; one step agrees to ~5e-5). Ant's contacts differ more: see ``Ant``.
tests/test_mjx_parity.py lists the measured differences per task. Reacher's target is drawn in polar
coordinates (``r = 0.2 sqrt(u)``), the same uniform distribution on the disc as
Gymnasium's rejection sampling, without a data-dependent loop.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs.mjx.base import (
    MjxEnv,
    MjxParams,
    impl_field,
    normal_noise,
    uniform_noise,
)
from jaxplan.errors import UserError


def _ctrl_cost(weight: Any, action: jax.Array) -> jax.Array:
    """``weight * sum(action ** 2)``."""
    return weight * jnp.sum(jnp.square(action))


def _within(x: jax.Array, bounds: tuple[Any, Any], inclusive: bool = False) -> jax.Array:
    low, high = bounds
    if inclusive:
        return (low <= x) & (x <= high)
    return (low < x) & (x < high)


def _positions(qpos: jax.Array, skip: int, exclude: bool) -> jax.Array:
    return qpos[skip:] if exclude else qpos


def _noisy_reset(env: MjxEnv, key: jax.Array, scale: Any, qvel_noise: Any = uniform_noise) -> tuple[jax.Array, jax.Array]:
    """The v5 reset: qpos uniform in ``+-scale`` around ``qpos0``, qvel ``qvel_noise``
    (``uniform_noise`` or ``normal_noise``) of the same scale."""
    k_pos, k_vel = jax.random.split(key)
    qpos = env.init_qpos + uniform_noise(k_pos, (env.nq,), scale)
    qvel = qvel_noise(k_vel, (env.nv,), scale)
    return qpos, qvel


def _planar_info(qpos: jax.Array, x_velocity: jax.Array, y_velocity: jax.Array) -> dict[str, jax.Array]:
    """The position and velocity entries of the info of the tasks that move in the plane."""
    return {
        "x_position": qpos[0],
        "y_position": qpos[1],
        "distance_from_origin": jnp.linalg.norm(qpos[0:2]),
        "x_velocity": x_velocity,
        "y_velocity": y_velocity,
    }


# ============================================================================== Ant


@struct.dataclass
class AntParams(MjxParams):
    """``AntEnv`` (ant_v5) constructor keywords."""

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 0.5
    contact_cost_weight: float = 5e-4
    healthy_reward: float = 1.0
    terminate_when_unhealthy: bool = True
    healthy_z_range: tuple[float, float] = (0.2, 1.0)
    contact_force_range: tuple[float, float] = (-1.0, 1.0)
    reset_noise_scale: float = 0.1
    main_body: int = struct.field(pytree_node=False, default=1)
    exclude_current_positions_from_observation: bool = struct.field(pytree_node=False, default=True)
    include_cfrc_ext_in_observation: bool = struct.field(pytree_node=False, default=True)
    frame_skip: int = struct.field(pytree_node=False, default=5)


class Ant(MjxEnv):
    """Ant-v5: a four-legged robot rewarded for moving in +x.

    obs = [qpos[2:], qvel, clip(cfrc_ext[1:], contact_force_range)] (27 + 78 = 105).
    healthy: all of qpos, qvel finite and ``min_z <= qpos[2] <= max_z`` (inclusive).

    Known physics difference: for a capsule steeper than 60 degrees to the floor, MJX's
    plane-capsule collider takes a fixed world axis as the contact's first tangent where C
    MuJoCo takes the capsule axis; with the pyramidal friction cone that is a different
    cone, so on the ground one step can differ from Gymnasium's by up to ~25% in qvel and
    O(1) in the clipped contact forces (tests/test_mjx_parity.py). In the air: 1e-5.
    """

    name = "Ant-v5"
    params_class = AntParams
    default_xml = "ant.xml"
    default_frame_skip = 5
    post_constraint = True

    def reset_qpos_qvel(self, key: jax.Array, params: AntParams) -> tuple[jax.Array, jax.Array]:
        return _noisy_reset(self, key, params.reset_noise_scale, normal_noise)

    def contact_forces(self, data: Any, params: AntParams) -> jax.Array:
        low, high = params.contact_force_range
        return jnp.clip(impl_field(data, "cfrc_ext"), low, high)

    def is_healthy(self, data: Any, params: AntParams) -> jax.Array:
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        return finite & _within(data.qpos[2], params.healthy_z_range, inclusive=True)

    def get_obs(self, data: Any, params: AntParams) -> jax.Array:
        parts = [
            _positions(data.qpos, 2, params.exclude_current_positions_from_observation),
            data.qvel,
        ]
        if params.include_cfrc_ext_in_observation:
            parts.append(self.contact_forces(data, params)[1:].ravel())
        return jnp.concatenate(parts).astype(jnp.float32)

    def observation_size(self, params: AntParams) -> int:
        size = self.nq + self.nv - 2 * params.exclude_current_positions_from_observation
        return size + (self.mj_model.nbody - 1) * 6 * params.include_cfrc_ext_in_observation

    def reward_and_done(self, data_before, data, action, params: AntParams):
        xy_before = data_before.xpos[params.main_body, :2]
        xy_after = data.xpos[params.main_body, :2]
        x_velocity, y_velocity = (xy_after - xy_before) / self.dt(params)
        healthy = self.is_healthy(data, params)
        forward_reward = params.forward_reward_weight * x_velocity
        healthy_reward = healthy * params.healthy_reward
        ctrl_cost = _ctrl_cost(params.ctrl_cost_weight, action)
        contact_cost = params.contact_cost_weight * jnp.sum(jnp.square(self.contact_forces(data, params)))
        reward = forward_reward + healthy_reward - ctrl_cost - contact_cost
        terminated = jnp.logical_and(~healthy, params.terminate_when_unhealthy)
        info = {
            **_planar_info(data.qpos, x_velocity, y_velocity),
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
            "reward_contact": -contact_cost,
            "reward_survive": healthy_reward,
        }
        return reward, terminated, info


# ============================================================================== HalfCheetah


@struct.dataclass
class HalfCheetahParams(MjxParams):
    """``HalfCheetahEnv`` (half_cheetah_v5) constructor keywords."""

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 0.1
    reset_noise_scale: float = 0.1
    exclude_current_positions_from_observation: bool = struct.field(pytree_node=False, default=True)
    frame_skip: int = struct.field(pytree_node=False, default=5)


class HalfCheetah(MjxEnv):
    """HalfCheetah-v5: a planar cheetah rewarded for running in +x; never terminates.

    obs = [qpos[1:], qvel] (17).
    """

    name = "HalfCheetah-v5"
    params_class = HalfCheetahParams
    default_xml = "half_cheetah.xml"
    default_frame_skip = 5

    def reset_qpos_qvel(self, key, params: HalfCheetahParams):
        return _noisy_reset(self, key, params.reset_noise_scale, normal_noise)

    def get_obs(self, data, params: HalfCheetahParams):
        position = _positions(data.qpos, 1, params.exclude_current_positions_from_observation)
        return jnp.concatenate([position, data.qvel]).astype(jnp.float32)

    def observation_size(self, params: HalfCheetahParams) -> int:
        return self.nq + self.nv - params.exclude_current_positions_from_observation

    def reward_and_done(self, data_before, data, action, params: HalfCheetahParams):
        x_velocity = (data.qpos[0] - data_before.qpos[0]) / self.dt(params)
        forward_reward = params.forward_reward_weight * x_velocity
        ctrl_cost = _ctrl_cost(params.ctrl_cost_weight, action)
        info = {
            "x_position": data.qpos[0],
            "x_velocity": x_velocity,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
        }
        return forward_reward - ctrl_cost, jnp.zeros((), jnp.bool_), info


# ============================================================================== Hopper / Walker2d


@struct.dataclass
class HopperParams(MjxParams):
    """``HopperEnv`` (hopper_v5) constructor keywords."""

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 1e-3
    healthy_reward: float = 1.0
    terminate_when_unhealthy: bool = True
    healthy_state_range: tuple[float, float] = (-100.0, 100.0)
    healthy_z_range: tuple[float, float] = (0.7, float("inf"))
    healthy_angle_range: tuple[float, float] = (-0.2, 0.2)
    reset_noise_scale: float = 5e-3
    exclude_current_positions_from_observation: bool = struct.field(pytree_node=False, default=True)
    frame_skip: int = struct.field(pytree_node=False, default=4)


@struct.dataclass
class Walker2dParams(MjxParams):
    """``Walker2dEnv`` (walker2d_v5) constructor keywords."""

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 1e-3
    healthy_reward: float = 1.0
    terminate_when_unhealthy: bool = True
    healthy_z_range: tuple[float, float] = (0.8, 2.0)
    healthy_angle_range: tuple[float, float] = (-1.0, 1.0)
    reset_noise_scale: float = 5e-3
    exclude_current_positions_from_observation: bool = struct.field(pytree_node=False, default=True)
    frame_skip: int = struct.field(pytree_node=False, default=4)


class _PlanarWalker(MjxEnv):
    """Hopper and Walker2d: planar, obs = [qpos[1:], clip(qvel, -10, 10)], uniform reset."""

    default_frame_skip = 4

    def reset_qpos_qvel(self, key, params):
        return _noisy_reset(self, key, params.reset_noise_scale)

    def get_obs(self, data, params):
        position = _positions(data.qpos, 1, params.exclude_current_positions_from_observation)
        return jnp.concatenate([position, jnp.clip(data.qvel, -10.0, 10.0)]).astype(jnp.float32)

    def observation_size(self, params) -> int:
        return self.nq + self.nv - params.exclude_current_positions_from_observation

    def is_healthy(self, data, params) -> jax.Array:
        raise NotImplementedError

    def reward_and_done(self, data_before, data, action, params):
        x_velocity = (data.qpos[0] - data_before.qpos[0]) / self.dt(params)
        healthy = self.is_healthy(data, params)
        forward_reward = params.forward_reward_weight * x_velocity
        healthy_reward = healthy * params.healthy_reward
        ctrl_cost = _ctrl_cost(params.ctrl_cost_weight, action)
        reward = forward_reward + healthy_reward - ctrl_cost
        terminated = jnp.logical_and(~healthy, params.terminate_when_unhealthy)
        info = {
            "x_position": data.qpos[0],
            "z_distance_from_origin": data.qpos[1] - self.init_qpos[1],
            "x_velocity": x_velocity,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
            "reward_survive": healthy_reward,
        }
        return reward, terminated, info


class Hopper(_PlanarWalker):
    """Hopper-v5: a one-legged hopper. obs (11).

    healthy: every entry of ``[qpos, qvel][2:]`` strictly inside ``healthy_state_range``,
    ``qpos[1]`` (z) strictly inside ``healthy_z_range``, ``qpos[2]`` (angle) strictly inside
    ``healthy_angle_range``.
    """

    name = "Hopper-v5"
    params_class = HopperParams
    default_xml = "hopper.xml"

    def is_healthy(self, data, params: HopperParams) -> jax.Array:
        state = jnp.concatenate([data.qpos, data.qvel])[2:]
        healthy_state = jnp.all(_within(state, params.healthy_state_range))
        return (
            healthy_state
            & _within(data.qpos[1], params.healthy_z_range)
            & _within(data.qpos[2], params.healthy_angle_range)
        )


class Walker2d(_PlanarWalker):
    """Walker2d-v5 (``walker2d_v5.xml``, both feet with friction 0.9). obs (17).

    healthy: ``qpos[1]`` (z) strictly inside ``healthy_z_range`` and ``qpos[2]`` (angle)
    strictly inside ``healthy_angle_range``.
    """

    name = "Walker2d-v5"
    params_class = Walker2dParams
    default_xml = "walker2d_v5.xml"

    def is_healthy(self, data, params: Walker2dParams) -> jax.Array:
        healthy_z = _within(data.qpos[1], params.healthy_z_range)
        return healthy_z & _within(data.qpos[2], params.healthy_angle_range)


# ============================================================================== Humanoid


@struct.dataclass
class HumanoidParams(MjxParams):
    """``HumanoidEnv`` (humanoid_v5) constructor keywords."""

    forward_reward_weight: float = 1.25
    ctrl_cost_weight: float = 0.1
    contact_cost_weight: float = 5e-7
    contact_cost_range: tuple[float, float] = (-float("inf"), 10.0)
    healthy_reward: float = 5.0
    terminate_when_unhealthy: bool = True
    healthy_z_range: tuple[float, float] = (1.0, 2.0)
    reset_noise_scale: float = 1e-2
    exclude_current_positions_from_observation: bool = struct.field(pytree_node=False, default=True)
    include_cinert_in_observation: bool = struct.field(pytree_node=False, default=True)
    include_cvel_in_observation: bool = struct.field(pytree_node=False, default=True)
    include_qfrc_actuator_in_observation: bool = struct.field(pytree_node=False, default=True)
    include_cfrc_ext_in_observation: bool = struct.field(pytree_node=False, default=True)
    frame_skip: int = struct.field(pytree_node=False, default=5)


class Humanoid(MjxEnv):
    """Humanoid-v5: a 3D humanoid rewarded for walking in +x (x of the mass centre).

    obs = [qpos[2:], qvel, cinert[1:], cvel[1:], qfrc_actuator[6:], cfrc_ext[1:]]
    (22 + 23 + 130 + 78 + 17 + 78 = 348). healthy: ``min_z < qpos[2] < max_z``.
    """

    name = "Humanoid-v5"
    params_class = HumanoidParams
    default_xml = "humanoid.xml"
    default_frame_skip = 5
    post_constraint = True
    solver = int(mujoco.mjtSolver.mjSOL_NEWTON)  # MJX has no PGS (the MJCF's choice)

    def reset_qpos_qvel(self, key, params: HumanoidParams):
        return _noisy_reset(self, key, params.reset_noise_scale)

    def get_obs(self, data, params: HumanoidParams):
        parts = [_positions(data.qpos, 2, params.exclude_current_positions_from_observation), data.qvel]
        if params.include_cinert_in_observation:
            parts.append(impl_field(data, "cinert")[1:].ravel())
        if params.include_cvel_in_observation:
            parts.append(data.cvel[1:].ravel())
        if params.include_qfrc_actuator_in_observation:
            parts.append(data.qfrc_actuator[6:])
        if params.include_cfrc_ext_in_observation:
            parts.append(impl_field(data, "cfrc_ext")[1:].ravel())
        return jnp.concatenate(parts).astype(jnp.float32)

    def observation_size(self, params: HumanoidParams) -> int:
        nbody = self.mj_model.nbody - 1
        return (
            self.nq
            + self.nv
            - 2 * params.exclude_current_positions_from_observation
            + nbody * 10 * params.include_cinert_in_observation
            + nbody * 6 * params.include_cvel_in_observation
            + (self.nv - 6) * params.include_qfrc_actuator_in_observation
            + nbody * 6 * params.include_cfrc_ext_in_observation
        )

    def mass_center(self, data, params: HumanoidParams) -> jax.Array:
        """x, y of ``sum_b m_b xipos_b / sum_b m_b`` (Gymnasium's ``mass_center``)."""
        mass = self.model_constant(params, "body_mass")
        return (mass @ data.xipos / jnp.sum(mass))[:2]

    def reward_and_done(self, data_before, data, action, params: HumanoidParams):
        xy_before = self.mass_center(data_before, params)
        xy_after = self.mass_center(data, params)
        x_velocity, y_velocity = (xy_after - xy_before) / self.dt(params)
        healthy = _within(data.qpos[2], params.healthy_z_range)
        forward_reward = params.forward_reward_weight * x_velocity
        healthy_reward = healthy * params.healthy_reward
        ctrl_cost = _ctrl_cost(params.ctrl_cost_weight, data.ctrl)
        low, high = params.contact_cost_range
        contact_cost = jnp.clip(
            params.contact_cost_weight * jnp.sum(jnp.square(impl_field(data, "cfrc_ext"))), low, high
        )
        reward = forward_reward + healthy_reward - ctrl_cost - contact_cost
        terminated = jnp.logical_and(~healthy, params.terminate_when_unhealthy)
        info = {
            **_planar_info(data.qpos, x_velocity, y_velocity),
            "tendon_length": data.ten_length,
            "tendon_velocity": impl_field(data, "ten_velocity"),
            "reward_survive": healthy_reward,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
            "reward_contact": -contact_cost,
        }
        return reward, terminated, info


# ============================================================================== Reacher


@struct.dataclass
class ReacherParams(MjxParams):
    """``ReacherEnv`` (reacher_v5) constructor keywords."""

    reward_dist_weight: float = 1.0
    reward_control_weight: float = 1.0
    frame_skip: int = struct.field(pytree_node=False, default=2)
    max_steps: int = struct.field(pytree_node=False, default=50)


class Reacher(MjxEnv):
    """Reacher-v5: a two-link arm reaching for a target in the plane; never terminates.

    obs = [cos(qpos[:2]), sin(qpos[:2]), qpos[2:], qvel[:2], (fingertip - target)[:2]] (10).
    """

    name = "Reacher-v5"
    params_class = ReacherParams
    default_xml = "reacher.xml"
    default_frame_skip = 2
    default_max_steps = 50

    def __init__(self, xml_file: str | None = None, backend: str | None = None) -> None:
        super().__init__(xml_file, backend)
        self.fingertip = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, "fingertip")
        self.target = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, "target")

    def reset_qpos_qvel(self, key, params: ReacherParams):
        k_pos, k_radius, k_angle, k_vel = jax.random.split(key, 4)
        qpos = self.init_qpos + uniform_noise(k_pos, (self.nq,), 0.1)
        # Uniform on the disc |goal| < 0.2 (Gymnasium: rejection sampling from the square).
        radius = 0.2 * jnp.sqrt(jax.random.uniform(k_radius, (), jnp.float32))
        angle = jax.random.uniform(k_angle, (), jnp.float32, 0.0, 2.0 * jnp.pi)
        goal = radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        qpos = qpos.at[-2:].set(goal)
        qvel = uniform_noise(k_vel, (self.nv,), 0.005).at[-2:].set(0.0)
        return qpos, qvel

    def fingertip_to_target(self, data) -> jax.Array:
        return data.xpos[self.fingertip] - data.xpos[self.target]

    def get_obs(self, data, params: ReacherParams):
        theta = data.qpos[:2]
        return jnp.concatenate(
            [jnp.cos(theta), jnp.sin(theta), data.qpos[2:], data.qvel[:2], self.fingertip_to_target(data)[:2]]
        ).astype(jnp.float32)

    def observation_size(self, params: ReacherParams) -> int:
        return 10

    def reward_and_done(self, data_before, data, action, params: ReacherParams):
        reward_dist = -jnp.linalg.norm(self.fingertip_to_target(data)) * params.reward_dist_weight
        reward_ctrl = -jnp.sum(jnp.square(action)) * params.reward_control_weight
        info = {"reward_dist": reward_dist, "reward_ctrl": reward_ctrl}
        return reward_dist + reward_ctrl, jnp.zeros((), jnp.bool_), info


# ============================================================================== Swimmer


@struct.dataclass
class SwimmerParams(MjxParams):
    """``SwimmerEnv`` (swimmer_v5) constructor keywords."""

    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 1e-4
    reset_noise_scale: float = 0.1
    exclude_current_positions_from_observation: bool = struct.field(pytree_node=False, default=True)
    frame_skip: int = struct.field(pytree_node=False, default=4)


class Swimmer(MjxEnv):
    """Swimmer-v5: a three-link swimmer in a viscous fluid; never terminates. obs (8)."""

    name = "Swimmer-v5"
    params_class = SwimmerParams
    default_xml = "swimmer.xml"
    default_frame_skip = 4

    def reset_qpos_qvel(self, key, params: SwimmerParams):
        return _noisy_reset(self, key, params.reset_noise_scale)

    def get_obs(self, data, params: SwimmerParams):
        position = _positions(data.qpos, 2, params.exclude_current_positions_from_observation)
        return jnp.concatenate([position, data.qvel]).astype(jnp.float32)

    def observation_size(self, params: SwimmerParams) -> int:
        return self.nq + self.nv - 2 * params.exclude_current_positions_from_observation

    def reward_and_done(self, data_before, data, action, params: SwimmerParams):
        x_velocity, y_velocity = (data.qpos[0:2] - data_before.qpos[0:2]) / self.dt(params)
        forward_reward = params.forward_reward_weight * x_velocity
        ctrl_cost = _ctrl_cost(params.ctrl_cost_weight, action)
        info = {
            **_planar_info(data.qpos, x_velocity, y_velocity),
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
        }
        return forward_reward - ctrl_cost, jnp.zeros((), jnp.bool_), info


# ============================================================================== factory

TASKS: dict[str, type[MjxEnv]] = {
    "Ant": Ant,
    "HalfCheetah": HalfCheetah,
    "Hopper": Hopper,
    "Humanoid": Humanoid,
    "Reacher": Reacher,
    "Swimmer": Swimmer,
    "Walker2d": Walker2d,
}
GYMNASIUM_IDS: dict[str, str] = {task: f"{task}-v5" for task in TASKS}


def _task_class(name: str) -> type[MjxEnv]:
    task = name.removeprefix("mjx/").removesuffix("-v5")
    if task not in TASKS:
        raise UserError(f"unknown MJX task {name!r}; allowed: {', '.join(GYMNASIUM_IDS.values())}")
    return TASKS[task]


def params_keywords(cls: type[MjxEnv]) -> tuple[str, ...]:
    """The keywords ``make_task`` accepts for ``cls`` (Gymnasium's, plus ``max_steps``)."""
    fields = [f.name for f in dataclasses.fields(cls.params_class) if f.name != "model"]
    return ("xml_file", "backend", "max_episode_steps", *fields)


def make_task(name: str, **kwargs: Any) -> tuple[MjxEnv, MjxParams]:
    """``(env, params)`` of the MJX version of Gymnasium task ``name`` ("Ant" or "Ant-v5").

    Keywords are Gymnasium's constructor keywords of that task (``forward_reward_weight``,
    ``ctrl_cost_weight``, ``healthy_z_range``, ``reset_noise_scale``, ``frame_skip``,
    ``xml_file``, ``main_body`` as a body name or id, ...), ``max_steps`` (alias
    ``max_episode_steps``, the time limit) and ``backend``: ``"mjx"`` or ``"c"``
    (envs/mjx/c_physics.py; default: MJX on accelerators, C on a CPU). Unknown keywords
    raise ``UserError``.
    """
    cls = _task_class(name)
    allowed = params_keywords(cls)
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise UserError(
            f"MJX task {cls.name} does not take {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}"
        )
    env = cls(xml_file=kwargs.pop("xml_file", None), backend=kwargs.pop("backend", None))
    if "max_episode_steps" in kwargs:
        kwargs["max_steps"] = kwargs.pop("max_episode_steps")
    if "main_body" in kwargs and isinstance(kwargs["main_body"], str):
        body = mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_BODY, kwargs["main_body"])
        if body < 0:
            raise UserError(f"{cls.name}: no body named {kwargs['main_body']!r} in {env.xml_path}")
        kwargs["main_body"] = body
    for key in ("frame_skip", "max_steps", "main_body"):
        if key in kwargs:
            kwargs[key] = int(kwargs[key])
    for key, value in kwargs.items():
        if isinstance(value, (list, np.ndarray)):
            kwargs[key] = tuple(float(v) for v in value)
    params = env.default_params.replace(**kwargs)
    return env, params


__all__ = [
    "Ant",
    "AntParams",
    "GYMNASIUM_IDS",
    "HalfCheetah",
    "HalfCheetahParams",
    "Hopper",
    "HopperParams",
    "Humanoid",
    "HumanoidParams",
    "Reacher",
    "ReacherParams",
    "Swimmer",
    "SwimmerParams",
    "TASKS",
    "Walker2d",
    "Walker2dParams",
    "make_task",
    "params_keywords",
]
