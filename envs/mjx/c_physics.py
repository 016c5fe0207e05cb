"""C MuJoCo as the physics of the MuJoCo tasks, called from inside ``jit`` (backend ``"c"``).

MJX is the engine for accelerators; on a CPU the field's engine is MuJoCo's C library,
the one Gymnasium's environments step. This backend keeps the tasks' definitions
(envs/mjx/tasks.py: observation, reward, termination, info are the same JAX code for both
backends) and swaps the physics only: one ``jax.pure_callback`` advances a whole batch of
environments in C. Per environment and step, exactly Gymnasium's ``do_simulation``::

    mj_setState(model, data, state, mjSTATE_INTEGRATION)
    data.ctrl = action;  mj_step(model, data, nstep=frame_skip);  mj_rnePostConstraint(model, data)
    state = mj_getState(model, data, mjSTATE_INTEGRATION)

The environment stays a pure function: the integration state (time, qpos, qvel, act,
warm start, ctrl, applied forces; what MuJoCo needs to continue a simulation exactly)
travels in the JAX state, and the callback reads nothing but its inputs, so the same state
and action give the same result. The state is kept as the bits of its float64 values
(``uint32`` pairs): C MuJoCo continues from exactly the numbers it stopped at, without
``jax_enable_x64``, so a trajectory is Gymnasium's to the last bit. The fields the tasks
read (``CData``) come out as float32, as MJX's do.

On CPU the calls run as an XLA FFI target (``jaxplan/kernels/native/mujoco_step.cc``: the
same C calls, without a Python callback's fixed cost and per-environment Python work);
without its library, with ``JAXPLAN_NATIVE=0`` or on another platform, as a
``pure_callback`` through the Python bindings. Either way the batch is split over threads
(the FFI step's: XLA's intra-op pool; the callback's: a pool of its own, the bindings
releasing the GIL inside ``mj_step``), one scratch ``MjData`` each, in chunks of at least
``ENVS_PER_THREAD`` environments. Both forms give the same bits
(tests/test_c_physics.py). The C model is the MJCF's own, solver included (Humanoid keeps
PGS, which MJX lacks).
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from jaxplan.kernels import _native

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


@struct.dataclass
class CData:
    """What the tasks read of one C ``MjData`` after a step (float32, MJX's field names),
    and ``state``: the bits of the float64 integration state the next step starts from."""

    state: jax.Array  # uint32[2 * mj_stateSize(model, mjSTATE_INTEGRATION)]
    qpos: jax.Array
    qvel: jax.Array
    ctrl: jax.Array
    xpos: jax.Array
    xipos: jax.Array
    cvel: jax.Array
    cinert: jax.Array
    cfrc_ext: jax.Array
    qfrc_actuator: jax.Array
    ten_length: jax.Array
    ten_velocity: jax.Array


FIELDS: tuple[str, ...] = tuple(f.name for f in CData.__dataclass_fields__.values() if f.name != "state")


def field_shapes(model: mujoco.MjModel) -> dict[str, tuple[int, ...]]:
    """Shape of each ``CData`` field of one environment."""
    return {
        "qpos": (model.nq,),
        "qvel": (model.nv,),
        "ctrl": (model.nu,),
        "xpos": (model.nbody, 3),
        "xipos": (model.nbody, 3),
        "cvel": (model.nbody, 6),
        "cinert": (model.nbody, 10),
        "cfrc_ext": (model.nbody, 6),
        "qfrc_actuator": (model.nv,),
        "ten_length": (model.ntendon,),
        "ten_velocity": (model.ntendon,),
    }


def _pool_size() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


class CPhysics:
    """Batched C-MuJoCo reset and step of one model, as JAX functions (``pure_callback``)."""

    # Below this many environments per thread the pool's hand-off costs more than it saves.
    ENVS_PER_THREAD = 4

    def __init__(self, model: mujoco.MjModel, post_constraint: bool) -> None:
        self.model = model
        self.post_constraint = post_constraint
        self.nstate = mujoco.mj_stateSize(model, STATE_SPEC)
        self.shapes = field_shapes(model)
        # Empty fields (a model without tendons) are not passed through the callback; the
        # JAX side fills them in as empty arrays.
        self.returned = tuple(name for name in FIELDS if np.prod(self.shapes[name]) > 0)
        self.threads = _pool_size()
        self._datas: dict[int, mujoco.MjData] = {}
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None

    # ------------------------------------------------------------------ host side
    def _data(self) -> mujoco.MjData:
        """This thread's scratch ``MjData``. Kept in a dict by thread id, not in a
        ``threading.local``: XLA calls back on threads Python did not start, and there a
        local's ``MjData``, used for a second environment of the same call, crashed the
        process inside MuJoCo (tests/test_mjx_envs.py runs batches on that thread)."""
        key = threading.get_ident()
        data = self._datas.get(key)
        if data is None:
            with self._lock:
                data = self._datas.setdefault(key, mujoco.MjData(self.model))
        return data

    def read(self, data: mujoco.MjData, state: np.ndarray, fields: dict[str, np.ndarray], i: int) -> None:
        """Row ``i`` of the outputs from a C ``MjData``: its integration state and fields."""
        mujoco.mj_getState(self.model, data, state[i], STATE_SPEC)
        for name, out in fields.items():
            out[i] = getattr(data, name)

    def _outputs(self, n: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        state = np.empty((n, self.nstate), np.float64)
        return state, {name: np.empty((n, *self.shapes[name]), np.float32) for name in self.returned}

    def _map(self, n: int, work) -> None:
        """``work(i)`` for i < n: on the calling thread for small batches, else over the pool."""
        threads = min(self.threads, n // self.ENVS_PER_THREAD)
        if threads <= 1:
            for i in range(n):
                work(i)
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="c-mujoco")
        bounds = np.linspace(0, n, threads + 1).astype(int)
        list(self._pool.map(lambda c: [work(i) for i in range(bounds[c], bounds[c + 1])], range(threads)))

    def _host_step(self, frame_skip: int, state_bits: np.ndarray, action: np.ndarray):
        lead = action.shape[:-1]
        states = np.ascontiguousarray(state_bits).view(np.float64).reshape(-1, self.nstate)
        actions = np.asarray(action, np.float64).reshape(-1, self.model.nu)
        new_state, fields = self._outputs(len(actions))

        def work(i: int) -> None:
            data = self._data()
            mujoco.mj_setState(self.model, data, states[i], STATE_SPEC)
            data.ctrl[:] = actions[i]
            mujoco.mj_step(self.model, data, nstep=frame_skip)
            if self.post_constraint:
                mujoco.mj_rnePostConstraint(self.model, data)
            self.read(data, new_state, fields, i)

        self._map(len(actions), work)
        return self._pack(lead, new_state, fields)

    def _host_init(self, qpos: np.ndarray, qvel: np.ndarray):
        lead = qpos.shape[:-1]
        qpos = np.asarray(qpos, np.float64).reshape(-1, self.model.nq)
        qvel = np.asarray(qvel, np.float64).reshape(-1, self.model.nv)
        new_state, fields = self._outputs(len(qpos))

        def work(i: int) -> None:
            data = self._data()
            mujoco.mj_resetData(self.model, data)
            data.qpos[:] = qpos[i]
            data.qvel[:] = qvel[i]
            mujoco.mj_forward(self.model, data)
            self.read(data, new_state, fields, i)

        self._map(len(qpos), work)
        return self._pack(lead, new_state, fields)

    def _pack(self, lead: tuple[int, ...], state: np.ndarray, fields: dict[str, np.ndarray]):
        bits = state.view(np.uint32).reshape(*lead, 2 * self.nstate)
        return (bits, *(fields[name].reshape(*lead, *self.shapes[name]) for name in self.returned))

    def from_mjdata(self, data: mujoco.MjData) -> CData:
        """The ``CData`` of a C ``MjData`` (e.g. a Gymnasium environment's ``unwrapped.data``)."""
        state, fields = self._outputs(1)
        self.read(data, state, fields, 0)
        return self._cdata([jnp.asarray(x) for x in self._pack((), state, fields)])

    # ------------------------------------------------------------------ JAX side
    def _result_shapes(self) -> tuple[jax.ShapeDtypeStruct, ...]:
        bits = jax.ShapeDtypeStruct((2 * self.nstate,), jnp.uint32)
        return (bits, *(jax.ShapeDtypeStruct(self.shapes[name], jnp.float32) for name in self.returned))

    def _cdata(self, out: list[jax.Array]) -> CData:
        state, *returned = out
        values = dict(zip(self.returned, returned))
        empty = {name: jnp.zeros(state.shape[:-1] + self.shapes[name], jnp.float32) for name in FIELDS}
        return CData(state=state, **{name: values.get(name, empty[name]) for name in FIELDS})

    def _field_ids(self) -> tuple[tuple[int, ...], tuple[tuple[int, ...], ...]]:
        return tuple(FIELDS.index(n) for n in self.returned), tuple(self.shapes[n] for n in self.returned)

    def _native_or_callback(self, native, callback, *args):
        """``native(*args)`` where the FFI step is built and the program runs on CPU, else
        ``callback(*args)``; either returns the ``CData`` outputs as a list."""
        if not _native.mujoco_enabled():
            return callback(*args)
        _LIVE_MODELS[id(self.model)] = self.model  # the compiled program holds its address
        return jax.lax.platform_dependent(*args, cpu=native, default=callback)

    def init(self, qpos: jax.Array, qvel: jax.Array) -> CData:
        """Gymnasium's reset: ``mj_resetData``, ``qpos, qvel = ...``, ``mj_forward``."""
        ids, shapes = self._field_ids()
        native = lambda q, v: list(_native.mujoco_init(self.model._address, q, v, self.nstate, ids, shapes))
        callback = lambda q, v: list(jax.pure_callback(self._host_init, self._result_shapes(), q, v,
                                                       vmap_method="broadcast_all"))
        out = self._native_or_callback(native, callback, jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32))
        return self._cdata(out)

    def step(self, data: CData, action: jax.Array, frame_skip: int) -> CData:
        """``frame_skip`` C steps with ``ctrl = action`` from ``data.state`` (module docstring)."""
        ids, shapes = self._field_ids()
        native = lambda bits, a: list(_native.mujoco_step(self.model._address, bits, a, frame_skip,
                                                          self.post_constraint, ids, shapes))
        callback = lambda bits, a: list(jax.pure_callback(lambda b, x: self._host_step(frame_skip, b, x),
                                                          self._result_shapes(), bits, a, vmap_method="broadcast_all"))
        out = self._native_or_callback(native, callback, data.state, jnp.asarray(action, jnp.float32))
        return self._cdata(out)


# Models whose address a traced program holds (the FFI step's ``model`` attribute): kept
# for the life of the process, as a compiled program may outlive the environment object.
_LIVE_MODELS: dict[int, mujoco.MjModel] = {}
