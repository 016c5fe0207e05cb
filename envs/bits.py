"""Bit-packed grid maps: one uint32 word per map row, bit c of word r is cell (r, c).

The environments keep their wall and seen maps in this form (a padded row per word, so a
map is at most ``ROW_BITS`` cells wide), so that a move reads two words and a view a few.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

ROW_BITS = 32


def pack_rows(walls: jax.Array, pad: int) -> jax.Array:
    """(..., H + 2 pad) uint32 rows of the wall map padded by ``pad`` wall cells on every
    side: bit (c + pad) of word (r + pad) is walls[r, c]. Needs W + 2 pad <= 32."""
    walls = jnp.asarray(walls, bool)
    *lead, H, W = walls.shape
    if W + 2 * pad > ROW_BITS:
        raise ValueError(f"bit-packed rows hold {ROW_BITS} cells: width {W} + 2 * {pad} is too wide")
    padded = jnp.pad(walls, [(0, 0)] * len(lead) + [(pad, pad), (pad, pad)], constant_values=True)
    weights = jnp.left_shift(jnp.uint32(1), jnp.arange(W + 2 * pad, dtype=jnp.uint32))
    return jnp.sum(jnp.where(padded, weights, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)


def word_bit(word: jax.Array, index: jax.Array) -> jax.Array:
    """Bit ``index`` of a uint32 word, as bool."""
    return (jnp.right_shift(word, jnp.asarray(index).astype(jnp.uint32)) & jnp.uint32(1)) != 0


def unpack_rows(rows: jax.Array, pad: int, H: int, W: int) -> jax.Array:
    """(H, W) bool map of padded packed rows (the inverse of ``pack_rows``, cropped)."""
    return word_bit(rows[pad : pad + H, None], jnp.arange(pad, pad + W, dtype=jnp.uint32)[None, :])
