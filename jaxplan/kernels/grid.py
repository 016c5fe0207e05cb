"""Value iteration with local, translation-invariant transitions on a grid (CALVIN's backup).

2D (states = cells)::

    N_a(s)   = sum_d P(d | a) V(s + d)            (cross-correlation, zero padding)
    N_done   = 0                                   (terminal action: no successor)
    Q(a, s)  = R(a, s) + gamma * A(a, s) * N_a(s)
    V(s)     = max_a Q(a, s)

3D (states = orientation x cell): P has shape (A, O, O', kh, kw) and
N_a(o, s) = sum_{o', d} P(o', d | a, o) V(o', s + d).

Start: Q_0 = R, V_0 = max_a R (or a given V_0, e.g. a warm start); then K backups; the
function returns the V and Q of the last backup (V_0 and Q_0 = R for K = 0).

Entry points (all jit-compiled, all differentiable in reverse mode for an integer K):

- ``grid_value_iteration``: one problem, maps (A, H, W) / (A, O, H, W).
  ``jax.vmap`` of it runs the batched fast path (a ``custom_vmap`` rule moves the vmapped
  axis last), with or without the motion kernels / gamma batched.
- ``grid_value_iteration_batched``: maps with the batch LAST, (A, H, W, B) /
  (A, O, H, W, B) -- the layout that fills the vector lanes on CPU (the fastest call;
  under ``vmap`` the rule has to transpose inputs, outputs and stored values).
- ``plain_value_iteration`` / ``plain_value_iteration_batched``: the same backup with fixed
  one-hot moves (``moves[a] = (dr, dc)`` or ``None``; 3D: ``moves[a][o] = (o', dr, dc)`` or
  ``None``), i.e. N_a(s) = V(s + d_a), with optional hard legality masks
  (Q = -inf where not legal) and optional availability: the shortest-path oracle's and the
  "plain 9-move backup" case. It equals ``grid_value_iteration`` with one-hot kernels
  (``moves_to_motion``) and ``R = where(legal, R, -inf)``, at a ninth of the work.

Gradients (hand-written ``jax.custom_vjp`` over the whole K loop; see ``_engine``): the max
over actions is differentiated as the one-hot of the first maximising action (lowest
index on ties; a valid subgradient, deterministic; ``jnp.max`` would split ties evenly).
Gradients flow to motion, available, reward, gamma and v0. ``memory="store"`` keeps the K
value maps for the backward pass, ``memory="recompute"`` keeps about sqrt(K) of them and
recomputes the rest; both give identical numbers. ``iterations=None`` (fixed point, a
``lax.while_loop``) is forward only, and forward-mode differentiation (``jax.jvp``) is not
supported (``custom_vjp``). NaNs are not propagated reliably through the max.
"""

from __future__ import annotations

from functools import partial
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap

from jaxplan.kernels import _engine
from jaxplan.kernels._engine import MEMORY_STRATEGIES, Params, Spec

# The 9 grid actions (docs/reference.md#planners): 8 moves as (drow, dcol), then done.
GRID_MOVES: tuple = ((1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), None)


# --------------------------------------------------------------------------- reference form


def grid_backup(
    V: jax.Array,
    motion: jax.Array,
    available: jax.Array,
    reward: jax.Array,
    gamma: float | jax.Array,
    terminal_action: int | None,
) -> tuple[jax.Array, jax.Array]:
    """One backup in the plain (slow, simple) form: returns (max_a Q, Q).

    Q = R + gamma * A * N(V) with N_done = 0; V (H, W) with motion (A, kh, kw), or
    V (O, H, W) with motion (A, O, O', kh, kw).
    """
    kh, kw = motion.shape[-2:]
    ph, pw = kh // 2, kw // 2
    H, W = V.shape[-2:]
    Vp = jnp.pad(V, [(0, 0)] * (V.ndim - 2) + [(ph, ph), (pw, pw)])
    N = 0.0
    for i in range(kh):
        for j in range(kw):
            window = Vp[..., i : i + H, j : j + W]
            if V.ndim == 2:
                N = N + motion[:, i, j, None, None] * window[None]
            else:
                N = N + jnp.einsum("aop,phw->aohw", motion[..., i, j], window)
    if terminal_action is not None:
        N = N.at[terminal_action].set(0.0)
    Q = reward + gamma * available * N
    return Q.max(axis=0), Q


def moves_to_motion(moves: Sequence, kernel_size: int = 3) -> jax.Array:
    """One-hot motion kernels of fixed moves: (A, k, k) in 2D, (A, O, O, k, k) in 3D."""
    c = kernel_size // 2
    norm = _normalise_moves(moves)
    A, O = len(norm), len(norm[0])
    out = np.zeros((A, O, O, kernel_size, kernel_size), np.float32)
    for a, row in enumerate(norm):
        for o, entry in enumerate(row):
            if entry is not None:
                o2, dr, dc = entry
                out[a, o, o2, c + dr, c + dc] = 1.0
    return jnp.asarray(out[:, 0, 0] if _is_2d_moves(moves) else out)


# --------------------------------------------------------------------------- layout helpers
# The engine layout (see _engine): maps (A, O, H, W, B), V (O, H, W, B), motion
# (A, O, O', D, B), gamma (B,), with O = O' = 1 in 2D and B = 1 for one problem. An
# argument is given without a batch axis ("none"), with it first ("first", inside vmap
# rules) or last ("last", the batched entry points).


def _core(name: str, u: tuple[int, ...], is3d: bool) -> tuple[int, ...]:
    """Engine shape (without the batch axis) of an argument of unbatched shape ``u``."""
    u = tuple(u)
    if name in ("available", "reward", "legal"):
        return u if is3d else (u[0], 1) + u[1:]
    if name == "v0":
        return u if is3d else (1,) + u
    if name == "motion":
        return u[:3] + (u[3] * u[4],) if is3d else (u[0], 1, 1, u[1] * u[2])
    return ()  # gamma


def _to_canonical(name: str, x: jax.Array, is3d: bool, where: str) -> jax.Array:
    if where == "none":
        return x.reshape(_core(name, x.shape, is3d) + (1,))
    if where == "first":
        x = jnp.moveaxis(x, 0, -1)
    return x.reshape(_core(name, x.shape[:-1], is3d) + (x.shape[-1],))


def _from_canonical(c: jax.Array, u: tuple[int, ...], where: str) -> jax.Array:
    """Inverse of ``_to_canonical`` for an array whose unbatched shape is ``u``."""
    if where == "none":
        return c.reshape(u)
    B = c.shape[-1]
    if where == "first":
        return jnp.moveaxis(c, -1, 0).reshape((B,) + tuple(u))
    return c.reshape(tuple(u) + (B,))


def _is_move(entry) -> bool:
    return entry is not None and len(entry) == 2 and all(isinstance(v, (int, np.integer)) for v in entry)


def _is_2d_moves(moves: Sequence) -> bool:
    return all(e is None or _is_move(e) for e in moves)


def _normalise_moves(moves: Sequence) -> tuple:
    """moves -> moves[a][o] = (o', dr, dc) or None (2D moves get O = 1)."""
    if _is_2d_moves(moves):
        return tuple((None if e is None else (0, int(e[0]), int(e[1])),) for e in moves)
    rows = [e for e in moves if e is not None]
    O = len(rows[0])
    out = []
    for entry in moves:
        entry = (None,) * O if entry is None else entry
        if len(entry) != O:
            raise ValueError("moves: every action needs one entry per orientation")
        row = []
        for e in entry:
            if e is not None and not (0 <= int(e[0]) < O):
                raise ValueError(f"moves: orientation {e[0]} out of range for {O} orientations")
            row.append(None if e is None else (int(e[0]), int(e[1]), int(e[2])))
        out.append(tuple(row))
    return tuple(out)


# --------------------------------------------------------------------------- problem setup


def _check(iterations, memory):
    if iterations is not None and (not isinstance(iterations, int) or iterations < 0):
        raise ValueError(f"iterations must be an int >= 0 or None, got {iterations!r}")
    if memory not in MEMORY_STRATEGIES:
        raise ValueError(f"memory must be one of {MEMORY_STRATEGIES}, got {memory!r}")


class _Problem:
    """One static configuration: canonicalises arguments and calls the engine.

    ``names`` are the array arguments present, in call order (a subset of motion,
    available, reward, gamma, legal, v0).
    """

    def __init__(self, kind, names, is3d, iterations, memory, terminal, moves):
        self.kind, self.names, self.is3d = kind, tuple(names), is3d
        self.iterations, self.memory, self.terminal, self.moves = iterations, memory, terminal, moves

    def canonical(self, arrays, wheres, per_sample_grads=False):
        args = {n: _to_canonical(n, x, self.is3d, w) for n, x, w in zip(self.names, arrays, wheres)}
        batch = max(x.shape[-1] for x in args.values())
        if per_sample_grads:  # every cotangent keeps the batch axis
            for n in ("available", "reward", "gamma", "v0"):
                if n in args and args[n].shape[-1] != batch:
                    args[n] = jnp.broadcast_to(args[n], args[n].shape[:-1] + (batch,))
        spec = self._spec(args, batch, per_sample_grads)
        prm = Params(
            motion=args.get("motion"), available=args.get("available"), reward=args["reward"],
            gamma=args["gamma"], legal=args.get("legal"),
        )
        return spec, prm, args.get("v0")

    def _spec(self, args, batch, per_sample_grads) -> Spec:
        maps = [args[n].shape for n in ("available", "reward", "legal", "v0") if n in args]
        O_maps, H, W, _ = jnp.broadcast_shapes(*[s[-4:] for s in maps])
        if self.kind == "dense":
            A, O, P, D = args["motion"].shape[:4]
            k = int(round(D**0.5))
            kernel = (k, k)
        else:
            A, O = len(self.moves), len(self.moves[0])
            P = O
            entries = [e for row in self.moves for e in row if e is not None]
            rmax = max([abs(e[1]) for e in entries], default=0)
            cmax = max([abs(e[2]) for e in entries], default=0)
            kernel = (2 * rmax + 1, 2 * cmax + 1)
        if O_maps not in (1, O) or P != O:
            raise ValueError(f"orientation axes do not match: maps {O_maps}, kernels {O} -> {P}")
        return Spec(
            kind=self.kind, num_actions=A, orientations=O, sources=P, height=H, width=W,
            batch=batch, kernel=kernel, terminal=self.terminal, moves=self.moves,
            per_sample_grads=per_sample_grads,
        )

    def outputs(self, spec, V, Q, where):
        uV = (spec.orientations, spec.height, spec.width) if self.is3d else (spec.height, spec.width)
        return _from_canonical(V, uV, where), _from_canonical(Q, (spec.num_actions,) + uV, where)

    def run(self, arrays, wheres, out_where, differentiable=True):
        """(V, Q); ``differentiable``: through the engine's custom_vjp (else forward only)."""
        spec, prm, v0 = self.canonical(arrays, wheres)
        if self.iterations is None:
            V, Q = _engine.fixed_point(prm, v0, spec)
        elif differentiable:
            V, Q = _engine.make_loop(spec, self.iterations, self.memory)(prm, v0)
        else:
            (V, Q), _ = _engine.forward(prm, v0, spec, self.iterations, self.memory, residuals=False)
        return self.outputs(spec, V, Q, out_where)

    def run_fwd(self, arrays, wheres, out_where):
        spec, prm, v0 = self.canonical(arrays, wheres)
        (V, Q), residuals = _engine.forward(prm, v0, spec, self.iterations, self.memory)
        return self.outputs(spec, V, Q, out_where), residuals

    def run_bwd(self, arrays, wheres, residuals, cotangents, ct_where):
        """Cotangents of ``arrays``: per example (batch first) when ``ct_where == "first"``."""
        per_sample = ct_where == "first"
        spec, prm, v0 = self.canonical(arrays, wheres, per_sample_grads=per_sample)
        gV = _to_canonical("v0", cotangents[0], self.is3d, ct_where)
        gQ = _to_canonical("reward", cotangents[1], self.is3d, ct_where)
        grads, dv0 = _engine.backward(prm, v0, spec, self.iterations, self.memory, residuals, (gV, gQ))
        by_name = {"motion": grads.motion, "available": grads.available, "reward": grads.reward,
                   "gamma": grads.gamma, "v0": dv0, "legal": None}
        out = []
        for n, x, w in zip(self.names, arrays, wheres):
            u = x.shape if w == "none" else x.shape[1:]
            c = by_name[n]
            out.append(None if c is None else _from_canonical(c, u, ct_where))
        return tuple(out)


def _squeeze_last(tree):
    return jax.tree.map(lambda r: r[..., 0], tree)


def _unbatched_function(problem: _Problem):
    """f(*arrays) -> (V, Q) for one problem, with vmap rules onto the batched engine.

    custom_vjp(custom_vmap(primal)) with custom_vmap'd fwd and bwd (the composition JAX
    supports for both reverse mode and vmap). The residuals of one problem are the engine's
    with the size-1 batch axis dropped; under vmap the batch axis goes first.
    """
    n = len(problem.names)
    unbatched = ("none",) * n

    def wheres_of(in_batched):
        return tuple("first" if b else "none" for b in in_batched)

    @custom_vmap
    def primal(*arrays):
        return problem.run(arrays, unbatched, "none", differentiable=False)

    @primal.def_vmap
    def primal_rule(axis_size, in_batched, *arrays):
        return problem.run(arrays, wheres_of(in_batched), "first", differentiable=False), (True, True)

    if problem.iterations is None:
        return primal

    @custom_vmap
    def fwd(*arrays):
        out, residuals = problem.run_fwd(arrays, unbatched, "none")
        return out, _squeeze_last(residuals)

    @fwd.def_vmap
    def fwd_rule(axis_size, in_batched, *arrays):
        out, residuals = problem.run_fwd(arrays, wheres_of(in_batched), "first")
        residuals = jax.tree.map(lambda r: jnp.moveaxis(r, -1, 0), residuals)
        return (out, residuals), ((True, True), jax.tree.map(lambda _: True, residuals))

    @custom_vmap
    def bwd(arrays, residuals, cotangents):
        residuals = jax.tree.map(lambda r: r[..., None], residuals)
        return problem.run_bwd(arrays, unbatched, residuals, cotangents, "none")

    @bwd.def_vmap
    def bwd_rule(axis_size, in_batched, arrays, residuals, cotangents):
        arrays_b, res_b, ct_b = in_batched

        def batch_last(r, b):
            return jnp.moveaxis(r, 0, -1) if b else jnp.broadcast_to(r[..., None], r.shape + (axis_size,))

        residuals = jax.tree.map(batch_last, residuals, res_b)
        cotangents = tuple(
            c if b else jnp.broadcast_to(c[None], (axis_size,) + c.shape) for c, b in zip(cotangents, ct_b)
        )
        grads = problem.run_bwd(arrays, wheres_of(arrays_b), residuals, cotangents, "first")
        return grads, tuple(None if g is None else True for g in grads)

    @jax.custom_vjp
    def f(*arrays):
        return primal(*arrays)

    def f_fwd(*arrays):
        out, residuals = fwd(*arrays)
        return out, (arrays, residuals)

    def f_bwd(saved, cotangents):
        arrays, residuals = saved
        return bwd(arrays, residuals, tuple(cotangents))

    f.defvjp(f_fwd, f_bwd)
    return f


# --------------------------------------------------------------------------- public API


def _present_arrays(optional: tuple[str, ...], **given) -> tuple[list[jax.Array], list[str]]:
    """(arrays, names) of the array arguments given, in call order, less the ``optional``
    ones given as None: the reward floating (integers become float32), ``legal`` bool,
    the others in the reward's dtype."""
    reward = jnp.asarray(given["reward"])
    if not jnp.issubdtype(reward.dtype, jnp.floating):
        reward = reward.astype(jnp.float32)
    arrays, names = [], []
    for name, x in given.items():
        if x is None and name in optional:
            continue
        dtype = bool if name == "legal" else reward.dtype
        arrays.append(reward if name == "reward" else jnp.asarray(x, dtype))
        names.append(name)
    return arrays, names


def _solve(problem: _Problem, arrays: list[jax.Array], batched: bool) -> tuple[jax.Array, jax.Array]:
    """(V, Q) of a problem set up by ``_dense_problem`` / ``_plain_problem``. Batched: the
    maps carry the batch last; a scalar gamma and shared motion kernels carry none."""
    if not batched:
        return _unbatched_function(problem)(*arrays)
    shared_rank = {"gamma": 0, "motion": 5 if problem.is3d else 3}
    wheres = ["none" if x.ndim == shared_rank.get(n) else "last" for n, x in zip(problem.names, arrays)]
    return problem.run(arrays, wheres, "last")


def _dense_problem(motion, available, reward, gamma, iterations, terminal_action, v0, memory, batched):
    """The checked ``_Problem`` of a ``grid_value_iteration[_batched]`` call, and its arrays."""
    _check(iterations, memory)
    arrays, names = _present_arrays(("v0",), motion=motion, available=available, reward=reward, gamma=gamma, v0=v0)
    is3d = arrays[2].ndim == 4 + batched
    _validate_dense(arrays, names, is3d, batched)
    terminal = _terminal_index(terminal_action, arrays[2].shape[0])
    return _Problem("dense", names, is3d, iterations, memory, terminal, None), arrays


def _terminal_index(terminal_action, num_actions):
    if terminal_action is None:
        return None
    if not -num_actions <= terminal_action < num_actions:
        raise ValueError(f"terminal_action {terminal_action} out of range for {num_actions} actions")
    return terminal_action % num_actions


@partial(jax.jit, static_argnames=("iterations", "terminal_action", "memory"))
def grid_value_iteration(
    motion: jax.Array,
    available: jax.Array,
    reward: jax.Array,
    gamma: float | jax.Array,
    iterations: int | None,
    terminal_action: int | None = -1,
    v0: jax.Array | None = None,
    memory: str = "store",
) -> tuple[jax.Array, jax.Array]:
    """K grid backups (see the module docstring for the equations).

    Args:
      motion: (A, kh, kw) motion kernels P(d | a) (2D), or (A, O, O', kh, kw) (3D);
        kh, kw odd (3x3 and 5x5 are the tested sizes).
      available: (A, H, W) or (A, O, H, W) action availability A(s, a) in [0, 1].
      reward: same shape as ``available``, R(s, a).
      gamma: discount factor.
      iterations: K backups (static). ``None`` iterates to a fixed point with a
        ``lax.while_loop`` (at most O*H*W backups; not reverse-differentiable).
      terminal_action: index of the terminal ("done") action, or None.
      v0: optional initial V of shape (H, W) / (O, H, W); default max_a R.
      memory: "store" or "recompute" (backward-pass memory; same numbers).
    Returns:
      (V, Q): V of shape (H, W) / (O, H, W), Q of the shape of ``reward``.
    """
    problem, arrays = _dense_problem(motion, available, reward, gamma, iterations, terminal_action, v0, memory, False)
    return _solve(problem, arrays, batched=False)


@partial(jax.jit, static_argnames=("iterations", "terminal_action", "memory"))
def grid_value_iteration_batched(
    motion: jax.Array,
    available: jax.Array,
    reward: jax.Array,
    gamma: float | jax.Array,
    iterations: int | None,
    terminal_action: int | None = -1,
    v0: jax.Array | None = None,
    memory: str = "store",
) -> tuple[jax.Array, jax.Array]:
    """``grid_value_iteration`` for a batch, batch axis LAST (the fast CPU layout).

    Args:
      motion: shared (A, kh, kw) / (A, O, O', kh, kw), or per sample with a trailing B.
      available, reward: (A, H, W, B) / (A, O, H, W, B).
      gamma: scalar or (B,).
      v0: optional (H, W, B) / (O, H, W, B).
      (iterations, terminal_action, memory as in ``grid_value_iteration``.)
    Returns:
      (V, Q): (H, W, B) / (O, H, W, B) and the shape of ``reward``.
    """
    problem, arrays = _dense_problem(motion, available, reward, gamma, iterations, terminal_action, v0, memory, True)
    return _solve(problem, arrays, batched=True)


def _validate_dense(arrays, names, is3d, batched):
    motion, available, reward = arrays[0], arrays[1], arrays[2]
    rank = (4 if is3d else 3) + batched
    if reward.ndim != rank or available.shape != reward.shape:
        raise ValueError(
            f"available and reward must have the same shape of rank {rank}, got "
            f"{available.shape} and {reward.shape}"
        )
    mrank = 5 if is3d else 3
    if motion.ndim not in (mrank, mrank + batched):
        raise ValueError(f"motion must have rank {mrank}{' or ' + str(mrank + 1) if batched else ''}, got {motion.shape}")
    kh, kw = motion.shape[mrank - 2 : mrank]
    if kh % 2 == 0 or kw % 2 == 0 or kh != kw:
        raise ValueError(f"motion kernels must be square with odd size, got {kh}x{kw}")
    if motion.shape[0] != reward.shape[0]:
        raise ValueError(f"motion has {motion.shape[0]} actions, reward {reward.shape[0]}")
    if is3d and (motion.shape[1] != reward.shape[1] or motion.shape[2] != reward.shape[1]):
        raise ValueError(f"3D motion {motion.shape} does not match maps {reward.shape}")


def _plain_problem(moves, available, reward, gamma, iterations, legal, v0, memory, batched):
    """The checked ``_Problem`` of a ``plain_value_iteration[_batched]`` call, and its arrays."""
    _check(iterations, memory)
    arrays, names = _present_arrays(
        ("available", "legal", "v0"), reward=reward, gamma=gamma, available=available, legal=legal, v0=v0
    )
    is3d = not _is_2d_moves(moves)
    norm = _normalise_moves(moves)
    rank = (4 if is3d else 3) + batched
    for n, x in zip(names, arrays):
        want = {"v0": rank - 1, "gamma": None}.get(n, rank)
        if want is not None and x.ndim != want:
            raise ValueError(f"{n} must have rank {want} (broadcastable), got shape {x.shape}")
    if arrays[0].shape[0] != len(norm):
        raise ValueError(f"reward has {arrays[0].shape[0]} actions, moves {len(norm)}")
    return _Problem("moves", names, is3d, iterations, memory, None, norm), arrays


@partial(jax.jit, static_argnames=("moves", "iterations", "memory"))
def plain_value_iteration(
    moves: tuple,
    available: Optional[jax.Array],
    reward: jax.Array,
    gamma: float | jax.Array,
    iterations: int | None,
    legal: Optional[jax.Array] = None,
    v0: Optional[jax.Array] = None,
    memory: str = "store",
) -> tuple[jax.Array, jax.Array]:
    """K backups with fixed one-hot moves (the plain 9-move backup)::

        Q(a, s) = R(a, s) + gamma * A(a, s) * V(s + d_a)   where legal(a, s), else -inf
        V(s)    = max_a Q(a, s)

    (3D: Q(a, o, s) = R + gamma * A * V(o'(a, o), s + d(a, o)).) V outside the map is 0;
    a move given as ``None`` has no successor (N = 0, like a terminal action).

    Args:
      moves: static tuple; 2D ``moves[a] = (dr, dc)`` or None (e.g. ``GRID_MOVES``); 3D
        ``moves[a][o] = (o', dr, dc)`` or None.
      available: None (= 1) or broadcastable to (A, H, W) / (A, O, H, W).
      reward: broadcastable to (A, H, W) / (A, O, H, W) (e.g. (A, 1, 1) move costs).
      gamma: discount factor.
      iterations: K (static) or None (fixed point, forward only).
      legal: optional bool mask broadcastable like ``reward``: illegal actions are
        excluded from the max (Q = -inf).
      v0: optional initial V (H, W) / (O, H, W); default max_a Q_0 (Q_0 = masked R).
      memory: "store" or "recompute".
    Returns:
      (V, Q) of shapes (H, W) / (O, H, W) and (A, H, W) / (A, O, H, W).
    """
    problem, arrays = _plain_problem(moves, available, reward, gamma, iterations, legal, v0, memory, False)
    return _solve(problem, arrays, batched=False)


@partial(jax.jit, static_argnames=("moves", "iterations", "memory"))
def plain_value_iteration_batched(
    moves: tuple,
    available: Optional[jax.Array],
    reward: jax.Array,
    gamma: float | jax.Array,
    iterations: int | None,
    legal: Optional[jax.Array] = None,
    v0: Optional[jax.Array] = None,
    memory: str = "store",
) -> tuple[jax.Array, jax.Array]:
    """``plain_value_iteration`` with a trailing batch axis on the maps (size B or 1),
    gamma scalar or (B,), v0 (H, W, B) / (O, H, W, B)."""
    problem, arrays = _plain_problem(moves, available, reward, gamma, iterations, legal, v0, memory, True)
    return _solve(problem, arrays, batched=True)
