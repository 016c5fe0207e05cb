"""Native (C++, XLA FFI) CPU kernels of the engine (internal): the reverse pass of CALVIN's
2D backup, the forward K-loop and reverse pass of its embodied (3D) backup in gradients,
the forward K-loop of the fixed-move 2D backup, and the first-person renderer of the 3D
mazes.

XLA:CPU compiles the forward backup well but not its reverse: the motion-kernel cotangent
``dP(a, d) = sum_s gN(a, s) V(s + d)`` is a reduction to 81 numbers per backup, which it
runs at a small fraction of the forward's speed (``results/kernel-speed/calvin_grad_ops.md``).
``native/calvin_reverse.cc`` does the whole reverse of one segment of backups per call,
lane-block by lane-block with cache-resident scratch (see its header for the equations);
``_engine`` uses it on CPU for the 2D dense kind and keeps its XLA form everywhere else
(GPU, fixed moves) and whenever the library is not built.

The embodied backup (states (o, s), a kernel shared by the batch) has a reverse pass of
several of XLA's forward passes: recomputing every backup's Q for its argmax, the chosen
kernel weights through select chains over the actions, and the kernel cotangent as a
matrix product over all actions. On CPU the forward of its gradient runs instead as
``native/calvin_forward_3d.cc``, which keeps each backup's input V, first argmax idx
(int8) and that action's N_sel, and its reverse as ``native/calvin_reverse_3d.cc``, which
reads them (the same quantities as XLA's form, float32 rounding apart: the forward sums
N in another order than XLA's matrix product). A forward that is not differentiated keeps
XLA's loop and its numbers.

The plain grid backup (``"moves"`` kind, 2D: ``plain_value_iteration[_batched]``) XLA:CPU
compiles to one pass over the whole batch per backup, its maps (2 MB at batch 1024) read
from L3 every backup. ``native/moves_forward.cc`` runs all the backups of one block of
lanes in scratch that stays in the first cache levels; ``_engine`` uses it on CPU for the
forward loop of calls that are not differentiated, at batch 4 and more (same numbers, bit
for bit).

The 3D mazes' RGB-D frames (``envs.maze3d_render``) XLA:CPU renders as fused selects over
every pixel; ``native/maze3d_render.cc`` walks each pixel column's ray once and fills the
frame row by row from per-column and per-row quantities (the same float32 operations, so
the same pixels as the XLA form up to the rounding of fused multiply-adds and of exp).
``envs.maze3d_render.render_rgbd`` uses it on CPU.

The C backend of the MuJoCo tasks (``envs/mjx/c_physics.py``) steps a batch of
environments with C MuJoCo; ``native/mujoco_step.cc`` makes the same calls (Gymnasium's)
as an FFI target instead of a Python callback per step. It links MuJoCo's own library (the
``mujoco`` package's), so it is a library of its own, ``native/libjaxplan_mujoco.so``: the
kernels above do not depend on it.

Build: ``python -m jaxplan.kernels.native`` (``make install`` runs it) compiles
``native/*.cc`` against the FFI headers that jaxlib ships into
``native/libjaxplan_native.so`` (and ``native/mujoco_step.cc`` against the ``mujoco``
package's headers and library into ``native/libjaxplan_mujoco.so``). ``JAXPLAN_NATIVE=0`` in the environment turns the native
path off (read when a function is traced), e.g. to compare the two forms.
"""

from __future__ import annotations

import ctypes
import os
import subprocess
import warnings
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).parent / "native"
SOURCES = (HERE / "calvin_reverse.cc", HERE / "calvin_forward_3d.cc", HERE / "calvin_reverse_3d.cc", HERE / "moves_forward.cc",
           HERE / "maze3d_render.cc")
HEADERS = (HERE / "common.h",)
LIBRARY = HERE / "libjaxplan_native.so"
TARGET = "jaxplan_calvin_reverse_2d"
TARGET_3D = "jaxplan_calvin_reverse_3d"
FORWARD_3D_TARGET = "jaxplan_calvin_forward_3d"
MOVES_TARGET = "jaxplan_moves_forward_2d"
MAZE3D_RENDER_TARGET = "jaxplan_maze3d_render"
MUJOCO_SOURCES = (HERE / "mujoco_step.cc",)
MUJOCO_LIBRARY = HERE / "libjaxplan_mujoco.so"
MUJOCO_STEP_TARGET, MUJOCO_INIT_TARGET = "jaxplan_mujoco_step", "jaxplan_mujoco_init"


def compile_command() -> list[str]:
    """The g++ command that builds ``LIBRARY`` from ``SOURCES``."""
    return [
        os.environ.get("CXX", "g++"), "-O3", "-march=native", "-std=c++17", "-shared", "-fPIC",
        "-fno-math-errno", "-isystem", jax.ffi.include_dir(), *map(str, SOURCES), "-o", str(LIBRARY),
    ]


def mujoco_library() -> Path:
    """The ``mujoco`` package's shared library (its headers are in ``include/`` beside it)."""
    import mujoco

    found = sorted(Path(mujoco.__file__).parent.glob("libmujoco.so*"))
    if not found:
        raise OSError(f"no libmujoco.so in {Path(mujoco.__file__).parent}")
    return found[0]


def mujoco_compile_command() -> list[str]:
    """The g++ command that builds ``MUJOCO_LIBRARY``, linked to ``mujoco_library()`` by its
    path (rpath), the library the ``mujoco`` module loads: one MuJoCo in the process."""
    lib = mujoco_library()
    return [
        os.environ.get("CXX", "g++"), "-O2", "-march=native", "-std=c++17", "-shared", "-fPIC",
        "-isystem", jax.ffi.include_dir(), "-isystem", str(lib.parent / "include"), "-I", str(HERE),
        *map(str, MUJOCO_SOURCES), f"-L{lib.parent}", f"-l:{lib.name}", f"-Wl,-rpath,{lib.parent}",
        "-o", str(MUJOCO_LIBRARY),
    ]


def _build_one(cmd: list[str], library: Path) -> Path:
    tmp = library.with_suffix(".so.tmp")
    cmd[-1] = str(tmp)
    subprocess.run(cmd, check=True)
    os.replace(tmp, library)
    return library


def build() -> list[Path]:
    """Compile the libraries (atomically: a failed build leaves no half-written file)."""
    return [_build_one(compile_command(), LIBRARY), _build_one(mujoco_compile_command(), MUJOCO_LIBRARY)]


def _current(library: Path, sources: tuple[Path, ...]) -> bool:
    """Whether ``library`` is built and newer than ``sources`` and the headers."""
    newest = max(f.stat().st_mtime for f in sources + HEADERS)
    return library.exists() and library.stat().st_mtime >= newest


def _load_library(library: Path, sources: tuple[Path, ...], what: str, otherwise: str,
                  targets: dict[str, str]) -> bool:
    """Register ``targets`` (FFI name -> exported symbol) of ``library``; False, with a
    warning naming ``what`` and what happens ``otherwise``, when it is missing or stale."""
    if not _current(library, sources):
        state = "is older than its sources" if library.exists() else "is not built"
        warnings.warn(
            f"jaxplan: {what} {state} (build it with `python -m jaxplan.kernels.native`, which `make install`"
            f" runs); {otherwise}",
            stacklevel=3,
        )
        return False
    lib = ctypes.cdll.LoadLibrary(str(library))
    for name, symbol in targets.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return True


@lru_cache(maxsize=None)
def _load() -> bool:
    return _load_library(
        LIBRARY, SOURCES, "the native CPU kernels' library",
        "CALVIN's 2D backward, the plain 2D backup and the 3D mazes' renderer use their slower XLA forms",
        {TARGET: "JaxplanCalvinReverse2D", TARGET_3D: "JaxplanCalvinReverse3D",
         FORWARD_3D_TARGET: "JaxplanCalvinForward3D", MOVES_TARGET: "JaxplanMovesForward2D",
         MAZE3D_RENDER_TARGET: "JaxplanMaze3DRender"})


def mujoco_library_current() -> bool:
    """Whether ``MUJOCO_LIBRARY`` is built and newer than its sources (nothing is loaded)."""
    return _current(MUJOCO_LIBRARY, MUJOCO_SOURCES)


@lru_cache(maxsize=None)
def _load_mujoco() -> bool:
    import mujoco  # noqa: F401 (loads libmujoco first, so the rpath finds the same one)

    return _load_library(
        MUJOCO_LIBRARY, MUJOCO_SOURCES, "the native C-MuJoCo step's library",
        "the MuJoCo tasks' C backend steps through a Python callback",
        {MUJOCO_STEP_TARGET: "JaxplanMujocoStep", MUJOCO_INIT_TARGET: "JaxplanMujocoInit"})


def turned_on() -> bool:
    """False where ``JAXPLAN_NATIVE=0`` turns every native form off (``turned_off``)."""
    return os.environ.get("JAXPLAN_NATIVE", "1") != "0"


def mujoco_enabled() -> bool:
    """Whether traced code steps C MuJoCo through the FFI target on CPU (built, not turned off)."""
    return turned_on() and _load_mujoco()


MAX_ACTIONS, MAX_OFFSETS = 64, 49  # kMaxActions, kMaxOffsets in calvin_reverse.cc
MAX_MOVES = 64  # kMaxMoves in moves_forward.cc
# calvin_reverse_3d.cc: kMaxActions (one permute table of a vector's lanes, at least 8),
# kMaxOrientations, kMaxOffsets
MAX_ACTIONS_3D, MAX_ORIENTATIONS_3D = 8, 16


def supports(num_actions: int, kernel: tuple[int, int]) -> bool:
    """Whether the native kernel handles this many actions and this kernel size."""
    return num_actions <= MAX_ACTIONS and kernel[0] * kernel[1] <= MAX_OFFSETS


def supports_3d(num_actions: int, orientations: int, kernel: tuple[int, int]) -> bool:
    """Whether the native embodied (3D) kernel handles this problem size."""
    return num_actions <= MAX_ACTIONS_3D and orientations <= MAX_ORIENTATIONS_3D and kernel[0] * kernel[1] <= MAX_OFFSETS


def enabled() -> bool:
    """Whether traced code takes the native path on CPU (library built, not turned off)."""
    return turned_on() and _load()


@contextmanager
def turned_off():
    """``JAXPLAN_NATIVE=0`` while the block runs: what is traced inside takes the XLA forms
    (to time them against the native ones in one process)."""
    before = os.environ.get("JAXPLAN_NATIVE")
    os.environ["JAXPLAN_NATIVE"] = "0"
    try:
        yield
    finally:
        if before is None:
            del os.environ["JAXPLAN_NATIVE"]
        else:
            os.environ["JAXPLAN_NATIVE"] = before


def reverse_2d(Vs, reward, motion, coef, gV, accR, accG, accP, kernel: tuple[int, int], terminal: Optional[int],
               early=None):
    """Backpropagate through the backups whose inputs are ``Vs`` (L, H, W, B), last first,
    then through those whose inputs are ``early`` (L0, H, W, B), if given: the backups
    that ran before ``Vs``'s (one call instead of two saves the call's fixed cost, the
    gathers of the (A, H, W, B) maps into its lane blocks).

    ``reward`` and ``coef`` = gamma * A (zero for the terminal action) (A, H, W, B) and
    ``motion`` (A, D, Bm), zero rows for the terminal action, define each backup's Q, whose
    first argmax is recomputed from ``Vs``. Carry: ``gV`` (H, W, B), ``accR`` and ``accG``
    (A, H, W, B), ``accP`` (A, D, B); returns the new carry. The ``terminal`` action's
    accP row is left as it is (it has no successor, so no kernel).
    """
    if early is None:
        early = jnp.zeros((0,) + Vs.shape[1:], Vs.dtype)
    outs = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (gV, accR, accG, accP))
    call = jax.ffi.ffi_call(
        TARGET, outs, vmap_method="sequential", input_output_aliases={5: 0, 6: 1, 7: 2, 8: 3}
    )
    return call(
        early, Vs, reward, motion, coef, gV, accR, accG, accP,
        kh=int(kernel[0]), kw=int(kernel[1]), terminal=-1 if terminal is None else int(terminal),
    )


def reverse_3d(stored, coef, motion, gV, accR, accG, accP, kernel: tuple[int, int], terminal: Optional[int],
               early=None):
    """Backpropagate through the embodied backups whose stored inputs and choices are
    ``stored`` = (V, idx, N_sel), each (L, O, H, W, B) (idx int8: the first argmax of each
    backup's Q; N_sel: the N of that action), last first, then through ``early`` (the same
    triple for the backups that ran before, if given; ``native/calvin_reverse_3d.cc``).

    ``coef`` = gamma * A (zero for the terminal action) (A, O, H, W, B) and the shared
    ``motion`` (A, O, O', D), zero rows for the terminal action. Carry: ``gV``
    (O, H, W, B), ``accR`` and ``accG`` (A, O, H, W, B), ``accP`` (A, O, O', D, B), the
    motion-kernel cotangent per batch lane; returns the new carry.
    """
    if early is None:
        early = tuple(jnp.zeros((0,) + x.shape[1:], x.dtype) for x in stored)
    outs = tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in (gV, accR, accG, accP))
    call = jax.ffi.ffi_call(
        TARGET_3D, outs, vmap_method="sequential", input_output_aliases={8: 0, 9: 1, 10: 2, 11: 3}
    )
    return call(
        *early, *stored, coef, motion, gV, accR, accG, accP,
        kh=int(kernel[0]), kw=int(kernel[1]), terminal=-1 if terminal is None else int(terminal),
    )


def forward_3d(v0, reward, coef, motion, iterations: int, kernel: tuple[int, int], terminal: Optional[int],
               keep: Optional[tuple[int, int]] = None):
    """``iterations`` embodied backups from ``v0`` (O, H, W, B) (``native/calvin_forward_3d.cc``).

    ``reward`` and ``coef`` = gamma * A (A, O, H, W, B), the shared ``motion`` (A, O, O', D)
    with zero rows for the ``terminal`` action. Returns V after the backups and, with
    ``keep = (L0, L1)`` (L0 + L1 = iterations), the (V, idx, N_sel) of each backup (its
    input, its first argmax as int8, that action's N) as two triples of (L0, O, H, W, B)
    and (L1, O, H, W, B) arrays (the first L0 backups, then the others); else two empty
    triples.
    """
    L0, L1 = (0, 0) if keep is None else keep
    kept = lambda L: [jax.ShapeDtypeStruct((L,) + v0.shape, t) for t in (v0.dtype, jnp.int8, v0.dtype)]
    outs = [jax.ShapeDtypeStruct(v0.shape, v0.dtype)] + kept(L0) + kept(L1)
    call = jax.ffi.ffi_call(FORWARD_3D_TARGET, outs, vmap_method="sequential")
    out = call(v0, reward, coef, motion, iterations=np.int64(iterations), kh=np.int64(kernel[0]),
               kw=np.int64(kernel[1]), terminal=np.int64(-1 if terminal is None else terminal))
    return out[0], tuple(out[1:4]), tuple(out[4:7])


def moves_forward_2d(v0, reward, coef, legal, iterations: int, moves: tuple):
    """``iterations`` fixed-move backups from ``v0`` (H, W, B) (``native/moves_forward.cc``).

    ``reward`` and ``coef`` = gamma * availability are (A, H, W, B) or, when they do not
    vary over the map, (A, 1, 1, B); ``legal`` bool (A, H, W, B); ``moves[a]`` is
    (dr, dc) or None (no successor: Q_a = R_a). Returns V after the backups.
    """
    table = np.array([(0, 0, 0) if m is None else (1, int(m[0]), int(m[1])) for m in moves], np.int64).reshape(-1)
    call = jax.ffi.ffi_call(MOVES_TARGET, jax.ShapeDtypeStruct(v0.shape, v0.dtype), vmap_method="sequential")
    return call(v0, reward, coef, legal, iterations=np.int64(iterations), moves=table)


def maze3d_render(walls, frame, camera, palette, shading, width: int, height: int):
    """RGB-D frames of the 3D mazes (``native/maze3d_render.cc``): ``walls`` (..., n, n) bool,
    ``frame`` (..., 11) (px, py, cos theta, sin theta, target x, y, room_size, gap_size,
    wall_height, cam_height, box_size), ``camera`` (..., width + height) (x_u, then y_v);
    ``palette`` (P, 3) and ``shading`` (``envs.maze3d_render.SHADING``) are constants.
    Returns (rgb uint8 (..., height, width, 3), depth float32 (..., height, width))."""
    if not _load():
        raise RuntimeError("jaxplan: the native CPU kernels' library is not built (`python -m jaxplan.kernels.native`)")
    lead = frame.shape[:-1]
    outs = (jax.ShapeDtypeStruct(lead + (height, width, 3), jnp.uint8),
            jax.ShapeDtypeStruct(lead + (height, width), jnp.float32))
    call = jax.ffi.ffi_call(MAZE3D_RENDER_TARGET, outs, vmap_method="broadcast_all")
    return call(walls, frame, camera, palette=np.asarray(palette, np.float32).reshape(-1),
                shading=np.asarray(shading, np.float32))


def mujoco_step(model_address: int, state_bits, action, frame_skip: int, post_constraint: bool,
                field_ids: tuple[int, ...], field_shapes: tuple[tuple[int, ...], ...]):
    """``frame_skip`` C-MuJoCo steps of every environment (``native/mujoco_step.cc``):
    ``state_bits`` (..., 2 * nstate) uint32, ``action`` (..., nu) float32; returns the new
    state bits and the fields ``field_ids`` (float32, ``(...,) + field_shapes[k]``). The
    mjModel at ``model_address`` must stay alive while the compiled program may run."""
    if not _load_mujoco():
        raise RuntimeError("jaxplan: the native C-MuJoCo step is not built (`python -m jaxplan.kernels.native`)")
    lead = action.shape[:-1]
    outs = (jax.ShapeDtypeStruct(state_bits.shape, jnp.uint32),
            *(jax.ShapeDtypeStruct(lead + shape, jnp.float32) for shape in field_shapes))
    call = jax.ffi.ffi_call(MUJOCO_STEP_TARGET, outs, vmap_method="broadcast_all")
    return call(state_bits, action, model=np.int64(model_address), frame_skip=np.int64(frame_skip),
                post_constraint=np.int64(bool(post_constraint)), fields=np.asarray(field_ids, np.int64))


def mujoco_init(model_address: int, qpos, qvel, nstate: int, field_ids: tuple[int, ...],
                field_shapes: tuple[tuple[int, ...], ...]):
    """Gymnasium's reset of every environment (``mj_resetData``, qpos and qvel set,
    ``mj_forward``): ``qpos`` (..., nq), ``qvel`` (..., nv) float32; returns the state bits
    (..., 2 * nstate) and the fields as ``mujoco_step``."""
    if not _load_mujoco():
        raise RuntimeError("jaxplan: the native C-MuJoCo step is not built (`python -m jaxplan.kernels.native`)")
    lead = qpos.shape[:-1]
    outs = (jax.ShapeDtypeStruct(lead + (2 * nstate,), jnp.uint32),
            *(jax.ShapeDtypeStruct(lead + shape, jnp.float32) for shape in field_shapes))
    call = jax.ffi.ffi_call(MUJOCO_INIT_TARGET, outs, vmap_method="broadcast_all")
    return call(qpos, qvel, model=np.int64(model_address), fields=np.asarray(field_ids, np.int64))
