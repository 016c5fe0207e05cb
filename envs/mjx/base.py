"""Shared machinery of the MJX locomotion tasks: model loading, physics step, state.

Every task loads the MJCF file that Gymnasium 1.4 ships
(``gymnasium/envs/mujoco/assets/<name>.xml``), puts it on the device with
``mjx.put_model(..., impl="jax")`` (the pure-JAX MJX implementation, which runs on CPU)
and advances it with ``mjx.step``, exactly as ``gymnasium.envs.mujoco.MujocoEnv`` does with
C MuJoCo::

    data.ctrl = action;  mj_step(model, data, nstep=frame_skip);  mj_rnePostConstraint(model, data)

so one environment step lasts ``dt = model.opt.timestep * frame_skip`` seconds. As in C
MuJoCo, the position-dependent quantities read after a step (``xpos``, ``xipos``,
``cinert``, ``cvel``, ``qfrc_actuator``) are those of the last forward pass inside the step
(for RK4: at its last stage), not recomputed at the new ``qpos``; the tasks read them the
same way Gymnasium does, which is what makes the rewards match.

State and params are ``flax.struct`` dataclasses. The ``mjx.Model`` lives in the params
(``params.model``), so a sweep can ``jax.vmap`` over physics constants as over any other
parameter; shapes and the number of sub-steps (``frame_skip``) are static.

The physics options are Gymnasium's MJCF ones (RK4 for all but HalfCheetah, 100 Newton
iterations, 50 line-search steps), which is what parity needs and what makes MJX slow on a
CPU. A faster, no longer Gymnasium-exact variant swaps the model's options::

    opt = dataclasses.replace(params.model.opt, iterations=4, ls_iterations=8)
    params = params.replace(model=params.model.replace(opt=opt))

(``jaxplan bench env-speed`` measures the tasks as shipped, results/env-speed/mjx; Brax's
own MJCF variants also replace RK4 by Euler.)

No Brax code is used: Brax's MJX pipeline is a thin layer over the same three calls
(``put_model`` / ``make_data`` / ``step``), and Brax's own locomotion envs differ from
Gymnasium's v5 definitions (observations, reset noise, healthy ranges).
"""

from __future__ import annotations

import os
from functools import lru_cache
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs.core import EnvParams, Environment
from envs.mjx.c_physics import CPhysics
from envs.spaces import Box
from jaxplan.errors import UserError


# XLA options that cut the CPU compile time of an MJX step at the price of slower
# execution: for tests and short checks, e.g. ``jax.jit(env.step, compiler_options=FAST_COMPILE)``.
# They change code generation only, not the arithmetic (no fast-math).
FAST_COMPILE: dict[str, Any] = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_backend_optimization_level": 0,
}


def gymnasium_asset_dir() -> str:
    """Directory of the MJCF files shipped with the installed Gymnasium (no download)."""
    import gymnasium.envs.mujoco as gym_mujoco

    return os.path.join(os.path.dirname(gym_mujoco.__file__), "assets")


def resolve_xml(xml_file: str) -> str:
    """An absolute path: Gymnasium's asset directory is searched for a bare file name."""
    if os.path.isabs(xml_file) or os.path.exists(xml_file):
        return os.path.abspath(xml_file)
    return os.path.join(gymnasium_asset_dir(), xml_file)


@lru_cache(maxsize=32)
def load_model(xml_path: str, solver: int | None = None) -> mujoco.MjModel:
    """The compiled C model of ``xml_path``; ``solver`` overrides ``opt.solver``.

    MJX implements the CG and Newton solvers only; Humanoid's MJCF asks for PGS, so its MJX
    model uses Newton (both solve the same convex contact problem; see envs/mjx/tasks.py).
    Cached: callers must not modify the returned model.
    """
    model = mujoco.MjModel.from_xml_path(xml_path)
    if solver is not None:
        model.opt.solver = solver
    return model


@lru_cache(maxsize=32)
def device_model(xml_path: str, solver: int | None = None) -> mjx.Model:
    """``mjx.put_model`` of ``load_model(xml_path, solver)`` with the pure-JAX implementation.

    Evaluated eagerly even when first called while a function is being traced (a training
    program builds its environment inside ``jit``): ``put_model`` runs jnp operations, and
    without ``ensure_compile_time_eval`` the cache would keep that trace's tracers and leak
    them into the next program that asks for the same model."""
    with jax.ensure_compile_time_eval():
        return mjx.put_model(load_model(xml_path, solver), impl="jax")


@struct.dataclass
class MjxParams(EnvParams):
    """Parameters shared by every MJX task.

    ``model`` is the device model (a pytree: arrays are leaves, sizes are static);
    ``frame_skip`` physics steps make one environment step; ``max_steps`` is the
    ``TimeLimit`` of the Gymnasium registration (1000; Reacher 50).
    """

    model: Any = None
    frame_skip: int = struct.field(pytree_node=False, default=5)
    max_steps: int = struct.field(pytree_node=False, default=1000)


@struct.dataclass
class MjxState:
    """The physics data of one environment and the number of steps taken this episode."""

    data: Any  # mjx.Data (backend "mjx") or envs.mjx.c_physics.CData (backend "c")
    time: jax.Array  # int32


def physics_step(params: MjxParams, data: Any, action: jax.Array, post_constraint: bool) -> Any:
    """``frame_skip`` calls of ``mjx.step`` with ``ctrl = action``, then (optionally)
    ``mjx.rne_postconstraint`` (fills ``cfrc_ext``, as Gymnasium's ``mj_rnePostConstraint``).

    MuJoCo clamps ``ctrl`` to ``ctrlrange`` inside the actuation stage; ``data.ctrl`` keeps
    the action as given (as in C), and the tasks' control costs use the unclamped action.
    """
    model = params.model
    data = data.replace(ctrl=jnp.asarray(action, data.ctrl.dtype))
    data = jax.lax.fori_loop(0, params.frame_skip, lambda _, d: mjx.step(model, d), data)
    if post_constraint:
        data = mjx.rne_postconstraint(model, data)
    return data


def init_data(params: MjxParams, qpos: jax.Array, qvel: jax.Array) -> Any:
    """Gymnasium's ``mj_resetData`` + ``set_state(qpos, qvel)``: fresh data, then ``mj_forward``.

    ``mj_forward`` does not run ``mj_rnePostConstraint``, so ``cfrc_ext`` is zero in the
    first observation of an episode, in Gymnasium as here.
    """
    data = mjx.make_data(params.model)
    data = data.replace(qpos=jnp.asarray(qpos, data.qpos.dtype), qvel=jnp.asarray(qvel, data.qvel.dtype))
    return mjx.forward(params.model, data)


def impl_field(data: Any, name: str) -> jax.Array:
    """A field MJX keeps in its implementation-specific part (``cinert``, ``cfrc_ext``,
    ``ten_velocity``) of ``mjx.Data``; the C backend's ``CData`` has it at the top level."""
    return getattr(getattr(data, "_impl", data), name)


def uniform_noise(key: jax.Array, shape: tuple[int, ...], scale: Any) -> jax.Array:
    """``np_random.uniform(low=-scale, high=scale, size=shape)`` as float32."""
    return jax.random.uniform(key, shape, jnp.float32, minval=-1.0, maxval=1.0) * scale


def normal_noise(key: jax.Array, shape: tuple[int, ...], scale: Any) -> jax.Array:
    """``scale * np_random.standard_normal(shape)`` as float32."""
    return scale * jax.random.normal(key, shape, jnp.float32)


BACKENDS: tuple[str, ...] = ("mjx", "c")


def default_backend() -> str:
    """MJX on accelerators, C MuJoCo on a CPU (where it is the faster engine by far)."""
    return "c" if jax.default_backend() == "cpu" else "mjx"


def check_backend(backend: str | None) -> str:
    """``backend`` or the default one; a name outside ``BACKENDS`` raises ``UserError``."""
    if backend is None:
        return default_backend()
    if backend not in BACKENDS:
        raise UserError(f"unknown MuJoCo backend {backend!r}; allowed: {', '.join(BACKENDS)}")
    return backend


class MjxEnv(Environment[MjxState, MjxParams]):
    """Base class of a Gymnasium v5 MuJoCo task, stepped with MJX (``backend="mjx"``) or
    with C MuJoCo from inside the program (``"c"``, envs/mjx/c_physics.py).

    Subclasses define ``params_class``, ``default_xml``, ``default_frame_skip``,
    ``default_max_steps``, ``post_constraint`` (whether the task reads ``cfrc_ext``) and the
    methods ``reset_qpos_qvel`` (the reset noise), ``get_obs`` and ``reward_and_done``.
    """

    name = "MjxEnv"
    params_class: type = MjxParams
    default_xml: str = ""
    default_frame_skip: int = 5
    default_max_steps: int = 1000
    post_constraint: bool = False
    solver: int | None = None

    def __init__(self, xml_file: str | None = None, backend: str | None = None) -> None:
        self.backend = check_backend(backend)
        self.xml_path = resolve_xml(xml_file or self.default_xml)
        # The C backend runs the MJCF as written; MJX needs a solver it implements.
        self.mj_model = load_model(self.xml_path, self.solver if self.backend == "mjx" else None)
        self.nq, self.nv, self.nu = self.mj_model.nq, self.mj_model.nv, self.mj_model.nu
        self.init_qpos = np.array(self.mj_model.qpos0, np.float32)
        self.c_physics = CPhysics(self.mj_model, self.post_constraint) if self.backend == "c" else None

    @property
    def default_params(self) -> MjxParams:
        """MJX: the device model is in the params (a pytree a sweep can vmap); C: no model
        (``params.model`` is None), the physics is the C model this environment holds."""
        return self.params_class(
            model=device_model(self.xml_path, self.solver) if self.backend == "mjx" else None,
            frame_skip=self.default_frame_skip,
            max_steps=self.default_max_steps,
        )

    def model_constant(self, params: Any, name: str) -> Any:
        """A model array the tasks read (``body_mass``): from the params' device model under
        MJX, from the C model otherwise."""
        if self.backend == "mjx":
            return getattr(params.model, name)
        return jnp.asarray(getattr(self.mj_model, name), jnp.float32)

    def dt(self, params: Any) -> Any:
        """Seconds per environment step: ``model.opt.timestep * frame_skip``."""
        if self.backend == "mjx":
            return params.model.opt.timestep * params.frame_skip
        return float(self.mj_model.opt.timestep) * params.frame_skip

    # ------------------------------------------------------------------ task hooks
    def reset_qpos_qvel(self, key: jax.Array, params: Any) -> tuple[jax.Array, jax.Array]:
        raise NotImplementedError

    def get_obs(self, data: Any, params: Any) -> jax.Array:
        raise NotImplementedError

    def reward_and_done(
        self, data_before: Any, data: Any, action: jax.Array, params: Any
    ) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        """(reward, terminated, info) of the transition ``data_before -> data``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ API
    def init_state(self, qpos: jax.Array, qvel: jax.Array, params: Any) -> tuple[jax.Array, MjxState]:
        """(obs, state) of an episode started at ``(qpos, qvel)`` (Gymnasium's ``set_state``)."""
        if self.backend == "c":
            data = self.c_physics.init(qpos, qvel)
        else:
            data = init_data(params, qpos, qvel)
        return self.get_obs(data, params), MjxState(data, jnp.zeros((), jnp.int32))

    def reset(self, key: jax.Array, params: Any) -> tuple[jax.Array, MjxState]:
        qpos, qvel = self.reset_qpos_qvel(key, params)
        return self.init_state(qpos, qvel, params)

    def step(
        self, key: jax.Array, state: MjxState, action: jax.Array, params: Any
    ) -> tuple[jax.Array, MjxState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        del key  # deterministic dynamics
        if self.backend == "c":
            data = self.c_physics.step(state.data, action, params.frame_skip)
        else:
            data = physics_step(params, state.data, action, self.post_constraint)
        reward, terminated, info = self.reward_and_done(state.data, data, action, params)
        time = state.time + 1
        truncated = time >= params.max_steps
        info = {k: jnp.asarray(v, jnp.float32) for k, v in info.items()}
        return (
            self.get_obs(data, params),
            MjxState(data, time),
            jnp.asarray(reward, jnp.float32),
            jnp.asarray(terminated, jnp.bool_),
            jnp.asarray(truncated, jnp.bool_),
            info,
        )

    def observation_size(self, params: Any) -> int:
        raise NotImplementedError

    def observation_space(self, params: Any) -> Box:
        return Box(low=-np.inf, high=np.inf, shape=(self.observation_size(params),), dtype=jnp.float32)

    def action_space(self, params: Any) -> Box:
        """Gymnasium's ``MujocoEnv._set_action_space``: the actuators' ``ctrlrange`` (float32)."""
        bounds = np.asarray(self.mj_model.actuator_ctrlrange, np.float32)
        return Box(low=bounds[:, 0].copy(), high=bounds[:, 1].copy(), shape=(self.nu,), dtype=jnp.float32)

    def render(self, state: MjxState, params: Any, width: int = 480, height: int = 480) -> np.ndarray:
        """An RGB image of one (unbatched) state through ``mujoco.Renderer`` (needs OpenGL:
        set ``MUJOCO_GL=egl`` or ``osmesa`` on a headless machine)."""
        mj_data = mujoco.MjData(self.mj_model)
        mj_data.qpos[:] = np.asarray(state.data.qpos, np.float64)
        mj_data.qvel[:] = np.asarray(state.data.qvel, np.float64)
        mujoco.mj_forward(self.mj_model, mj_data)
        try:
            renderer = mujoco.Renderer(self.mj_model, height=height, width=width)
        except Exception as error:  # no OpenGL context on this machine
            raise NotImplementedError(f"{self.name}: MuJoCo rendering needs OpenGL ({error})") from error
        try:
            renderer.update_scene(mj_data)
            return np.asarray(renderer.render(), np.uint8)
        finally:
            renderer.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(xml_file={os.path.basename(self.xml_path)!r}, backend={self.backend!r})"
