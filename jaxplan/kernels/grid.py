"""Value iteration with local, translation-invariant transitions on a grid (CALVIN's backup).

2D (states = cells)::

    N_a(s)   = sum_d P(d | a) V(s + d)            (cross-correlation, zero padding)
    N_done   = 0                                   (terminal action: no successor)
    Q(a, s)  = R(a, s) + gamma * A(a, s) * N_a(s)
    V(s)     = max_a Q(a, s)

3D (states = orientation x cell): P has shape (A, O, O', kh, kw) and
N_a(o, s) = sum_{o', d} P(o', d | a, o) V(o', s + d).

Start: Q_0 = R, V_0 = max_a R (or a given V_0, e.g. a warm start); then K backups.
This reference form is kept simple; see the kernel-speed notes for the fast forms.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp


def _neighbour_values(V: jax.Array, motion: jax.Array) -> jax.Array:
    """N_a = cross-correlation of V with the motion kernels, zero padding.

    V: (H, W) with motion (A, kh, kw) -> (A, H, W); or
    V: (O, H, W) with motion (A, O, O', kh, kw) -> (A, O, H, W).
    """
    kh, kw = motion.shape[-2:]
    ph, pw = kh // 2, kw // 2
    H, W = V.shape[-2:]
    pad = [(0, 0)] * (V.ndim - 2) + [(ph, ph), (pw, pw)]
    Vp = jnp.pad(V, pad)
    out = None
    for i in range(kh):
        for j in range(kw):
            window = Vp[..., i : i + H, j : j + W]
            if V.ndim == 2:
                term = motion[:, i, j, None, None] * window[None]
            else:
                term = jnp.einsum("aop,phw->aohw", motion[..., i, j], window)
            out = term if out is None else out + term
    return out


def grid_backup(
    V: jax.Array,
    motion: jax.Array,
    available: jax.Array,
    reward: jax.Array,
    gamma: float | jax.Array,
    terminal_action: int | None,
) -> tuple[jax.Array, jax.Array]:
    """One backup: Q = R + gamma * A * N(V) with N_done = 0; returns (max_a Q, Q)."""
    N = _neighbour_values(V, motion)
    if terminal_action is not None:
        N = N.at[terminal_action].set(0.0)
    Q = reward + gamma * available * N
    return Q.max(axis=0), Q


@partial(jax.jit, static_argnames=("iterations", "terminal_action"))
def grid_value_iteration(
    motion: jax.Array,
    available: jax.Array,
    reward: jax.Array,
    gamma: float | jax.Array,
    iterations: int | None,
    terminal_action: int | None = -1,
    v0: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """K grid backups (see the module docstring for the equations).

    Args:
      motion: (A, kh, kw) motion kernels P(d | a) (2D), or (A, O, O', kh, kw) (3D).
      available: (A, H, W) or (A, O, H, W) action availability A(s, a) in [0, 1].
      reward: same shape as ``available``, R(s, a).
      gamma: discount factor.
      iterations: K backups (static). ``None`` iterates to a fixed point with a
        ``lax.while_loop`` (at most O*H*W backups; not reverse-differentiable).
      terminal_action: index of the terminal ("done") action, or None.
      v0: optional initial V of shape (H, W) / (O, H, W); default max_a R.
    Returns:
      (V, Q): V of shape (H, W) / (O, H, W), Q of the shape of ``reward``.
    """
    reward = jnp.asarray(reward)
    available = jnp.asarray(available, reward.dtype)
    motion = jnp.asarray(motion, reward.dtype)
    V = reward.max(axis=0) if v0 is None else jnp.asarray(v0, reward.dtype)
    Q = reward
    step = partial(
        grid_backup, motion=motion, available=available, reward=reward, gamma=gamma,
        terminal_action=terminal_action,
    )
    if iterations is None:
        limit = int(jnp.size(V))

        def cond(carry):
            k, V, Vprev, _ = carry
            return (k < limit) & jnp.any(V != Vprev)

        def body(carry):
            k, V, _, _ = carry
            Vn, Qn = step(V)
            return k + 1, Vn, V, Qn

        V1, Q1 = step(V)
        _, V, _, Q = jax.lax.while_loop(cond, body, (1, V1, V, Q1))
        return V, Q

    def scan_body(V, _):
        Vn, Qn = step(V)
        return Vn, Qn

    if iterations == 0:
        return V, Q
    V, Qs = jax.lax.scan(lambda V, _: (step(V)[0], None), V, None, length=iterations - 1)
    V, Q = step(V)
    return V, Q
