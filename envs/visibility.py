"""Line-of-sight visibility in a square window around the agent (partially observable grids).

Rule (thesis, partially observable 2D mazes: ray casting from the agent, up to 2 cells away;
planners.md: a 5x5 window, radius 2). Cells are unit squares centred on integer
coordinates. A window cell t is *visible* from the agent's cell a iff no wall lies strictly
between them, where the cells strictly between a and t are those whose open square the
segment from the centre of a to the centre of t passes through, excluding a and t
themselves. Walls can therefore be seen (they only hide what lies behind them), and a
segment that passes exactly through a grid corner touches none of the cells that share
the corner (e.g. a diagonal neighbour is always visible). Cells outside the map count as
walls (they can never lie between two cells of the map, which is convex).

The blockers of every window cell are computed once, exactly (rational arithmetic), from
the parameters at which the segment crosses the grid lines: consecutive crossings bound
the pieces of the segment that lie in one open square, and the square containing the
midpoint of each piece is traversed. Visibility is then a matrix product of this static
(cells x blockers) table with the window of walls.
"""

from __future__ import annotations

import functools
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_RADIUS = 2


def _crossings(delta: int) -> list[Fraction]:
    """Parameters t in (0, 1) where x(t) = t * delta crosses a half-integer grid line."""
    if delta == 0:
        return []
    n = abs(delta)
    # |x(t)| = k + 1/2 for k = 0 .. n-1  <=>  t = (k + 1/2) / n.
    return [Fraction(2 * k + 1, 2 * n) for k in range(n)]


def segment_cells(dr: int, dc: int) -> list[tuple[int, int]]:
    """Cells (offsets from the origin cell) whose open square the segment (0,0)->(dr,dc) crosses.

    Includes both endpoint cells; the order is along the segment.
    """
    ts = sorted(set([Fraction(0), Fraction(1)] + _crossings(dr) + _crossings(dc)))
    cells: list[tuple[int, int]] = []
    for t0, t1 in zip(ts[:-1], ts[1:]):
        tm = (t0 + t1) / 2
        # The midpoint of a piece never lies on a grid line, so rounding is unambiguous.
        cell = (round(tm * dr), round(tm * dc))
        if not cells or cells[-1] != cell:
            cells.append(cell)
    return cells


@functools.lru_cache(maxsize=None)
def blocker_table(radius: int = DEFAULT_RADIUS) -> np.ndarray:
    """(S*S, S*S) bool, S = 2*radius+1: table[t, b] iff window cell b lies strictly between
    the centre cell and window cell t (row-major window indices)."""
    size = 2 * radius + 1
    table = np.zeros((size * size, size * size), dtype=bool)
    for dr in range(-radius, radius + 1):
        for dc in range(-radius, radius + 1):
            t = (dr + radius) * size + (dc + radius)
            for br, bc in segment_cells(dr, dc):
                if (br, bc) in ((0, 0), (dr, dc)):
                    continue
                table[t, (br + radius) * size + (bc + radius)] = True
    table.setflags(write=False)
    return table


def window_visibility(wall_window: jax.Array, radius: int = DEFAULT_RADIUS) -> jax.Array:
    """Visibility (S, S) bool of a (S, S) window of walls centred on the agent.

    visible[t] = not any_b (table[t, b] and wall[b]), computed as a matrix product.
    """
    size = 2 * radius + 1
    table = jnp.asarray(blocker_table(radius), jnp.float32)
    walls_flat = jnp.asarray(wall_window, jnp.float32).reshape(*wall_window.shape[:-2], size * size)
    blocked = walls_flat @ table.T
    return (blocked < 0.5).reshape(*wall_window.shape[:-2], size, size)


def wall_window(walls: jax.Array, pos: jax.Array, radius: int = DEFAULT_RADIUS) -> jax.Array:
    """(S, S) bool window walls[r-radius : r+radius+1, c-radius : c+radius+1], outside = wall."""
    walls = jnp.asarray(walls, bool)
    H, W = walls.shape
    offsets = jnp.arange(-radius, radius + 1)
    rows = pos[0] + offsets
    cols = pos[1] + offsets
    inside = ((rows >= 0) & (rows < H))[:, None] & ((cols >= 0) & (cols < W))[None, :]
    values = walls[jnp.clip(rows, 0, H - 1)[:, None], jnp.clip(cols, 0, W - 1)[None, :]]
    return jnp.where(inside, values, True)


def visible_window(walls: jax.Array, pos: jax.Array, radius: int = DEFAULT_RADIUS) -> jax.Array:
    """(H, W) bool: the map cells within Chebyshev distance ``radius`` of ``pos`` that are
    visible from ``pos`` (module docstring for the rule). jit/vmap friendly."""
    walls = jnp.asarray(walls, bool)
    pos = jnp.asarray(pos, jnp.int32)
    H, W = walls.shape
    vis = window_visibility(wall_window(walls, pos, radius), radius)
    padded = jnp.zeros((H + 2 * radius, W + 2 * radius), bool)
    # In padded coordinates the window's top-left corner is (r, c): never clamped.
    padded = jax.lax.dynamic_update_slice(padded, vis, (pos[0], pos[1]))
    return padded[radius : radius + H, radius : radius + W]


# Bit-packed form (used by the environments): a window row is a uint32 whose bit j is
# window column j, so a (S, S) window is S words and one cell test is a mask and compare.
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


@functools.lru_cache(maxsize=None)
def row_blocker_masks(radius: int = DEFAULT_RADIUS) -> np.ndarray:
    """(S*S, S) uint32: bit j of masks[t, i] iff window cell (i, j) blocks window cell t."""
    size = 2 * radius + 1
    table = blocker_table(radius).reshape(size * size, size, size)
    weights = (np.uint64(1) << np.arange(size, dtype=np.uint64))
    masks = (table * weights).sum(axis=-1).astype(np.uint32)
    masks.setflags(write=False)
    return masks


def window_visibility_rows(wall_rows: jax.Array, radius: int = DEFAULT_RADIUS) -> jax.Array:
    """``window_visibility`` on bit rows: (..., S) uint32 window walls -> (..., S) uint32
    visible bits (bit j of row i: window cell (i, j) is visible). Unrolled over the static
    (cell, blocker row) pairs of ``row_blocker_masks``; elementwise, no gathers."""
    size = 2 * radius + 1
    masks = row_blocker_masks(radius)
    rows = [wall_rows[..., i] for i in range(size)]
    out = []
    for i in range(size):
        bits = jnp.zeros(wall_rows.shape[:-1], jnp.uint32)
        for j in range(size):
            clear = jnp.ones(wall_rows.shape[:-1], bool)
            for k in range(size):
                if masks[i * size + j, k]:
                    clear = clear & ((rows[k] & jnp.uint32(masks[i * size + j, k])) == 0)
            bits = bits | jnp.where(clear, jnp.uint32(1 << j), jnp.uint32(0))
        out.append(bits)
    return jnp.stack(out, axis=-1)
