"""Tabular value iteration (Bellman optimality backup on an explicit MDP)."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp


@partial(jax.jit, static_argnames=("iterations",))
def value_iteration(
    P: jax.Array, R: jax.Array, gamma: float | jax.Array, iterations: int | None
) -> tuple[jax.Array, jax.Array]:
    """K Bellman optimality backups from V_0 = 0.

    Q_k(s, a) = R(s, a) + gamma * sum_s' P(s' | s, a) V_{k-1}(s'),  V_k(s) = max_a Q_k(s, a).

    Args:
      P: (S, A, S') transition probabilities.
      R: (S, A) expected rewards.
      gamma: discount.
      iterations: K >= 1, the number of backups (static); ``None`` backs up until V stops
        changing, at most S times (exact for shortest paths with gamma = 1; a cap, not
        convergence, for gamma < 1), with a ``lax.while_loop`` (forward only).
    Returns:
      (V, Q) of shapes (S,) and (S, A) after K backups (Q = R and V = max_a R for K = 1).
    """
    P = jnp.asarray(P)
    R = jnp.asarray(R)
    V0 = jnp.zeros(P.shape[-1], dtype=jnp.result_type(P, R))

    def q_of(V):
        return R + gamma * jnp.einsum("sat,t->sa", P, V)

    if iterations is None:
        limit = P.shape[0]

        def cond(carry):
            k, V, V_prev = carry
            return (k < limit) & jnp.any(V != V_prev)

        def body(carry):
            k, V, _ = carry
            return k + 1, q_of(V).max(axis=-1), V

        _, V, V_prev = jax.lax.while_loop(cond, body, (1, R.max(axis=-1), V0))
        return V, q_of(V_prev)
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    V, _ = jax.lax.scan(lambda V, _: (q_of(V).max(axis=-1), None), V0, None, length=iterations - 1)
    Q = q_of(V)
    return Q.max(axis=-1), Q
