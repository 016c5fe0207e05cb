"""Wilson mazes (perfect, uniform over spanning trees) and obstacle maps."""

from __future__ import annotations

import itertools
from collections import Counter, deque

import jax
import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings, strategies as st

from envs.maze import obstacle_map, wilson_maze


def _mazes(seed: int, count: int, h: int, w: int) -> np.ndarray:
    keys = jax.random.split(jax.random.PRNGKey(seed), count)
    return np.asarray(jax.vmap(lambda k: wilson_maze(k, h, w))(keys))


def _free_graph(walls: np.ndarray):
    """Free cells and their 4-neighbour edges (each edge once)."""
    H, W = walls.shape
    nodes = [(r, c) for r in range(H) for c in range(W) if not walls[r, c]]
    edges = [
        ((r, c), (r + dr, c + dc))
        for r, c in nodes
        for dr, dc in ((1, 0), (0, 1))
        if r + dr < H and c + dc < W and not walls[r + dr, c + dc]
    ]
    return nodes, edges


def _connected(nodes, edges) -> bool:
    adj = {n: [] for n in nodes}
    for a, b in edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, queue = {nodes[0]}, deque([nodes[0]])
    while queue:
        for nb in adj[queue.popleft()]:
            if nb not in seen:
                seen.add(nb)
                queue.append(nb)
    return len(seen) == len(nodes)


def _assert_perfect(walls: np.ndarray, h: int, w: int) -> None:
    H, W = walls.shape
    assert (H, W) == (2 * h + 1, 2 * w + 1)
    assert walls[0].all() and walls[-1].all() and walls[:, 0].all() and walls[:, -1].all()
    assert not walls[1::2, 1::2].any(), "every lattice cell is free"
    assert walls[::2, ::2].all(), "(even, even) cells are walls"
    nodes, edges = _free_graph(walls)
    assert len(nodes) == 2 * h * w - 1  # h*w cells + (h*w - 1) passages
    assert len(edges) == len(nodes) - 1, "a tree: no cycles"
    assert _connected(nodes, edges)


def test_7x7_maze_is_the_thesis_15x15_grid():
    for walls in _mazes(0, 64, 7, 7):
        _assert_perfect(walls, 7, 7)
        assert (~walls).sum() == 97


@pytest.mark.parametrize("h,w", [(1, 1), pytest.param(5, 2, marks=pytest.mark.slow), pytest.param(4, 6, marks=pytest.mark.slow)])
def test_mazes_of_other_sizes_are_perfect(h, w):
    for walls in _mazes(1, 16, h, w):
        _assert_perfect(walls, h, w)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_any_key_gives_a_perfect_maze(seed):
    _assert_perfect(np.asarray(wilson_maze(jax.random.PRNGKey(seed), 7, 7)), 7, 7)


def test_deterministic_in_the_key_and_varied_across_keys():
    a = _mazes(3, 64, 7, 7)
    b = _mazes(3, 64, 7, 7)
    np.testing.assert_array_equal(a, b)
    assert len({m.tobytes() for m in a}) == 64
    single = np.asarray(wilson_maze(jax.random.split(jax.random.PRNGKey(3), 64)[5], 7, 7))
    np.testing.assert_array_equal(single, a[5])  # vmap == one-by-one


def _lattice_spanning_trees(h: int, w: int) -> list[frozenset]:
    """All spanning trees of the h x w lattice, by brute force over edge subsets."""
    cells = [(i, j) for i in range(h) for j in range(w)]
    edges = [((i, j), (i + di, j + dj)) for i, j in cells for di, dj in ((1, 0), (0, 1))
             if i + di < h and j + dj < w]
    trees = []
    for subset in itertools.combinations(edges, len(cells) - 1):
        parent = {c: c for c in cells}

        def find(c):
            while parent[c] != c:
                c = parent[c]
            return c

        acyclic = True
        for a, b in subset:
            ra, rb = find(a), find(b)
            if ra == rb:
                acyclic = False
                break
            parent[ra] = rb
        if acyclic:
            trees.append(frozenset(subset))
    return trees


def _matrix_tree_count(h: int, w: int) -> int:
    """Kirchhoff: the number of spanning trees = any cofactor of the graph Laplacian."""
    n = h * w
    L = np.zeros((n, n))
    for i in range(h):
        for j in range(w):
            for di, dj in ((1, 0), (0, 1)):
                if i + di < h and j + dj < w:
                    a, b = i * w + j, (i + di) * w + j + dj
                    L[a, a] += 1; L[b, b] += 1; L[a, b] -= 1; L[b, a] -= 1
    return int(round(np.linalg.det(L[1:, 1:])))


def _maze_tree(walls: np.ndarray, h: int, w: int) -> frozenset:
    """The lattice edges whose passage is open."""
    edges = set()
    for i in range(h):
        for j in range(w):
            if i + 1 < h and not walls[2 * i + 2, 2 * j + 1]:
                edges.add(((i, j), (i + 1, j)))
            if j + 1 < w and not walls[2 * i + 1, 2 * j + 2]:
                edges.add(((i, j), (i, j + 1)))
    return frozenset(edges)


def test_spanning_tree_enumeration():
    assert len(_lattice_spanning_trees(2, 3)) == _matrix_tree_count(2, 3) == 15
    assert _matrix_tree_count(3, 3) == 192


def test_wilson_is_uniform_over_spanning_trees(h=3, w=3, samples=9600):
    """Chi-square goodness of fit to the uniform law over the 192 trees (50 per tree)."""
    trees = _lattice_spanning_trees(h, w)
    assert len(trees) == _matrix_tree_count(h, w) == 192
    counts = Counter(_maze_tree(m, h, w) for m in _mazes(11, samples, h, w))
    assert set(counts) <= set(trees)
    observed = np.array([counts[t] for t in trees])
    assert observed.sum() == samples
    p = scipy.stats.chisquare(observed).pvalue  # H0: uniform
    assert p > 1e-3, (p, observed.min(), observed.max())


@pytest.mark.slow
def test_obstacle_map_has_a_border_and_bounded_rectangles():
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    maps = np.asarray(jax.vmap(lambda k: obstacle_map(k, 16, 12, 5, 3))(keys))
    assert maps.shape == (64, 16, 12)
    for m in maps:
        assert m[0].all() and m[-1].all() and m[:, 0].all() and m[:, -1].all()
        assert m[1:-1, 1:-1].sum() <= 5 * 3 * 3
    interior = maps[:, 1:-1, 1:-1]
    assert interior.any() and not interior.all()
    assert len({m.tobytes() for m in maps}) > 60
    empty = np.asarray(obstacle_map(jax.random.PRNGKey(1), 8, 8, 0, 3))
    assert not empty[1:-1, 1:-1].any()
    np.testing.assert_array_equal(np.asarray(obstacle_map(keys[7], 16, 12, 5, 3)), maps[7])


def test_obstacle_rectangles_are_rectangles():
    """With one obstacle, the interior walls form one axis-aligned box of side <= max."""
    keys = jax.random.split(jax.random.PRNGKey(2), 64)
    maps = np.asarray(jax.vmap(lambda k: obstacle_map(k, 10, 10, 1, 4))(keys))
    for m in maps:
        rows, cols = np.nonzero(m[1:-1, 1:-1])
        box = m[1:-1, 1:-1][rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
        assert box.all()
        assert box.shape[0] <= 4 and box.shape[1] <= 4
