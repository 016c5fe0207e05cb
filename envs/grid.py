"""Grid moves shared by the maze environments, the oracles and the planners.

Actions as (drow, dcol), index 8 is ``done`` (planners.md):
(1,0), (1,1), (0,1), (-1,1), (-1,0), (-1,-1), (0,-1), (1,-1), done = (0,0).
A diagonal move is legal only if the destination is free and at least one of the two
orthogonal neighbours it cuts past is free (the corner rule). Cost: Euclidean length.
Wall maps are bool arrays, True = wall; cells outside the map count as walls.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

MOVES = np.array(
    [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (0, 0)], dtype=np.int32
)
NUM_MOVES = 8  # translations; MOVES[8] is done
DONE = 8
NUM_ACTIONS = 9
MOVE_COSTS = np.sqrt((MOVES**2).sum(axis=1)).astype(np.float32)  # done costs 0


def _shift(x: jax.Array, dr: int, dc: int, fill: bool) -> jax.Array:
    """y[r, c] = x[r + dr, c + dc], with ``fill`` outside the map."""
    H, W = x.shape[-2:]
    pad = [(0, 0)] * (x.ndim - 2) + [(1, 1), (1, 1)]
    xp = jnp.pad(x, pad, constant_values=fill)
    return xp[..., 1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W]


def legal_moves(walls: jax.Array) -> jax.Array:
    """(9, H, W) bool: is action a legal from cell (r, c)? (done is legal on free cells).

    Only free cells have legal actions. Move (dr, dc) is legal iff the destination is free
    and, for a diagonal, at least one of (r+dr, c) and (r, c+dc) is free.
    """
    walls = jnp.asarray(walls, bool)
    free = ~walls
    out = []
    for dr, dc in MOVES[:NUM_MOVES]:
        ok = free & _shift(free, int(dr), int(dc), False)
        if dr != 0 and dc != 0:
            ok = ok & (_shift(free, int(dr), 0, False) | _shift(free, 0, int(dc), False))
        out.append(ok)
    out.append(free)
    return jnp.stack(out)


def is_legal(walls: jax.Array, pos: jax.Array, action: jax.Array) -> jax.Array:
    """Scalar version of ``legal_moves`` for one cell (jit/vmap friendly)."""
    walls = jnp.asarray(walls, bool)
    H, W = walls.shape
    d = jnp.asarray(MOVES)[action]

    def free_at(p):
        inside = (p[0] >= 0) & (p[0] < H) & (p[1] >= 0) & (p[1] < W)
        return inside & ~walls[jnp.clip(p[0], 0, H - 1), jnp.clip(p[1], 0, W - 1)]

    dest_ok = free_at(pos + d) & free_at(pos)
    diagonal = (d[0] != 0) & (d[1] != 0)
    corner_ok = free_at(pos + jnp.array([1, 0]) * d) | free_at(pos + jnp.array([0, 1]) * d)
    return dest_ok & (~diagonal | corner_ok)


# Embodied navigation (planners.md): pose (o, row, col), o indexes the direction list
# MOVES[:8] (45 degrees apart). Actions: forward (move by MOVES[o]), backward (move by
# -MOVES[o]; the reference disables it, so environments make it configurable), turn right
# (o - 1 mod 8), turn left (o + 1 mod 8), done. Moves obey the corner rule above.
NUM_ORIENTATIONS = 8
EMBODIED_FORWARD, EMBODIED_BACKWARD, EMBODIED_TURN_RIGHT, EMBODIED_TURN_LEFT, EMBODIED_DONE = range(5)
NUM_EMBODIED_ACTIONS = 5


def embodied_translation(orientation: jax.Array, action: jax.Array) -> jax.Array:
    """(drow, dcol) an embodied action moves by (zero for turns and done)."""
    d = jnp.asarray(MOVES)[orientation % NUM_ORIENTATIONS]
    sign = jnp.where(action == EMBODIED_FORWARD, 1, jnp.where(action == EMBODIED_BACKWARD, -1, 0))
    return d * sign


def embodied_rotation(orientation: jax.Array, action: jax.Array) -> jax.Array:
    """The orientation after an embodied action."""
    turn = jnp.where(action == EMBODIED_TURN_RIGHT, -1, jnp.where(action == EMBODIED_TURN_LEFT, 1, 0))
    return (orientation + turn) % NUM_ORIENTATIONS


def move_index(delta: jax.Array) -> jax.Array:
    """Index into MOVES of a (drow, dcol) offset (8 = done for (0, 0))."""
    m = jnp.asarray(MOVES)
    return jnp.argmax(jnp.all(m == jnp.asarray(delta)[None, :], axis=1))
