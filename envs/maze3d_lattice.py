"""The planning lattice of the 3D mazes and its shortest-path oracle (thesis,
sec:calvin/experiments/miniworld: "planning happens on a fine discretisation of the state
space (30 x 30 for small mazes and 80 x 80 for large ones, with 8 orientations)").

Lattice. ``planning_grid(params)`` covers the floor plan [0, E]^2 with N x N square cells
of side c = E / N (N = ``params.lattice_size``): cell (i, j) (row i along y, column j along
x) is [j c, (j + 1) c) x [i c, (i + 1) c). Orientation o in 0..7 is the direction
``envs.grid.MOVES[o]`` = (drow, dcol), i.e. heading theta_o = pi / 2 - o pi / 4, so that a
left turn (theta decreasing, ``envs.maze3d``) is o + 1 as in the embodied grid. A pose maps
to the cell containing (x, y) and the nearest orientation.

Maps of a layout (walls (2R+1, 2R+1)):

* ``free_space``: the true free-space map, True where the lattice cell overlaps no wall
  (cells are half-open squares, walls closed rectangles that share only boundaries with
  free space, so a cell touching a wall along an edge is free);
* ``traversable``: True where the agent's disc centred on the cell centre overlaps no wall
  and not the target box (the configuration space sampled at the centres);
* ``clearance``: distance from each cell centre to the nearest wall.

Oracle (the expert's planner, thesis sec:calvin "Expert trajectory generation": cost 1 per
move plus an added cost near obstacles). States (o, i, j) with (i, j) ``occupiable`` (the
agent's centre may lie in the cell; every traversable cell is occupiable); actions forward
(to (o, (i, j) + k MOVES[o]) for k = k_o = max(1, round(forward_step / (c |MOVES[o]|))),
and a short forward with k = max(1, k_o - 1): the continuous step lands between the two,
and with one lattice step size only, forward moves would keep the parity of (i, j) and
split the lattice into disconnected sub-lattices; legal when the destination and the cells
passed on the way are traversable), turn right (o - 1), turn left (o + 1), each costing 1,
plus ``near_cost``
for a forward move into a cell whose clearance is below ``agent_radius + near_margin``;
done is free and legal on the goal cells: traversable cells whose centre lies within
``success_radius - c / sqrt(2)`` of the target (so every point of the cell is within
``success_radius``). ``lattice_distances`` solves it to the fixed point with
``jaxplan.kernels.grid.plain_value_iteration`` (Bellman-Ford from V = -BIG, values clamped
at -BIG so that states that cannot reach the goal converge too).
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from envs import grid
from envs.maze3d_geometry import boundary, extent, interval_index, rect_distance, wall_clearance
from jaxplan.kernels.grid import plain_value_iteration

NUM_ORIENTATIONS = grid.NUM_ORIENTATIONS
UNREACHABLE = -1e6  # V of unreachable states (its negation is the distance's "infinity")
# Lattice actions, in this order (indices into the oracle's Q): the continuous forward step
# lands between the long and the short lattice move (module docstring).
LATTICE_FORWARD, LATTICE_FORWARD_SHORT, LATTICE_TURN_RIGHT, LATTICE_TURN_LEFT, LATTICE_DONE = range(5)
BACKUPS_PER_CHECK = 16  # backups between convergence checks of the oracle's fixed point
DEFAULT_NEAR_MARGIN = 0.35
DEFAULT_NEAR_COST = 1.0


@dataclasses.dataclass(frozen=True)
class PlanningGrid:
    """The lattice of a ``Maze3DParams`` (module docstring); a frozen, hashable dataclass of
    Python values, so a grid can be closed over or passed as a static argument. Build it with ``planning_grid``."""

    size: int
    rooms: int
    cell: float
    room_size: float
    gap_size: float
    agent_radius: float
    box_half: float
    success_radius: float
    step_cells: tuple  # k_o per orientation
    orientations: int = NUM_ORIENTATIONS

    # ------------------------------------------------------------- poses <-> lattice
    def cell_of(self, xy: jax.Array) -> jax.Array:
        """(i, j) int32 of world points (..., 2) = (x, y), clipped to the lattice."""
        xy = jnp.asarray(xy, jnp.float32)
        j = jnp.clip(jnp.floor(xy[..., 0] / self.cell), 0, self.size - 1).astype(jnp.int32)
        i = jnp.clip(jnp.floor(xy[..., 1] / self.cell), 0, self.size - 1).astype(jnp.int32)
        return jnp.stack([i, j], axis=-1)

    def orientation_of(self, theta: jax.Array) -> jax.Array:
        """The orientation o nearest to heading theta: round((pi/2 - theta) / (pi/4)) mod 8."""
        o = jnp.round((jnp.pi / 2 - jnp.asarray(theta, jnp.float32)) / (2 * jnp.pi / self.orientations))
        return (o.astype(jnp.int32) % self.orientations).astype(jnp.int32)

    def state_of(self, pose: jax.Array) -> jax.Array:
        """(o, i, j) int32 of poses (..., 3) = (x, y, theta)."""
        pose = jnp.asarray(pose, jnp.float32)
        o = self.orientation_of(pose[..., 2])
        return jnp.concatenate([o[..., None], self.cell_of(pose[..., :2])], axis=-1)

    def heading(self, o: jax.Array) -> jax.Array:
        """theta_o = pi/2 - o 2pi/8, wrapped to [-pi, pi)."""
        theta = jnp.pi / 2 - jnp.asarray(o, jnp.float32) * (2 * jnp.pi / self.orientations)
        return (theta + jnp.pi) % (2 * jnp.pi) - jnp.pi

    def centres(self) -> jax.Array:
        """(N, N, 2) world (x, y) of the cell centres."""
        c = (jnp.arange(self.size, dtype=jnp.float32) + 0.5) * self.cell
        return jnp.stack(jnp.broadcast_arrays(c[None, :], c[:, None]), axis=-1)

    def pose_of(self, state: jax.Array) -> jax.Array:
        """(x, y, theta) of lattice states (..., 3) = (o, i, j): the cell centre and theta_o."""
        state = jnp.asarray(state, jnp.int32)
        x = (state[..., 2].astype(jnp.float32) + 0.5) * self.cell
        y = (state[..., 1].astype(jnp.float32) + 0.5) * self.cell
        return jnp.stack([x, y, self.heading(state[..., 0])], axis=-1)

    # ------------------------------------------------------------- maps of a layout
    def free_space(self, walls: jax.Array) -> jax.Array:
        """(N, N) bool: the lattice cell overlaps no wall cell of ``walls`` (module docstring)."""
        edges = jnp.arange(self.size, dtype=jnp.float32) * self.cell
        lo = interval_index(edges, self.rooms, self.room_size, self.gap_size)  # (N,)
        n = walls.shape[-1]
        # A cell (side c) overlaps intervals lo .. lo + m - 1 with m <= 3 + c / g; take enough.
        span = 3 + int(math.ceil(self.cell / max(self.gap_size, 1e-6)))
        k = lo[:, None] + jnp.arange(span)[None, :]  # (N, span)
        upper = edges[:, None] + self.cell
        overlaps = (k < n) & (boundary(k, self.room_size, self.gap_size) < upper)  # (N, span)
        kc = jnp.clip(k, 0, n - 1)
        w = jnp.asarray(walls, bool)[kc[:, None, :, None], kc[None, :, None, :]]  # (Ny, Nx, span, span)
        hit = w & overlaps[:, None, :, None] & overlaps[None, :, None, :]
        return ~jnp.any(hit, axis=(-2, -1))

    def clearance(self, walls: jax.Array) -> jax.Array:
        """(N, N) float32: distance from each cell centre to the nearest wall (capped at the room size)."""
        c = self.centres().reshape(-1, 2)
        d = jax.vmap(lambda p: wall_clearance(walls, p[0], p[1], self.room_size, self.gap_size))(c)
        return d.reshape(self.size, self.size)

    def traversable(self, walls: jax.Array, target: jax.Array) -> jax.Array:
        """(N, N) bool: the agent's disc at the cell centre overlaps no wall and not the box."""
        c = self.centres()
        h = self.box_half
        box = rect_distance(c[..., 0], c[..., 1], target[0] - h, target[0] + h, target[1] - h, target[1] + h)
        return (self.clearance(walls) >= self.agent_radius) & (box >= self.agent_radius)

    def occupiable(self, walls: jax.Array, target: jax.Array) -> jax.Array:
        """(N, N) bool: cells the agent's centre can be in: some point of the cell is at least
        the agent's radius from every wall and from the box. Checked at the centre with the
        radius less half the cell's diagonal, which every such cell passes (a superset: the
        oracle's source states)."""
        c = self.centres()
        h = self.box_half
        r = self.agent_radius - self.cell / math.sqrt(2.0)
        box = rect_distance(c[..., 0], c[..., 1], target[0] - h, target[0] + h, target[1] - h, target[1] + h)
        return (self.clearance(walls) >= r) & (box >= r)

    def goal(self, walls: jax.Array, target: jax.Array) -> jax.Array:
        """(N, N) bool: traversable cells entirely within ``success_radius`` of the target."""
        c = self.centres()
        d = jnp.linalg.norm(c - jnp.asarray(target, jnp.float32), axis=-1)
        return self.traversable(walls, target) & (d <= self.success_radius - self.cell / math.sqrt(2.0))

    # ------------------------------------------------------------- transitions
    def forward_cells(self, short: bool = False) -> tuple:
        """Cells per forward move and orientation: k_o, or max(1, k_o - 1) for the short move."""
        return tuple(max(1, k - 1) for k in self.step_cells) if short else tuple(self.step_cells)

    def forward_offsets(self, short: bool = False) -> np.ndarray:
        """(8, 2) int (drow, dcol) of a (long or short) forward move per orientation."""
        moves = grid.MOVES[: self.orientations]
        return moves * np.asarray(self.forward_cells(short), np.int32)[:, None]

    def lattice_moves(self) -> tuple:
        """The oracle's moves for ``plain_value_iteration``: moves[a][o] = (o', dr, dc)."""
        O = self.orientations
        long, short = self.forward_offsets(), self.forward_offsets(short=True)
        forward = tuple((o, int(long[o, 0]), int(long[o, 1])) for o in range(O))
        forward_short = tuple((o, int(short[o, 0]), int(short[o, 1])) for o in range(O))
        right = tuple(((o - 1) % O, 0, 0) for o in range(O))
        left = tuple(((o + 1) % O, 0, 0) for o in range(O))
        return (forward, forward_short, right, left, None)


def planning_grid(params) -> PlanningGrid:
    """The lattice of ``params`` (a concrete ``envs.maze3d.Maze3DParams``: its values fix the
    static cell size and forward step)."""
    N = int(params.lattice_size)
    E = float(extent(params.rooms, float(params.room_size), float(params.gap_size)))
    cell = E / N
    step = float(params.forward_step)
    lengths = np.sqrt((grid.MOVES[:NUM_ORIENTATIONS] ** 2).sum(axis=1))
    step_cells = tuple(max(1, int(round(step / (cell * float(l))))) for l in lengths)
    return PlanningGrid(
        size=N, rooms=int(params.rooms), cell=cell, room_size=float(params.room_size),
        gap_size=float(params.gap_size), agent_radius=float(params.agent_radius),
        box_half=float(params.box_size) / 2.0, success_radius=float(params.success_radius),
        step_cells=step_cells,
    )


def _shift(x: jax.Array, dr: int, dc: int, fill) -> jax.Array:
    """y[..., i, j] = x[..., i + dr, j + dc], ``fill`` outside."""
    H, W = x.shape[-2:]
    p = max(abs(dr), abs(dc))
    pad = [(0, 0)] * (x.ndim - 2) + [(p, p), (p, p)]
    xp = jnp.pad(x, pad, constant_values=fill)
    return xp[..., p + dr : p + dr + H, p + dc : p + dc + W]


def forward_legality(lattice: PlanningGrid, start: jax.Array, traversable: jax.Array, near: jax.Array,
                     near_cost: float, short: bool) -> tuple[jax.Array, jax.Array]:
    """(legal, cost), each (8, N, N), of the long or short forward move: legal from ``start``
    cells when every cell passed and the destination are traversable; cost 1, plus
    ``near_cost`` into a ``near`` cell."""
    moves = grid.MOVES[: lattice.orientations]
    legal, cost = [], []
    for o, k in enumerate(lattice.forward_cells(short)):
        dr, dc = int(moves[o, 0]), int(moves[o, 1])
        ok = start
        for step in range(1, k + 1):  # every cell passed, the destination last
            ok = ok & _shift(traversable, dr * step, dc * step, False)
        legal.append(ok)
        cost.append(1.0 + near_cost * _shift(near, dr * k, dc * k, True).astype(jnp.float32))
    return jnp.stack(legal), jnp.stack(cost)


def lattice_problem(lattice: PlanningGrid, walls: jax.Array, target: jax.Array,
                    near_margin: float = DEFAULT_NEAR_MARGIN, near_cost: float = DEFAULT_NEAR_COST):
    """(legal (5, 8, N, N) bool, cost (5, 8, N, N) float32, goal (N, N) bool) of the oracle
    (module docstring); actions ``LATTICE_*``."""
    trav = lattice.traversable(walls, target)
    near = lattice.clearance(walls) < lattice.agent_radius + near_margin
    start = lattice.occupiable(walls, target)
    goal = lattice.goal(walls, target)
    O = lattice.orientations
    legal_long, cost_long = forward_legality(lattice, start, trav, near, near_cost, short=False)
    legal_short, cost_short = forward_legality(lattice, start, trav, near, near_cost, short=True)
    turn = jnp.broadcast_to(start, (O,) + trav.shape)
    legal = jnp.stack([legal_long, legal_short, turn, turn, jnp.broadcast_to(goal, (O,) + goal.shape)])
    ones = jnp.ones((O,) + trav.shape, jnp.float32)
    cost = jnp.stack([cost_long, cost_short, ones, ones, 0.0 * ones])
    return legal, cost, goal


@partial(jax.jit, static_argnames=("lattice",))
def lattice_distances(lattice: PlanningGrid, walls: jax.Array, target: jax.Array,
                      near_margin: float = DEFAULT_NEAR_MARGIN, near_cost: float = DEFAULT_NEAR_COST) -> jax.Array:
    """(8, N, N) float32: the oracle's cost-to-go from every lattice state (inf where the goal
    cannot be reached), by fixed-point value iteration (module docstring)."""
    legal, cost, _ = lattice_problem(lattice, walls, target, near_margin, near_cost)
    O, N = lattice.orientations, lattice.size
    moves = lattice.lattice_moves()

    def chunk(V):
        # Clamping keeps states that cannot reach the goal (turning in place forever lowers
        # their value by one per backup) at UNREACHABLE, so the loop stops at the fixed point.
        V, _ = plain_value_iteration(moves, None, -cost, 1.0, BACKUPS_PER_CHECK, legal=legal, v0=V)
        return jnp.maximum(V, UNREACHABLE)

    def cond(carry):
        V_prev, V, k = carry
        return jnp.any(V != V_prev) & (k < O * N * N)

    def body(carry):
        _, V, k = carry
        return V, chunk(V), k + BACKUPS_PER_CHECK

    V0 = jnp.full((O, N, N), UNREACHABLE, jnp.float32)
    _, V, _ = jax.lax.while_loop(cond, body, (V0, chunk(V0), BACKUPS_PER_CHECK))
    return jnp.where(V > UNREACHABLE / 2, -V, jnp.inf).astype(jnp.float32)


__all__ = [
    "DEFAULT_NEAR_COST", "DEFAULT_NEAR_MARGIN", "LATTICE_DONE", "LATTICE_FORWARD",
    "LATTICE_FORWARD_SHORT", "LATTICE_TURN_LEFT", "LATTICE_TURN_RIGHT", "NUM_ORIENTATIONS",
    "PlanningGrid", "forward_legality", "lattice_distances", "lattice_problem", "planning_grid",
]
