"""Visibility in a square window around the agent (partially observable grids).

Two rules, ``VISIBILITY_RULES`` (thesis, sec:calvin/experiments/partially_observable:
"ray-casting ... up to 2 cells away"; docs/reference.md#planners: a 5x5 window, radius 2,
"shadow-casting occlusion"). Cells are unit squares centred on
integer coordinates; cells outside the map count as walls; walls can be seen (they only hide
what lies behind them).

- ``"ray"`` (default; the thesis' wording): a cell t is visible iff no wall lies strictly
  between the agent's cell a and t, i.e. in an open square that the segment between the
  centres of a and t passes through (a segment through a grid corner touches none of the
  cells that share it, so a diagonal neighbour is always visible). The blockers are
  computed once, exactly (rational arithmetic), from the parameters at which the segment
  crosses the grid lines (``blocker_table``).
- ``"shadow"`` (the CALVIN reference code's angular shadow casting, ``shadow_window``): the
  window is scanned ring by ring (Chebyshev distance n = 1 .. R), separately in each of the
  four 90-degree sectors facing a side of the square. Each sector keeps a list of open
  angular intervals (slopes lateral / depth in [-1, 1]), initially the whole sector. Ring n
  is visited twice, at its inner and outer edge (depth u = n - 1/2, n + 1/2): every ring
  cell that an open interval reaches at depth u is seen, and the intervals are cut to the
  angular spans of the free cells among them (a wall closes the interval at its near edge,
  the next free cell opens one at its near edge). So a diagonal neighbour is hidden behind
  both orthogonal ones, and a cell two rows ahead and one column aside is hidden by the wall
  straight ahead, or by the diagonal wall together with the cell beside the target. In a
  perfect maze it shows more of the passage gaps at radius 2 and hides the always-wall
  pillar diagonal to a corridor cell.

Both rules are monotone (another wall never reveals a cell), so each is a static list of
*hiding sets* per window cell (``hiding_sets``): t is visible iff no set is all walls. The
ray rule's sets are single cells; the shadow rule's are one or two cells at radius 2,
found by enumerating wall sets with ``shadow_window``. The environments evaluate them on
bit-packed rows (``window_visibility_rows``): a few masks and compares per cell.
"""

from __future__ import annotations

import functools
import itertools
import math
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np

from jaxplan.errors import ConfigError

DEFAULT_RADIUS = 2
VISIBILITY_RULES = ("ray", "shadow")
DEFAULT_RULE = "ray"
MAX_HIDING_SET = 3  # the shadow rule's hiding sets are enumerated up to this size ...
MAX_SHADOW_RADIUS = 2  # ... which is checked to be complete (tests) up to this radius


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


def checked_rule(rule: str, radius: int | None = None) -> str:
    """``rule`` if it is one of ``VISIBILITY_RULES``, else a one-line ``ConfigError``; with a
    ``radius``, also a ValueError where the rule does not support it (shadow: radius <=
    ``MAX_SHADOW_RADIUS``)."""
    if rule not in VISIBILITY_RULES:
        raise ConfigError(f"unknown visibility rule {rule!r}; allowed: {', '.join(VISIBILITY_RULES)}")
    if rule == "shadow" and radius is not None and radius > MAX_SHADOW_RADIUS:
        raise ValueError(f"the shadow visibility rule supports view radius <= {MAX_SHADOW_RADIUS}, got {radius}")
    return rule


def shadow_window(walls: np.ndarray, radius: int = DEFAULT_RADIUS) -> np.ndarray:
    """The "shadow" rule (module docstring) on one (S, S) bool window of walls centred on
    the agent (S = 2 radius + 1), in exact rational arithmetic: (S, S) bool visible."""
    walls = np.asarray(walls, bool)
    size = 2 * radius + 1
    if walls.shape != (size, size):
        raise ValueError(f"shadow_window needs a ({size}, {size}) window, got {walls.shape}")
    visible = np.zeros((size, size), bool)
    visible[radius, radius] = True
    half = Fraction(1, 2)
    # each sector: the unit step in depth (towards its side) and the lateral unit step
    for (ddr, ddc), (ldr, ldc) in (((1, 0), (0, 1)), ((-1, 0), (0, 1)), ((0, 1), (1, 0)), ((0, -1), (1, 0))):
        intervals = [(Fraction(-1), Fraction(1))]
        for n in range(1, radius + 1):
            for depth in (n - half, n + half):
                cut = []
                for low, high in intervals:
                    # ring cells i = 0 .. 2n at lateral offset i - n, spanning [i - n - 1/2, i - n + 1/2]
                    first = max(0, math.floor(n + half + depth * low))
                    stop = min(2 * n + 1, math.ceil(n + half + depth * high))
                    start = None
                    for i in range(first, stop):
                        r = radius + n * ddr + (i - n) * ldr
                        c = radius + n * ddc + (i - n) * ldc
                        near = (i - n - half) / depth
                        visible[r, c] = True
                        if not walls[r, c]:
                            if start is None:
                                start = max(low, near)
                        elif start is not None:
                            cut.append((start, min(high, near)))
                            start = None
                    if start is not None:
                        cut.append((start, high))
                intervals = cut
    return visible


@functools.lru_cache(maxsize=None)
def hiding_sets(rule: str = DEFAULT_RULE, radius: int = DEFAULT_RADIUS) -> tuple[tuple[tuple[int, ...], ...], ...]:
    """Per window cell t (row-major index), the minimal sets of window cells (row-major
    indices) whose being walls hides t; t is visible iff none of its sets is all walls.

    ray: the single cells of ``blocker_table``. shadow: every set of at most
    ``MAX_HIDING_SET`` cells that hides t under ``shadow_window`` with no smaller such set
    inside it (tests check that these sets reproduce ``shadow_window`` on random windows).
    """
    checked_rule(rule, radius)
    size = 2 * radius + 1
    if rule == "ray":
        table = blocker_table(radius)
        return tuple(tuple((int(b),) for b in np.flatnonzero(table[t])) for t in range(size * size))
    centre = radius * size + radius
    others = [c for c in range(size * size) if c != centre]
    found: list[list[tuple[int, ...]]] = [[] for _ in range(size * size)]
    for k in range(1, MAX_HIDING_SET + 1):
        for cells in itertools.combinations(others, k):
            walls = np.zeros(size * size, bool)
            walls[list(cells)] = True
            hidden = ~shadow_window(walls.reshape(size, size), radius).reshape(-1)
            for t in np.flatnonzero(hidden):
                if not any(set(h) <= set(cells) for h in found[t]):
                    found[t].append(cells)
    return tuple(tuple(f) for f in found)


def window_visibility(wall_window: jax.Array, radius: int = DEFAULT_RADIUS, rule: str = DEFAULT_RULE) -> jax.Array:
    """Visibility (..., S, S) bool of (..., S, S) windows of walls centred on the agent:
    visible[t] = not any_{h in hiding_sets[t]} all_{b in h} wall[b]."""
    size = 2 * radius + 1
    walls = jnp.asarray(wall_window, bool).reshape(*wall_window.shape[:-2], size * size)
    cells = []
    for sets in hiding_sets(rule, radius):
        hidden = jnp.zeros(walls.shape[:-1], bool)
        for h in sets:
            term = walls[..., h[0]]
            for b in h[1:]:
                term = term & walls[..., b]
            hidden = hidden | term
        cells.append(~hidden)
    return jnp.stack(cells, axis=-1).reshape(*wall_window.shape[:-2], size, size)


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


def visible_window(
    walls: jax.Array, pos: jax.Array, radius: int = DEFAULT_RADIUS, rule: str = DEFAULT_RULE
) -> jax.Array:
    """(H, W) bool: the map cells within Chebyshev distance ``radius`` of ``pos`` that are
    visible from ``pos`` under ``rule`` (module docstring). jit/vmap friendly."""
    walls = jnp.asarray(walls, bool)
    pos = jnp.asarray(pos, jnp.int32)
    H, W = walls.shape
    vis = window_visibility(wall_window(walls, pos, radius), radius, rule)
    padded = jnp.zeros((H + 2 * radius, W + 2 * radius), bool)
    # In padded coordinates the window's top-left corner is (r, c): never clamped.
    padded = jax.lax.dynamic_update_slice(padded, vis, (pos[0], pos[1]))
    return padded[radius : radius + H, radius : radius + W]


# Bit-packed form (``envs.bits``, used by the environments): a window row is a uint32 whose
# bit j is window column j, so a (S, S) window is S words and one cell test is a mask and
# compare.
@functools.lru_cache(maxsize=None)
def row_hiding_masks(rule: str = DEFAULT_RULE, radius: int = DEFAULT_RADIUS) -> tuple:
    """``hiding_sets`` as bit-row masks: per window cell, (single, sets) where single is a
    (S,) uint32 mask per window row of the cells that hide it alone, and sets lists the
    larger hiding sets, each as (row, mask) pairs (bit j of a mask: window column j)."""
    size = 2 * radius + 1
    out = []
    for sets in hiding_sets(rule, radius):
        single = np.zeros(size, np.uint32)
        multi = []
        for h in sets:
            if len(h) == 1:
                single[h[0] // size] |= np.uint32(1 << (h[0] % size))
                continue
            rows: dict[int, int] = {}
            for b in h:
                rows[b // size] = rows.get(b // size, 0) | (1 << (b % size))
            multi.append(tuple(sorted(rows.items())))
        single.setflags(write=False)
        out.append((single, tuple(multi)))
    return tuple(out)


def window_visibility_rows(wall_rows: jax.Array, radius: int = DEFAULT_RADIUS, rule: str = DEFAULT_RULE) -> jax.Array:
    """``window_visibility`` on bit rows: (..., S) uint32 window walls -> (..., S) uint32
    visible bits (bit j of row i: window cell (i, j) is visible). Unrolled over the static
    masks of ``row_hiding_masks``; elementwise, no gathers."""
    size = 2 * radius + 1
    masks = row_hiding_masks(rule, radius)
    rows = [wall_rows[..., i] for i in range(size)]
    out = []
    for i in range(size):
        bits = jnp.zeros(wall_rows.shape[:-1], jnp.uint32)
        for j in range(size):
            single, multi = masks[i * size + j]
            clear = jnp.ones(wall_rows.shape[:-1], bool)
            for k in range(size):
                if single[k]:
                    clear = clear & ((rows[k] & jnp.uint32(single[k])) == 0)
            for term in multi:
                hidden = None
                for k, m in term:
                    t = (rows[k] & jnp.uint32(m)) == jnp.uint32(m)
                    hidden = t if hidden is None else hidden & t
                clear = clear & ~hidden
            bits = bits | jnp.where(clear, jnp.uint32(1 << j), jnp.uint32(0))
        out.append(bits)
    return jnp.stack(out, axis=-1)
