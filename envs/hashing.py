"""A uniform index from a PRNG key by hashing its bits (the navigation env's level draw)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _mix32(x: jax.Array) -> jax.Array:
    """A 32-bit integer finaliser (xor-shift-multiply, "lowbias32"): a bijection of uint32
    whose output bits each depend on all input bits."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def draw_index(key: jax.Array, n: int) -> jax.Array:
    """An index in [0, n) from a PRNG key, by hashing the key's bits (int32 scalar).

    The key's data (already the output of JAX's generator when it comes from ``split`` or
    ``fold_in``) is folded through ``_mix32`` and reduced modulo n (bias <= n / 2**32).
    This costs a few integer ops instead of the two threefry evaluations of ``randint``, a
    large share of an auto-reset step of the fully observable env (see
    ``jaxplan bench env-speed``). Keys made by ``jax.random.key(i)`` for consecutive seeds
    still give well-mixed indices.
    """
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    words = jnp.asarray(data).astype(jnp.uint32).reshape(-1)
    h = jnp.uint32(0x9E3779B9)
    for i in range(words.shape[0]):
        h = _mix32(h ^ words[i])
    return (h % jnp.uint32(n)).astype(jnp.int32)
