"""Visibility (envs.visibility): the ray rule against an independent sampled-segment check;
the shadow rule (the CALVIN reference's angular shadow casting) against its exact definition
(``shadow_window``), hand-checked cases, symmetry and monotonicity."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.bits import pack_rows
from envs.visibility import (
    blocker_table,
    hiding_sets,
    shadow_window,
    visible_window,
    window_visibility,
    window_visibility_rows,
)

RADIUS = 2
EDGE_EPS = 1e-6
SAMPLES = 2001  # pieces of a segment inside one open square are >= 1/4 of it long


def sampled_line_of_sight(walls: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """True iff no point sampled on the segment between the centres of cells a and b lies
    strictly inside a wall cell other than a and b (points within EDGE_EPS of a cell edge
    are ignored: they touch the edge or corner, not the open square)."""
    t = np.linspace(0.0, 1.0, SAMPLES)
    points = np.asarray(a, float)[None, :] + t[:, None] * (np.asarray(b, float) - np.asarray(a, float))[None, :]
    cells = np.floor(points + 0.5).astype(int)
    dist_to_edge = np.abs(points - (cells - 0.5))
    dist_to_edge = np.minimum(dist_to_edge, np.abs(points - (cells + 0.5))).min(axis=1)
    interior = dist_to_edge > EDGE_EPS
    H, W = walls.shape
    inside_map = (cells[:, 0] >= 0) & (cells[:, 0] < H) & (cells[:, 1] >= 0) & (cells[:, 1] < W)
    endpoint = np.all(cells == np.asarray(a), axis=1) | np.all(cells == np.asarray(b), axis=1)
    check = interior & inside_map & ~endpoint
    return not walls[cells[check, 0], cells[check, 1]].any()


def reference_visible(walls: np.ndarray, pos: tuple[int, int], radius: int = RADIUS) -> np.ndarray:
    H, W = walls.shape
    out = np.zeros((H, W), bool)
    for r in range(max(0, pos[0] - radius), min(H, pos[0] + radius + 1)):
        for c in range(max(0, pos[1] - radius), min(W, pos[1] + radius + 1)):
            out[r, c] = sampled_line_of_sight(walls, pos, (r, c))
    return out


visible_jit = jax.jit(lambda walls, pos: visible_window(walls, pos, rule="ray"))


@settings(deadline=None, max_examples=40)
@given(seed=st.integers(0, 2**31 - 1), density=st.floats(0.1, 0.6))
def test_visibility_matches_sampled_segments(seed: int, density: float) -> None:
    """Visible <=> the segment between centres crosses no wall interior (both directions:
    never through walls, and every cell in the open is seen). One map shape (one compile);
    positions anywhere, borders included."""
    rng = np.random.default_rng(seed)
    walls = rng.random((8, 9)) < density
    for _ in range(6):
        pos = (int(rng.integers(8)), int(rng.integers(9)))
        got = np.asarray(visible_jit(jnp.asarray(walls), jnp.asarray(pos)))
        np.testing.assert_array_equal(got, reference_visible(walls, pos), err_msg=f"pos {pos}\n{walls.astype(int)}")


def test_open_field_sees_the_whole_window_clipped_to_the_map() -> None:
    walls = np.zeros((8, 9), bool)
    for pos in [(3, 3), (0, 0), (7, 8), (1, 7)]:
        got = np.asarray(visible_jit(jnp.asarray(walls), jnp.asarray(pos)))
        rows, cols = np.indices(walls.shape)
        expected = (np.abs(rows - pos[0]) <= RADIUS) & (np.abs(cols - pos[1]) <= RADIUS)
        np.testing.assert_array_equal(got, expected)


def test_walls_are_seen_and_hide_what_is_behind() -> None:
    walls = np.zeros((5, 5), bool)
    walls[2, 3] = True  # right of the centre
    got = np.asarray(visible_window(walls, jnp.asarray((2, 2)), rule="ray"))
    assert got[2, 3]  # the wall itself
    # (2,2)->(2,4) crosses (2,3); (2,2)->(1,4) crosses (1,3) and (2,3); (2,2)->(0,4) only (1,3).
    assert not got[2, 4] and not got[1, 4] and not got[3, 4]
    assert got[0, 4] and got[4, 4]
    assert got.sum() == 25 - 3


def test_diagonal_neighbour_seen_past_two_walls() -> None:
    """A segment through a grid corner touches no open square: the corner cells don't block."""
    walls = np.zeros((5, 5), bool)
    walls[1, 2] = walls[2, 1] = True
    got = np.asarray(visible_window(walls, jnp.asarray((2, 2)), rule="ray"))
    assert got[1, 1] and got[0, 0]  # (0, 0) is blocked only by (1, 1), which is free
    assert not got[0, 2] and not got[2, 0]


@pytest.mark.parametrize("rule", ["ray", "shadow"])
def test_bit_rows_match_the_table(rule: str) -> None:
    """The packed form used by the environments equals the dense form."""
    rng = np.random.default_rng(0)
    size = 2 * RADIUS + 1
    windows = rng.random((3000, size, size)) < 0.4
    expected = np.asarray(window_visibility(jnp.asarray(windows), RADIUS, rule))
    rows = (windows * (1 << np.arange(size))).sum(-1).astype(np.uint32)
    bits = np.asarray(window_visibility_rows(jnp.asarray(rows), RADIUS, rule))
    got = (bits[..., None] >> np.arange(size, dtype=np.uint32)) & 1
    np.testing.assert_array_equal(got.astype(bool), expected)


def test_ray_hiding_sets_are_the_blocker_table() -> None:
    table = blocker_table(RADIUS)
    for t, sets in enumerate(hiding_sets("ray", RADIUS)):
        assert sorted(b for (b,) in sets) == list(np.flatnonzero(table[t]))


# ----------------------------------------------------------------------------- shadow rule


@pytest.mark.parametrize("radius", [1, 2])
def test_shadow_hiding_sets_reproduce_the_definition(radius: int) -> None:
    """The static hiding sets (what the environments evaluate) give exactly
    ``shadow_window`` on random windows of every wall density, the centre kept free."""
    rng = np.random.default_rng(radius)
    size = 2 * radius + 1
    windows = rng.random((1500, size, size)) < rng.uniform(0.05, 0.9, (1500, 1, 1))
    windows[:, radius, radius] = False
    got = np.asarray(jax.jit(lambda w: window_visibility(w, radius, "shadow"))(jnp.asarray(windows)))
    for w, g in zip(windows, got):
        np.testing.assert_array_equal(g, shadow_window(w, radius), err_msg=f"\n{w.astype(int)}")


def test_shadow_rule_is_limited_to_the_checked_radius() -> None:
    with pytest.raises(ValueError, match="radius <= 2"):
        hiding_sets("shadow", 3)


def _window(*walls: tuple[int, int]) -> np.ndarray:
    """A 5x5 window with walls at the given offsets from the centre."""
    w = np.zeros((5, 5), bool)
    for dr, dc in walls:
        w[2 + dr, 2 + dc] = True
    return w


def _seen(*walls: tuple[int, int]) -> callable:
    vis = shadow_window(_window(*walls))
    return lambda dr, dc: bool(vis[2 + dr, 2 + dc])


def test_shadow_hand_cases() -> None:
    """Cases read off the reference's angular shadow casting (radius 2)."""
    assert shadow_window(_window()).all()  # open field: the whole window
    # a diagonal neighbour is hidden only behind both orthogonal neighbours
    assert _seen((-1, 0))(-1, -1) and _seen((0, -1))(-1, -1)
    assert not _seen((-1, 0), (0, -1))(-1, -1)
    # the wall straight ahead is seen and hides the cell behind it and the two beside that
    seen = _seen((-1, 0))
    assert seen(-1, 0) and not seen(-2, 0) and not seen(-2, -1) and not seen(-2, 1)
    assert seen(-2, -2) and seen(-2, 2)
    # a diagonal wall alone hides the corner behind it but not the cells beside the corner
    seen = _seen((-1, -1))
    assert not seen(-2, -2) and seen(-2, -1) and seen(-1, -2)
    # ... together with the cell next to the target it does (the ray rule needs neither)
    assert not _seen((-1, -1), (-2, 0))(-2, -1)
    assert _seen((-1, -1), (-2, 0))(-1, -2)
    assert not _seen((-1, -2), (-1, 0))(-2, -2)
    # a cell at radius 2 never hides another
    assert _seen((-2, -1))(-2, -2) and _seen((-2, 0))(-2, -1)


@settings(deadline=None, max_examples=60)
@given(seed=st.integers(0, 2**31 - 1), density=st.floats(0.05, 0.8))
def test_shadow_is_symmetric_and_monotone(seed: int, density: float) -> None:
    """Rotating or mirroring the window rotates or mirrors what is seen, and one more wall
    never reveals a cell (walls are seen: only the cells they hide go)."""
    rng = np.random.default_rng(seed)
    w = rng.random((5, 5)) < density
    w[2, 2] = False
    vis = shadow_window(w)
    for k in range(4):
        for flip in (False, True):
            t = (lambda x: np.rot90(np.fliplr(x) if flip else x, k))
            np.testing.assert_array_equal(shadow_window(t(w)), t(vis))
    free = np.argwhere(~w)
    r, c = free[rng.integers(len(free))]
    if (r, c) != (2, 2):
        more = w.copy()
        more[r, c] = True
        assert not (shadow_window(more) & ~vis).any()


def test_pack_rows_pads_with_walls() -> None:
    rng = np.random.default_rng(1)
    walls = rng.random((2, 6, 9)) < 0.5
    packed = np.asarray(pack_rows(jnp.asarray(walls), 2))
    assert packed.shape == (2, 10) and packed.dtype == np.uint32
    bits = ((packed[..., None] >> np.arange(13, dtype=np.uint32)) & 1).astype(bool)
    np.testing.assert_array_equal(bits[:, 2:-2, 2:-2], walls)
    assert bits[:, :2].all() and bits[:, -2:].all() and bits[:, :, :2].all() and bits[:, :, -2:].all()
