"""World geometry of the 3D mazes (thesis, sec:calvin/benchmark/miniworld): the wall grid of
a perfect maze laid out on MiniWorld's Maze floor plan, and disc collisions against it.

Layout. ``envs.maze.wilson_maze(key, R, R)`` gives a (2R+1, 2R+1) bool grid (True = wall):
cell (2i+1, 2j+1) is room (i, j), the cell between two adjacent rooms is the passage or wall
between them, the (even, even) cells and the border are always walls. The grid is laid on a
rectilinear, non-uniform world grid: along each axis the intervals alternate between a room
(``room_size`` s) and a gap (``gap_size`` g, the wall thickness), as in MiniWorld's Maze,
where room i spans [i (s + g), i (s + g) + s] and an open passage spans the whole room
width. Interval k along an axis is [b_k, b_{k+1}] with

    b_k = floor(k / 2) (s + g) - g [k even],

so interval 0 is the border [-g, 0], interval 2i+1 is room i, interval 2i (0 < i < R) is a
gap, and interval 2R the far border [E, E + g], where E = R (s + g) - g is the side of the
floor plan. World coordinates (x, y): x along grid columns, y along grid rows, both in
[0, E] inside the maze (the top-down picture is drawn like an image, y downwards).

Everything here is pure ``jnp`` on scalars or small arrays (jit- and vmap-friendly).
"""

from __future__ import annotations

import jax.numpy as jnp


def extent(rooms: int, room_size, gap_size):
    """E = R (s + g) - g: the side of the square floor plan [0, E]^2."""
    return rooms * (room_size + gap_size) - gap_size


def boundary(k, room_size, gap_size):
    """b_k, the lower edge of interval k along an axis (module docstring); k may be an array."""
    k = jnp.asarray(k)
    period = room_size + gap_size
    return (k // 2) * period - gap_size * (1 - k % 2)


def interval_index(x, rooms: int, room_size, gap_size):
    """The interval k (0 .. 2R) containing coordinate x: with q = floor(x / (s + g)) and
    r = x - q (s + g), k = 2q + 1 + [r >= s], clipped to the grid. Points on a boundary
    belong to the interval above it."""
    period = room_size + gap_size
    q = jnp.floor(x / period)
    rem = x - q * period
    k = 2 * q.astype(jnp.int32) + 1 + (rem >= room_size).astype(jnp.int32)
    return jnp.clip(k, 0, 2 * rooms)


def rect_distance(px, py, x0, x1, y0, y1):
    """Euclidean distance from (px, py) to the axis-aligned rectangle [x0, x1] x [y0, y1]
    (0 inside)."""
    dx = jnp.maximum(jnp.maximum(x0 - px, px - x1), 0.0)
    dy = jnp.maximum(jnp.maximum(y0 - py, py - y1), 0.0)
    return jnp.sqrt(dx * dx + dy * dy)


# Wall cells a disc can touch lie within two intervals of its centre's interval along each
# axis while its radius is below the room size: reaching three intervals away would cross a
# whole room. A 5 x 5 neighbourhood therefore covers every wall the disc can overlap.
NEIGHBOURHOOD = 2


def wall_clearance(walls, px, py, room_size, gap_size):
    """Distance from the point (px, py) to the nearest wall cell of ``walls`` (2R+1, 2R+1),
    exact up to the room size (walls further away than that report at least it)."""
    rooms = (walls.shape[-1] - 1) // 2
    kx = interval_index(px, rooms, room_size, gap_size)
    ky = interval_index(py, rooms, room_size, gap_size)
    offsets = jnp.arange(-NEIGHBOURHOOD, NEIGHBOURHOOD + 1)
    cx = kx + offsets  # (5,)
    cy = ky + offsets
    inside_x = (cx >= 0) & (cx <= 2 * rooms)
    inside_y = (cy >= 0) & (cy <= 2 * rooms)
    cxc = jnp.clip(cx, 0, 2 * rooms)
    cyc = jnp.clip(cy, 0, 2 * rooms)
    x0, x1 = boundary(cxc, room_size, gap_size), boundary(cxc + 1, room_size, gap_size)
    y0, y1 = boundary(cyc, room_size, gap_size), boundary(cyc + 1, room_size, gap_size)
    dist = rect_distance(px, py, x0[None, :], x1[None, :], y0[:, None], y1[:, None])  # (5, 5)
    is_wall = walls[cyc[:, None], cxc[None, :]] & inside_y[:, None] & inside_x[None, :]
    far = jnp.asarray(room_size, jnp.float32)
    return jnp.minimum(jnp.min(jnp.where(is_wall, dist, far)), far)


def disc_collides(walls, px, py, radius, room_size, gap_size, box_xy, box_half):
    """True if the disc of ``radius`` at (px, py) overlaps a wall cell or the target box
    (the axis-aligned square of half side ``box_half`` at ``box_xy``). Touching counts as free."""
    hits_wall = wall_clearance(walls, px, py, room_size, gap_size) < radius
    box_dist = rect_distance(
        px, py, box_xy[0] - box_half, box_xy[0] + box_half, box_xy[1] - box_half, box_xy[1] + box_half
    )
    return hits_wall | (box_dist < radius)


def room_centre(room, rooms: int, room_size, gap_size):
    """World (x, y) of the centre of room index ``room`` = i R + j (row i, column j)."""
    i, j = room // rooms, room % rooms
    period = room_size + gap_size
    return jnp.stack([j * period + room_size / 2, i * period + room_size / 2]).astype(jnp.float32)


def wall_rectangles(walls, room_size, gap_size):
    """(x0, x1, y0, y1, is_wall) arrays of shape (2R+1, 2R+1): every grid cell's rectangle
    (for drawing and tests)."""
    n = walls.shape[-1]
    k = jnp.arange(n)
    lo, hi = boundary(k, room_size, gap_size), boundary(k + 1, room_size, gap_size)
    x0 = jnp.broadcast_to(lo[None, :], (n, n))
    x1 = jnp.broadcast_to(hi[None, :], (n, n))
    y0 = jnp.broadcast_to(lo[:, None], (n, n))
    y1 = jnp.broadcast_to(hi[:, None], (n, n))
    return x0, x1, y0, y1, jnp.asarray(walls, bool)


__all__ = [
    "NEIGHBOURHOOD",
    "boundary",
    "disc_collides",
    "extent",
    "interval_index",
    "rect_distance",
    "room_centre",
    "wall_clearance",
    "wall_rectangles",
]
