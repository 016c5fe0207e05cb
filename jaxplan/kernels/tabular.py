"""Tabular value iteration (Bellman optimality backup on an explicit MDP)."""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp


@partial(jax.jit, static_argnames=("iterations",))
def value_iteration(
    P: jax.Array, R: jax.Array, gamma: float | jax.Array, iterations: int
) -> tuple[jax.Array, jax.Array]:
    """K Bellman optimality backups from V_0 = 0.

    Q_k(s, a) = R(s, a) + gamma * sum_s' P(s' | s, a) V_{k-1}(s'),  V_k(s) = max_a Q_k(s, a).

    Args:
      P: (S, A, S') transition probabilities.
      R: (S, A) expected rewards.
      gamma: discount.
      iterations: K, the number of backups (static).
    Returns:
      (V, Q) of shapes (S,) and (S, A) after K backups (Q = R and V = max_a R for K = 1).
    """
    P = jnp.asarray(P)
    R = jnp.asarray(R)
    V0 = jnp.zeros(P.shape[-1], dtype=jnp.result_type(P, R))

    def backup(V, _):
        Q = R + gamma * jnp.einsum("sat,t->sa", P, V)
        return Q.max(axis=-1), None

    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    V, _ = jax.lax.scan(backup, V0, None, length=iterations - 1)
    Q = R + gamma * jnp.einsum("sat,t->sa", P, V)
    return Q.max(axis=-1), Q
