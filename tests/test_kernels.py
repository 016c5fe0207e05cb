"""Value-iteration kernels against plain references written here (NumPy loops, jnp with
explicit padding), hand-written gradients against autodiff of the plain reference, and the
fast forms (batched, vmapped, plain moves, both memory strategies) against the plain ones.
"""

from __future__ import annotations

import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from jaxplan.kernels import (
    GRID_MOVES,
    grid_value_iteration,
    grid_value_iteration_batched,
    moves_to_motion,
    plain_value_iteration,
    plain_value_iteration_batched,
    value_iteration,
)

GAMMA = 0.9
RTOL, ATOL = 2e-5, 2e-5  # float32 kernels against float32 references
GRAD_RTOL, GRAD_ATOL = 1e-4, 1e-4


# --------------------------------------------------------------------------- references


def ref_neighbours(V, motion):
    """N_a = cross-correlation of V with the kernels, zero padding (explicit pad + slices)."""
    kh, kw = motion.shape[-2:]
    ph, pw = kh // 2, kw // 2
    H, W = V.shape[-2:]
    if V.ndim == 2:
        Vp = jnp.pad(V, ((ph, ph), (pw, pw)))
        return sum(motion[:, i, j, None, None] * Vp[None, i : i + H, j : j + W] for i in range(kh) for j in range(kw))
    Vp = jnp.pad(V, ((0, 0), (ph, ph), (pw, pw)))
    return sum(
        jnp.einsum("aop,phw->aohw", motion[..., i, j], Vp[:, i : i + H, j : j + W])
        for i in range(kh)
        for j in range(kw)
    )


def first_max(Q):
    """max over axis 0 whose gradient is the one-hot of the first maximiser (the kernels')."""
    idx = jax.lax.stop_gradient(jnp.argmax(Q, axis=0))
    return jnp.take_along_axis(Q, idx[None], axis=0)[0]


def _ref_vi(motion, available, reward, gamma, K, terminal=-1, v0=None, vmax=first_max):
    """K backups Q = R + gamma * A * N(V) (N_terminal = 0), V = max_a Q; V_0 = max_a R."""
    V = vmax(reward) if v0 is None else v0
    Q = reward
    for _ in range(K):
        N = ref_neighbours(V, motion)
        if terminal is not None:
            N = N.at[terminal].set(0.0)
        Q = reward + gamma * available * N
        V = vmax(Q)
    return V, Q


ref_vi = jax.jit(_ref_vi, static_argnames=("K", "terminal", "vmax"))


def numpy_loops_vi(motion, available, reward, gamma, K, terminal):
    """The same, as plain loops over actions, orientations and cells (float64)."""
    motion, available, reward = (np.asarray(x, np.float64) for x in (motion, available, reward))
    is3d = reward.ndim == 4
    if not is3d:
        motion, available, reward = motion[:, None, None], available[:, None], reward[:, None]
    A, O, H, W = reward.shape
    kh, kw = motion.shape[-2:]
    V = reward.max(axis=0)
    Q = reward.copy()
    for _ in range(K):
        Q = np.empty_like(reward)
        for a in range(A):
            for o in range(O):
                for r in range(H):
                    for c in range(W):
                        n = 0.0
                        if a != terminal % A:
                            for p in range(O):
                                for i in range(kh):
                                    for j in range(kw):
                                        rr, cc = r + i - kh // 2, c + j - kw // 2
                                        if 0 <= rr < H and 0 <= cc < W:
                                            n += motion[a, o, p, i, j] * V[p, rr, cc]
                        Q[a, o, r, c] = reward[a, o, r, c] + gamma * available[a, o, r, c] * n
        V = Q.max(axis=0)
    return (V, Q) if is3d else (V[0], Q[:, 0])


def problem(seed, A=9, H=6, W=7, O=None, k=3, batch=None, dtype=np.float32):
    """Random CALVIN-like inputs: softmax kernels, availabilities in (0, 1), rewards."""
    rng = np.random.default_rng(seed)
    lead = () if batch is None else (batch,)
    if O is None:
        motion = rng.normal(size=(A, k * k)) * 2
        motion = np.exp(motion) / np.exp(motion).sum(-1, keepdims=True)
        motion = motion.reshape(A, k, k)
        maps = (A, H, W)
    else:
        motion = rng.normal(size=(A, O, O * k * k)) * 2
        motion = np.exp(motion) / np.exp(motion).sum(-1, keepdims=True)
        motion = motion.reshape(A, O, O, k, k)
        maps = (A, O, H, W)
    available = rng.uniform(0.05, 1.0, size=lead + maps)
    reward = rng.normal(size=lead + maps)
    return tuple(jnp.asarray(x, dtype) for x in (motion, available, reward))


def loss_of(out, weights):
    """A small scalar loss on both outputs (Q read at a few cells, V squared)."""
    V, Q = out
    return jnp.sum(Q * weights) + 0.1 * jnp.sum(V**2)


def close(a, b, rtol=RTOL, atol=ATOL):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol)


# --------------------------------------------------------------------------- tabular VI


def numpy_tabular(P, R, gamma, K):
    V = np.zeros(P.shape[-1])
    for _ in range(K):
        Q = R + gamma * np.einsum("sat,t->sa", P, V)
        V = Q.max(axis=1)
    return V, Q


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 6), st.integers(1, 4), st.integers(1, 12))
def test_value_iteration_matches_numpy_loop(seed, S, A, K):
    rng = np.random.default_rng(seed)
    P = rng.uniform(size=(S, A, S))
    P /= P.sum(-1, keepdims=True)
    R = rng.normal(size=(S, A))
    V, Q = value_iteration(jnp.asarray(P, jnp.float32), jnp.asarray(R, jnp.float32), 0.95, K)
    Vn, Qn = numpy_tabular(P, R, 0.95, K)
    close(V, Vn, 1e-5, 1e-5)
    close(Q, Qn, 1e-5, 1e-5)


def test_value_iteration_fixed_point_is_the_shortest_path():
    """A chain 0 -> 1 -> ... -> S-1 (absorbing, reward 0), reward -1 per move, gamma 1."""
    S = 6
    P = np.zeros((S, 2, S))
    for s in range(S):
        P[s, 0, min(s + 1, S - 1)] = 1.0  # move right
        P[s, 1, s] = 1.0  # stay
    R = np.full((S, 2), -1.0)
    R[S - 1] = 0.0
    R[:, 1] = np.where(np.arange(S) == S - 1, 0.0, -10.0)
    V, _ = value_iteration(jnp.asarray(P, jnp.float32), jnp.asarray(R, jnp.float32), 1.0, None)
    np.testing.assert_array_equal(np.asarray(V), -(S - 1 - np.arange(S)).astype(np.float32))


# --------------------------------------------------------------------------- forward values


def test_jnp_reference_matches_numpy_loops():
    """The jnp reference used below is itself checked against loops over cells."""
    for O, k in [(None, 3), (None, 5), (2, 3)]:
        motion, available, reward = problem(1, A=3, H=5, W=6, O=O, k=k)
        V, Q = ref_vi(motion, available, reward, GAMMA, 3, terminal=2)
        Vn, Qn = numpy_loops_vi(motion, available, reward, GAMMA, 3, terminal=2)
        close(V, Vn)
        close(Q, Qn)


@pytest.mark.parametrize("O,k,K", [(None, 3, 0), (None, 3, 1), (None, 3, 4), (None, 5, 3), (3, 3, 3), (2, 5, 2)])
def test_grid_value_iteration_matches_reference(O, k, K):
    motion, available, reward = problem(2, A=4, O=O, k=k)
    V, Q = grid_value_iteration(motion, available, reward, GAMMA, K, terminal_action=3)
    Vr, Qr = ref_vi(motion, available, reward, GAMMA, K, terminal=3)
    close(V, Vr)
    close(Q, Qr)


def test_no_terminal_action_and_warm_start():
    motion, available, reward = problem(3, A=4)
    v0 = jnp.asarray(np.random.default_rng(0).normal(size=reward.shape[1:]), jnp.float32)
    V, Q = grid_value_iteration(motion, available, reward, GAMMA, 3, terminal_action=None, v0=v0)
    Vr, Qr = ref_vi(motion, available, reward, GAMMA, 3, terminal=None, v0=v0)
    close(V, Vr)
    close(Q, Qr)


@pytest.mark.parametrize("O", [None, pytest.param(2, marks=pytest.mark.slow)])
def test_batched_and_vmapped_forms_match_single_problems(O):
    B = 3
    motion, available, reward = problem(4, A=5, O=O, batch=B)
    singles = [ref_vi(motion, available[b], reward[b], GAMMA, 4) for b in range(B)]
    Vs = np.stack([np.asarray(s[0]) for s in singles])
    Qs = np.stack([np.asarray(s[1]) for s in singles])
    V, Q = jax.vmap(lambda a, r: grid_value_iteration(motion, a, r, GAMMA, 4))(available, reward)
    close(V, Vs)
    close(Q, Qs)
    Vb, Qb = grid_value_iteration_batched(
        motion, jnp.moveaxis(available, 0, -1), jnp.moveaxis(reward, 0, -1), GAMMA, 4
    )
    close(jnp.moveaxis(Vb, -1, 0), Vs)
    close(jnp.moveaxis(Qb, -1, 0), Qs)


@pytest.mark.slow
def test_batched_per_sample_motion_and_gamma():
    B = 3
    rng = np.random.default_rng(5)
    motions = jnp.stack([problem(10 + b, A=5)[0] for b in range(B)])
    _, available, reward = problem(5, A=5, batch=B)
    gammas = jnp.asarray(rng.uniform(0.5, 1.0, size=B), jnp.float32)
    Vb, Qb = grid_value_iteration_batched(
        jnp.moveaxis(motions, 0, -1), jnp.moveaxis(available, 0, -1), jnp.moveaxis(reward, 0, -1), gammas, 3
    )
    Vv, Qv = jax.vmap(lambda m, a, r, g: grid_value_iteration(m, a, r, g, 3))(motions, available, reward, gammas)
    for b in range(B):
        Vr, Qr = ref_vi(motions[b], available[b], reward[b], gammas[b], 3)
        close(Vb[..., b], Vr)
        close(Qb[..., b], Qr)
        close(Vv[b], Vr)
        close(Qv[b], Qr)


# --------------------------------------------------------------------------- gradients


def _grads(fn, motion, available, reward, gamma, weights):
    grad = jax.grad(lambda m, a, r, g: loss_of(fn(m, a, r, g), weights), argnums=(0, 1, 2, 3))
    return jax.jit(grad)(motion, available, reward, gamma)


def jnp_max(Q):
    return Q.max(axis=0)


@pytest.mark.parametrize("O,k,A,vmaxes", [(None, 3, 5, (first_max, jnp_max)), pytest.param(None, 5, 3, (first_max,), marks=pytest.mark.slow),
                                            pytest.param(2, 3, 3, (first_max,), marks=pytest.mark.slow),
                                            pytest.param(8, 3, 5, (first_max,), marks=pytest.mark.slow)])  # the native embodied passes' shape
def test_custom_gradients_equal_autodiff_of_reference(O, k, A, vmaxes):
    motion, available, reward = problem(6, A=A, H=5, W=6, O=O, k=k)
    weights = jnp.asarray(np.random.default_rng(1).normal(size=reward.shape), jnp.float32)
    gamma = jnp.float32(GAMMA)
    K = 4
    g_kernel = _grads(lambda *a: grid_value_iteration(*a, K, terminal_action=A - 1), motion, available, reward, gamma, weights)
    # random inputs have no ties: the reference with jnp.max's own gradient agrees too
    for vmax in vmaxes:
        g_ref = _grads(lambda *a: ref_vi(*a, K, terminal=A - 1, vmax=vmax), motion, available, reward, gamma, weights)
        for gk, gr in zip(g_kernel, g_ref):
            close(gk, gr, GRAD_RTOL, GRAD_ATOL)
            assert np.abs(np.asarray(gk)).max() > 0


@pytest.mark.slow
def test_gradient_of_v0():
    motion, available, reward = problem(7, A=4)
    v0 = jnp.asarray(np.random.default_rng(2).normal(size=reward.shape[1:]), jnp.float32)
    weights = jnp.ones(reward.shape, jnp.float32)
    f = lambda v, fn: loss_of(fn(v), weights)
    g = jax.grad(f)(v0, lambda v: grid_value_iteration(motion, available, reward, GAMMA, 4, v0=v))
    gr = jax.grad(f)(v0, lambda v: ref_vi(motion, available, reward, GAMMA, 4, v0=v))
    close(g, gr, GRAD_RTOL, GRAD_ATOL)
    assert np.abs(np.asarray(g)).max() > 0


def tied_problem():
    """Actions 1 and 2 identical (kernels, availability, reward) and action 3 a copy of 0
    on half of the map: exact ties in every backup and in V_0 = max_a R."""
    motion, available, reward = problem(8, A=5, H=5, W=6)
    motion = motion.at[2].set(motion[1])
    available = available.at[2].set(available[1])
    reward = reward.at[2].set(reward[1]).at[1].add(1.0).at[2].add(1.0)  # make 1/2 often win
    reward = reward.at[3, :, :3].set(reward[0, :, :3])
    motion = motion.at[3].set(motion[0])
    available = available.at[3, :, :3].set(available[0, :, :3])
    return motion, available, reward


@pytest.mark.slow
def test_ties_take_the_first_maximising_action():
    motion, available, reward = tied_problem()
    weights = jnp.asarray(np.random.default_rng(3).normal(size=reward.shape), jnp.float32)
    gamma = jnp.float32(GAMMA)
    K = 3
    V, Q = grid_value_iteration(motion, available, reward, gamma, K, terminal_action=4)
    assert np.sum(np.asarray(Q[1] == Q[2]) & np.asarray(Q[1] == V)) > 5  # ties do occur
    g_kernel = _grads(lambda *a: grid_value_iteration(*a, K, terminal_action=4), motion, available, reward, gamma, weights)
    g_first = _grads(lambda *a: ref_vi(*a, K, terminal=4, vmax=first_max), motion, available, reward, gamma, weights)
    for gk, gr in zip(g_kernel, g_first):
        close(gk, gr, GRAD_RTOL, GRAD_ATOL)
    # the tie convention differs from jnp.max's (which splits the gradient between ties)
    g_split = _grads(lambda *a: ref_vi(*a, K, terminal=4, vmax=jnp_max), motion, available, reward, gamma, weights)
    assert not np.allclose(np.asarray(g_kernel[2]), np.asarray(g_split[2]), rtol=1e-3, atol=1e-3)
    # action 2 always ties with action 1, so it never receives the gradient of a max:
    # its reward gradient is the direct term of the returned Q alone
    np.testing.assert_allclose(np.asarray(g_kernel[2][2]), np.asarray(weights[2]), rtol=1e-6, atol=1e-6)


@pytest.mark.slow  # make test: the native reverse pass gives the same numbers under both strategies
@pytest.mark.parametrize("O,K", [(None, 2), (None, 9), (2, 6)])
def test_memory_strategies_give_identical_numbers(O, K):
    """K - 1 = 8 backups in segments of 3 (2 full + remainder 2), 5 (2 + 1), 1 (1 + 0)."""
    motion, available, reward = problem(9, A=4, H=5, W=6, O=O)
    weights = jnp.asarray(np.random.default_rng(4).normal(size=reward.shape), jnp.float32)
    gamma = jnp.float32(GAMMA)
    outs = {}
    for memory in ("store", "recompute"):
        fn = lambda *a: grid_value_iteration(*a, K, terminal_action=3, memory=memory)
        both = jax.jit(lambda *a: (fn(*a), _grads(fn, *a, weights)))
        outs[memory] = both(motion, available, reward, gamma)
    for a, b in zip(jax.tree.leaves(outs["store"]), jax.tree.leaves(outs["recompute"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_jit_vmap_grad_through_the_whole_loop():
    """jax.grad of a loss through vmap(grid_value_iteration): finite, non-zero, equal to
    the per-sample references; vmap of grad gives per-sample kernel gradients."""
    B, K = 3, 4
    motion, available, reward = problem(11, A=5, H=5, W=6, batch=B)
    weights = jnp.asarray(np.random.default_rng(5).normal(size=reward.shape), jnp.float32)

    def loss(m, a, r, fn):
        return loss_of(jax.vmap(lambda a, r: fn(m, a, r))(a, r), weights)

    kernel = lambda m, a, r: grid_value_iteration(m, a, r, GAMMA, K, terminal_action=4)
    reference = lambda m, a, r: ref_vi(m, a, r, GAMMA, K, terminal=4)
    g = jax.jit(jax.grad(loss, argnums=(0, 1, 2)), static_argnums=3)(motion, available, reward, kernel)
    gr = jax.grad(loss, argnums=(0, 1, 2))(motion, available, reward, reference)
    for a, b in zip(g, gr):
        assert np.all(np.isfinite(np.asarray(a))) and np.abs(np.asarray(a)).max() > 0
        close(a, b, GRAD_RTOL, GRAD_ATOL)
    per_sample = jax.vmap(jax.grad(lambda m, a, r: jnp.sum(kernel(m, a, r)[0] ** 2)), in_axes=(None, 0, 0))
    per_sample_ref = jax.vmap(jax.grad(lambda m, a, r: jnp.sum(reference(m, a, r)[0] ** 2)), in_axes=(None, 0, 0))
    close(per_sample(motion, available, reward), per_sample_ref(motion, available, reward), GRAD_RTOL, GRAD_ATOL)


@pytest.mark.slow
def test_gradient_with_respect_to_gamma_and_batched_entry():
    B, K = 2, 3
    motion, available, reward = problem(12, A=3, O=2, H=4, W=5, batch=B)
    a_last, r_last = jnp.moveaxis(available, 0, -1), jnp.moveaxis(reward, 0, -1)

    def loss(g, fn):
        V, Q = fn(g)
        return jnp.sum(V) + jnp.sum(Q[:, 0])

    g = jax.grad(loss)(jnp.float32(0.8), lambda g: grid_value_iteration_batched(motion, a_last, r_last, g, K))
    gr = jax.grad(loss)(
        jnp.float32(0.8),
        lambda g: tuple(jnp.moveaxis(x, 0, -1) for x in jax.vmap(lambda a, r: ref_vi(motion, a, r, g, K))(available, reward)),
    )
    close(g, gr, GRAD_RTOL, GRAD_ATOL)


# --------------------------------------------------------------------------- native CPU reverse pass


def _native_and_xla(monkeypatch, build):
    """``build()`` traced and run with the native reverse pass, then with XLA's form."""
    out = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("JAXPLAN_NATIVE", flag)
        jax.clear_caches()
        out[flag] = jax.tree.map(np.asarray, build())
    jax.clear_caches()
    return out["1"], out["0"]


@pytest.mark.parametrize("A,terminal", [(5, 4), pytest.param(40, None, marks=pytest.mark.slow)])  # CALVIN-like; VIN's 40 q channels
def test_native_reverse_is_built_and_used_on_cpu(A, terminal):
    """``make install`` builds the library; the compiled CALVIN 2D gradient calls it."""
    from jaxplan.kernels import _native

    assert _native.enabled(), "build it: python -m jaxplan.kernels.native"
    motion, available, reward = problem(13, A=A)
    weights = jnp.ones(reward.shape, jnp.float32)
    grad = jax.jit(jax.grad(lambda m: loss_of(grid_value_iteration(m, available, reward, GAMMA, 5, terminal_action=terminal), weights)))
    assert _native.TARGET in grad.lower(motion).as_text()


def test_gpu_lowering_keeps_the_xla_reverse_pass():
    """Lowered for CUDA (no GPU needed: jax.export), the gradient has no native call; for
    CPU it has one (lax.platform_dependent picks the branch at lowering)."""
    from jaxplan.kernels import _native

    motion, available, reward = problem(15, A=5)
    grad = jax.jit(jax.grad(lambda m: grid_value_iteration(m, available, reward, GAMMA, 5, terminal_action=4)[0].sum()))
    allow = [jax.export.DisabledSafetyCheck.custom_call(_native.TARGET)]
    cpu = jax.export.export(grad, platforms=["cpu"], disabled_checks=allow)(motion).mlir_module()
    cuda = jax.export.export(grad, platforms=["cuda"])(motion).mlir_module()
    assert _native.TARGET in cpu and _native.TARGET not in cuda


@pytest.mark.parametrize(
    "B,A,k,batched_motion,terminal",
    [
        pytest.param(1, 9, 3, False, 8, marks=pytest.mark.slow),  # one lane: a partial lane block
        pytest.param(21, 9, 3, False, 8, marks=pytest.mark.slow),  # full lane blocks (16 or 8 lanes) and a partial one
        pytest.param(40, 9, 5, False, 8, marks=pytest.mark.slow),  # 5x5 kernels
        pytest.param(21, 9, 3, True, 8, marks=pytest.mark.slow),  # a kernel per sample (vmap over the motion)
        (13, 9, 3, False, 3),  # a terminal action that is not the last one; full lane blocks and a partial one
        pytest.param(17, 17, 3, False, None, marks=pytest.mark.slow),  # more actions than one permute table holds, no terminal
        pytest.param(9, 40, 3, False, None, marks=pytest.mark.slow),  # VIN's 40 q channels as actions (models.VIN): 5 permute tables with AVX2, action count not a compile-time constant
    ],
)
def test_native_reverse_equals_the_xla_form(monkeypatch, B, A, k, batched_motion, terminal):
    """Same gradients (float32 rounding apart) for every input, both memory strategies."""
    motion, available, reward = problem(14, A=A, H=5, W=6, k=k, batch=B)
    if batched_motion:
        motion = jnp.stack([problem(20 + b, A=A, k=k)[0] for b in range(B)])
    weights = jnp.asarray(np.random.default_rng(6).normal(size=reward.shape), jnp.float32)
    gamma = jnp.float32(GAMMA)

    def build():
        out = {}
        for memory in ("store", "recompute"):
            fn = lambda m, a, r, g: jax.vmap(
                lambda m, a, r: grid_value_iteration(m, a, r, g, 9, terminal_action=terminal, memory=memory),
                in_axes=(0 if batched_motion else None, 0, 0),
            )(m, a, r)
            out[memory] = _grads(fn, motion, available, reward, gamma, weights)
        return out

    native, xla = _native_and_xla(monkeypatch, build)
    for memory in ("store", "recompute"):
        for gn, gx in zip(native[memory], xla[memory]):
            close(gn, gx, 1e-5, 1e-5)
            assert np.abs(gx).max() > 0
    for a, b in zip(native["store"], native["recompute"]):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_native_reverse_takes_the_first_of_tied_actions(monkeypatch):
    motion, available, reward = tied_problem()
    weights = jnp.asarray(np.random.default_rng(3).normal(size=reward.shape), jnp.float32)
    build = lambda: _grads(
        lambda *a: grid_value_iteration(*a, 6, terminal_action=4), motion, available, reward, jnp.float32(GAMMA), weights
    )
    native, xla = _native_and_xla(monkeypatch, build)
    for gn, gx in zip(native, xla):
        close(gn, gx, 1e-5, 1e-5)


# --------------------------------------------------------------------------- native CPU embodied (3D) passes


def test_native_embodied_passes_are_built_and_used_on_cpu():
    """The compiled embodied gradient (8 orientations, CALVIN's 5 actions) calls the native
    forward and reverse passes; the forward alone keeps XLA's loop (its numbers as they
    were); lowered for CUDA, neither."""
    from jaxplan.kernels import _native

    assert _native.enabled(), "build it: python -m jaxplan.kernels.native"
    motion, available, reward = problem(13, A=5, O=8, H=5, W=6)
    weights = jnp.ones(reward.shape, jnp.float32)
    fwd = lambda m: grid_value_iteration(m, available, reward, GAMMA, 5, terminal_action=4)
    grad = jax.jit(jax.grad(lambda m: loss_of(fwd(m), weights)))
    text = grad.lower(motion).as_text()
    assert _native.TARGET_3D in text and _native.FORWARD_3D_TARGET in text
    assert _native.FORWARD_3D_TARGET not in jax.jit(fwd).lower(motion).as_text()
    allow = [jax.export.DisabledSafetyCheck.custom_call(t) for t in (_native.TARGET_3D, _native.FORWARD_3D_TARGET)]
    cpu = jax.export.export(grad, platforms=["cpu"], disabled_checks=allow)(motion).mlir_module()
    cuda = jax.export.export(grad, platforms=["cuda"])(motion).mlir_module()
    assert _native.TARGET_3D in cpu and _native.TARGET_3D not in cuda and _native.FORWARD_3D_TARGET not in cuda


@pytest.mark.parametrize(
    "B,A,O,k,terminal,K,tied,vmap",
    [
        (3, 5, 8, 3, 4, 9, False, False),  # CALVIN embodied (the compiled shape), a partial lane block
        pytest.param(19, 5, 8, 3, 4, 9, False, True, marks=pytest.mark.slow),  # full lane blocks (8x8 transposes) and a partial one
        pytest.param(10, 5, 8, 3, 4, 7, True, False, marks=pytest.mark.slow),  # actions 1 and 2 identical: exact ties, the first wins
        pytest.param(5, 6, 3, 3, 5, 6, False, True, marks=pytest.mark.slow),  # 5 actions with kernels: the lane-crossing permute
        pytest.param(4, 4, 2, 5, 1, 5, False, False, marks=pytest.mark.slow),  # 5x5 kernels, a terminal action in the middle
        pytest.param(9, 3, 3, 3, None, 4, False, False, marks=pytest.mark.slow),  # no terminal action
    ],
)
def test_native_embodied_equals_the_xla_form(monkeypatch, B, A, O, k, terminal, K, tied, vmap):
    """Same outputs and gradients (float32 rounding apart) as XLA's form for the batch-last
    entry, both memory strategies, and (``vmap``) under vmap (per-sample cotangents); store
    and recompute give identical numbers."""
    motion, available, reward = problem(15, A=A, O=O, H=5, W=6, k=k, batch=B)
    if tied:
        motion, available, reward = motion.at[2].set(motion[1]), available.at[:, 2].set(available[:, 1]), reward.at[:, 2].set(reward[:, 1] + 0.5)
        reward = reward.at[:, 1].add(0.5)
    weights = jnp.asarray(np.random.default_rng(7).normal(size=reward.shape), jnp.float32)
    gamma = jnp.float32(GAMMA)
    last = lambda x: jnp.moveaxis(x, 0, -1)

    def build():
        out = {}
        for memory, entry in (("store", "batched"), ("recompute", "batched")) + ((("store", "vmap"),) if vmap else ()):
            if entry == "vmap":
                fn = lambda m, a, r, g: jax.vmap(
                    lambda a, r: grid_value_iteration(m, a, r, g, K, terminal_action=terminal, memory=memory))(a, r)
            else:
                fn = lambda m, a, r, g: tuple(jnp.moveaxis(x, -1, 0) for x in grid_value_iteration_batched(
                    m, last(a), last(r), g, K, terminal_action=terminal, memory=memory))
            # (V, Q) of the differentiated call (on CPU the native forward's) and the gradients
            both = jax.value_and_grad(lambda *a: (loss_of(fn(*a), weights), fn(*a)), argnums=(0, 1, 2, 3), has_aux=True)
            (_, out[memory, entry]), out[memory, entry, "grad"] = jax.jit(both)(motion, available, reward, gamma)
        return out

    native, xla = _native_and_xla(monkeypatch, build)
    if tied:
        V, Q = native["store", "batched"]
        assert np.sum(Q[:, 1] == Q[:, 2]) > 50  # ties do occur
    for key in native:
        for a, b in zip(jax.tree.leaves(native[key]), jax.tree.leaves(xla[key])):
            close(a, b, 1e-5, 1e-5)
    for key in (("batched",), ("batched", "grad")):
        for a, b in zip(jax.tree.leaves(native[("store",) + key]), jax.tree.leaves(native[("recompute",) + key])):
            np.testing.assert_array_equal(a, b)
    assert all(np.abs(g).max() > 0 for g in native["store", "batched", "grad"])


# --------------------------------------------------------------------------- native CPU forward of the plain backup


def same_bits(a, b):
    """Equal bit for bit (NaN where NaN, otherwise the same float32 bits: -0.0 is not 0.0)."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    assert a.shape == b.shape
    np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
    keep = ~np.isnan(a)
    np.testing.assert_array_equal(a[keep].view(np.int32), b[keep].view(np.int32))


# moves with a no-successor action in the middle and a two-row jump (padding 2 x 1)
ODD_MOVES = ((1, 0), None, (0, -1), (-2, 1), (0, 1))


def plain_case(seed, B, moves, cell_reward, coef, legal, walls=False):
    """Batch-last inputs of plain_value_iteration_batched: reward per cell or per action,
    coef "gamma" (scalar), "lane_gamma" ((B,) gammas) or "available" (per cell, some 0),
    legal a random mask or None; ``walls`` makes some cells all-illegal (their V is -inf,
    and moves into them read -inf)."""
    rng = np.random.default_rng(seed)
    A, H, W = len(moves), 6, 7
    shape = (A, H, W, B) if cell_reward else (A, 1, 1, 1)
    reward = jnp.asarray(rng.normal(size=shape), jnp.float32)
    gamma = jnp.asarray(rng.uniform(0.5, 1.0, size=B), jnp.float32) if coef == "lane_gamma" else GAMMA
    available = None
    if coef == "available":
        av = rng.uniform(0.2, 1.0, size=(A, H, W, B)) * (rng.uniform(size=(A, H, W, B)) > 0.2)
        available = jnp.asarray(av, jnp.float32)
    mask = None
    if legal:
        m = rng.uniform(size=(A, H, W, B)) < 0.7
        if walls:
            m[:, rng.uniform(size=(H, W, B)) < 0.2] = False
        mask = jnp.asarray(m)
    return moves, available, reward, gamma, mask


@pytest.mark.parametrize(
    "B,moves,cell_reward,coef,legal,walls",
    [
        (5, GRID_MOVES, False, "gamma", True, False),  # one partial lane block
        (21, GRID_MOVES, True, "lane_gamma", True, True),  # full blocks and a partial one; -inf values
        pytest.param(13, GRID_MOVES, False, "available", False, False, marks=pytest.mark.slow),  # no legality mask
        pytest.param(9, GRID_MOVES, True, "available", True, True, marks=pytest.mark.slow),  # 0 * -inf: NaN Q where a move is legal
        pytest.param(17, ODD_MOVES, True, "available", True, True, marks=pytest.mark.slow),  # moves not the grid's: the general loop
    ],
)
def test_native_plain_forward_equals_the_xla_form_bit_for_bit(monkeypatch, B, moves, cell_reward, coef, legal, walls):
    """The native forward loop gives XLA's numbers exactly (same multiply-add, same max
    chain), batched and under vmap, for several iteration counts."""
    from jaxplan.kernels import _native

    moves, available, reward, gamma, mask = plain_case(21, B, moves, cell_reward, coef, legal, walls)

    def build():
        out = {}
        for K in (2, 9):
            fwd = jax.jit(lambda r, a, g, m: plain_value_iteration_batched(moves, a, r, g, K, legal=m))
            out[f"K{K}"] = fwd(reward, available, gamma, mask)
            out[f"lowered{K}"] = np.asarray(_native.MOVES_TARGET in fwd.lower(reward, available, gamma, mask).as_text())
        if cell_reward and coef != "lane_gamma":  # vmap over the batch axis, moved first
            out["vmap"] = jax.vmap(
                lambda r, a, m: plain_value_iteration(moves, a, r, GAMMA, 5, legal=m), in_axes=-1,
            )(reward, available, mask)
        return out

    native, xla = _native_and_xla(monkeypatch, build)
    for K in (2, 9):
        assert native[f"lowered{K}"] and not xla[f"lowered{K}"]
        for a, b in zip(native[f"K{K}"], xla[f"K{K}"]):
            same_bits(a, b)
    if "vmap" in native:
        for a, b in zip(native["vmap"], xla["vmap"]):
            same_bits(a, b)
    V = np.asarray(native["K9"][0])
    assert np.isfinite(V).any() and (not walls or np.isneginf(V).any())


def test_native_plain_forward_is_not_in_gradients_gpu_lowerings_or_single_problems():
    """Differentiated, the plain forward keeps XLA's loop (which stores the backward's
    inputs); lowered for CUDA it has no native call; nor below the batch where it pays."""
    from jaxplan.kernels import _engine, _native

    B = _engine.NATIVE_MOVES_MIN_BATCH
    moves, available, reward, gamma, mask = plain_case(22, B, GRID_MOVES, True, "gamma", True)
    fwd = lambda r: plain_value_iteration_batched(moves, available, r, gamma, 6, legal=mask)[0].sum()
    assert _native.MOVES_TARGET in jax.jit(fwd).lower(reward).as_text()
    assert _native.MOVES_TARGET not in jax.jit(jax.grad(fwd)).lower(reward).as_text()
    cuda = jax.export.export(jax.jit(fwd), platforms=["cuda"])(reward).mlir_module()
    assert _native.MOVES_TARGET not in cuda
    one = lambda r: plain_value_iteration(moves, None, r, gamma, 6, legal=mask[..., 0])[0].sum()
    assert _native.MOVES_TARGET not in jax.jit(one).lower(reward[..., 0]).as_text()


# --------------------------------------------------------------------------- plain moves


def test_plain_moves_equal_the_general_kernel_with_one_hot_motion():
    rng = np.random.default_rng(13)
    A, H, W, K = 9, 6, 7, 5
    legal = rng.uniform(size=(A, H, W)) < 0.7
    legal[8] = True  # done is always legal: V stays finite
    available = jnp.asarray(rng.uniform(0.2, 1.0, size=(A, H, W)), jnp.float32)
    reward = jnp.asarray(rng.normal(size=(A, H, W)), jnp.float32)
    V, Q = plain_value_iteration(GRID_MOVES, available, reward, GAMMA, K, legal=jnp.asarray(legal))
    masked = jnp.where(legal, reward, -1e30)
    Vr, Qr = ref_vi(moves_to_motion(GRID_MOVES), available, masked, GAMMA, K, terminal=8)
    close(V, Vr)
    close(jnp.where(legal, Q, 0.0), jnp.where(legal, Qr, 0.0))
    assert np.all(np.asarray(Q)[~legal] == -np.inf)
    # gradients through the legal actions match the general kernel's
    weights = jnp.asarray(rng.normal(size=(A, H, W)) * legal, jnp.float32)
    g = jax.grad(lambda r: loss_of(plain_value_iteration(GRID_MOVES, available, r, GAMMA, K, legal=jnp.asarray(legal)), weights))(reward)
    gr = jax.grad(lambda r: loss_of(ref_vi(moves_to_motion(GRID_MOVES), available, jnp.where(legal, r, -1e30), GAMMA, K, terminal=8), weights))(reward)
    close(g, gr, GRAD_RTOL, GRAD_ATOL)


def test_plain_moves_3d_and_batched():
    O, A, H, W, K, B = 4, 3, 5, 5, 4, 2
    # forward along orientation o (4 directions), turn right, done
    dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    moves = (
        tuple((o, *dirs[o]) for o in range(O)),
        tuple(((o - 1) % O, 0, 0) for o in range(O)),
        None,
    )
    rng = np.random.default_rng(14)
    reward = jnp.asarray(rng.normal(size=(B, A, O, H, W)), jnp.float32)
    Vb, Qb = plain_value_iteration_batched(moves, None, jnp.moveaxis(reward, 0, -1), GAMMA, K)
    motion = moves_to_motion(moves)
    assert motion.shape == (A, O, O, 3, 3)
    for b in range(B):
        Vr, Qr = ref_vi(motion, jnp.ones_like(reward[b]), reward[b], GAMMA, K, terminal=2)
        close(Vb[..., b], Vr)
        close(Qb[..., b], Qr)
        V1, _ = plain_value_iteration(moves, None, reward[b], GAMMA, K)
        close(V1, Vr)


def dijkstra_to_target(free, target):
    """4-neighbour unit-cost shortest path lengths to ``target`` (inf if unreachable)."""
    H, W = free.shape
    D = np.full((H, W), np.inf)
    D[target] = 0.0
    heap = [(0.0, target)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > D[r, c]:
            continue
        for dr, dc in [(1, 0), (-1, 0), (0, 1), (0, -1)]:
            rr, cc = r + dr, c + dc
            if 0 <= rr < H and 0 <= cc < W and free[rr, cc] and d + 1 < D[rr, cc]:
                D[rr, cc] = d + 1
                heapq.heappush(heap, (d + 1, (rr, cc)))
    return D


@pytest.mark.parametrize("kind", ["plain", "grid"])
def test_fixed_point_is_the_shortest_path(kind):
    """iterations=None iterates to the fixed point: V = -(shortest path length)."""
    rng = np.random.default_rng(15)
    H, W = 7, 8
    free = rng.uniform(size=(H, W)) < 0.75
    target = (3, 4)
    free[target] = True
    moves = ((1, 0), (-1, 0), (0, 1), (0, -1), None)
    legal = np.zeros((5, H, W), bool)
    for a, (dr, dc) in enumerate(moves[:4]):
        for r in range(H):
            for c in range(W):
                rr, cc = r + dr, c + dc
                legal[a, r, c] = free[r, c] and 0 <= rr < H and 0 <= cc < W and free[rr, cc]
    legal[4] = False
    legal[4][target] = True
    reward = np.where(legal, -1.0, -1e6).astype(np.float32)
    reward[4] = np.where(legal[4], 0.0, -1e6)
    v0 = jnp.full((H, W), -1e6, jnp.float32)
    if kind == "plain":
        V, Q = plain_value_iteration(moves, None, jnp.asarray(reward), 1.0, None, legal=jnp.asarray(legal), v0=v0)
    else:
        V, Q = grid_value_iteration(moves_to_motion(moves), jnp.asarray(legal, jnp.float32), jnp.asarray(reward), 1.0, None, terminal_action=4, v0=v0)
    D = dijkstra_to_target(free, target)
    reach = np.isfinite(D)
    np.testing.assert_array_equal(-np.asarray(V)[reach], D[reach])
    assert np.all(np.asarray(V)[~reach] <= -1e6 / 2)
    # a fixed point: one more backup changes nothing
    if kind == "plain":
        V1, _ = plain_value_iteration(moves, None, jnp.asarray(reward), 1.0, 1, legal=jnp.asarray(legal), v0=V)
    else:
        V1, _ = grid_value_iteration(moves_to_motion(moves), jnp.asarray(legal, jnp.float32), jnp.asarray(reward), 1.0, 1, terminal_action=4, v0=V)
    np.testing.assert_array_equal(np.asarray(V1), np.asarray(V))
    if kind == "plain":
        return
    # vmapped over start values: same per-sample fixed points
    Vs = jax.vmap(lambda v: grid_value_iteration(moves_to_motion(moves), jnp.asarray(legal, jnp.float32), jnp.asarray(reward), 1.0, None, terminal_action=4, v0=v))(jnp.stack([v0, v0]))
    np.testing.assert_array_equal(np.asarray(Vs[0][1]), np.asarray(V))


def test_grid_moves_match_the_environment_moves():
    from envs.grid import MOVES

    assert [tuple(int(v) for v in m) for m in MOVES[:8]] == list(GRID_MOVES[:8])
    assert GRID_MOVES[8] is None and tuple(MOVES[8]) == (0, 0)


# --------------------------------------------------------------------------- validation


def test_bad_arguments_are_rejected():
    motion, available, reward = problem(16, A=3)
    with pytest.raises(ValueError, match="memory"):
        grid_value_iteration(motion, available, reward, GAMMA, 2, memory="cache")
    with pytest.raises(ValueError, match="iterations"):
        grid_value_iteration(motion, available, reward, GAMMA, -1)
    with pytest.raises(ValueError, match="odd"):
        grid_value_iteration(jnp.ones((3, 2, 2)), available, reward, GAMMA, 2)
    with pytest.raises(ValueError, match="same shape"):
        grid_value_iteration(motion, available[:, :-1], reward, GAMMA, 2)
