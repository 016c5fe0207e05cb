"""OpenCV drawing helpers for grid environments (NumPy, outside jit).

Images are RGB uint8 of shape (H * scale, W * scale, 3); cell (r, c) covers the pixels
[r*scale, (r+1)*scale) x [c*scale, (c+1)*scale). OpenCV is only used to draw into NumPy
arrays, so channel order is whatever the colours say (RGB here).
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

WALL = (40, 40, 48)
FREE = (236, 236, 236)
UNSEEN_SHADE = 0.45  # unseen cells are blended this far towards UNSEEN
UNSEEN = (120, 120, 150)
TARGET = (46, 160, 67)
AGENT = (214, 39, 40)
GRID_LINE = (200, 200, 200)


def cell_image(colors: np.ndarray, scale: int) -> np.ndarray:
    """Upsample a (H, W, 3) uint8 colour map to (H*scale, W*scale, 3) (nearest neighbour)."""
    colors = np.ascontiguousarray(colors, dtype=np.uint8)
    return np.repeat(np.repeat(colors, scale, axis=0), scale, axis=1)


def cell_centre(cell: tuple[int, int], scale: int) -> tuple[int, int]:
    """Pixel (x, y) of the centre of cell (r, c)."""
    r, c = int(cell[0]), int(cell[1])
    return (c * scale + scale // 2, r * scale + scale // 2)


def draw_grid_lines(image: np.ndarray, scale: int, color: tuple[int, int, int] = GRID_LINE) -> np.ndarray:
    """Thin lines between cells (in place; returns the image)."""
    h, w = image.shape[:2]
    if scale < 6:
        return image
    for y in range(scale, h, scale):
        cv2.line(image, (0, y), (w - 1, y), color, 1)
    for x in range(scale, w, scale):
        cv2.line(image, (x, 0), (x, h - 1), color, 1)
    return image


def draw_disc(image: np.ndarray, cell: tuple[int, int], scale: int, color: tuple[int, int, int], radius_frac: float = 0.35) -> np.ndarray:
    """A filled disc in a cell (in place)."""
    radius = max(1, int(round(scale * radius_frac)))
    cv2.circle(image, cell_centre(cell, scale), radius, color, thickness=-1, lineType=cv2.LINE_AA)
    return image


def draw_square(image: np.ndarray, cell: tuple[int, int], scale: int, color: tuple[int, int, int], margin_frac: float = 0.15) -> np.ndarray:
    """A filled square inset in a cell (in place)."""
    r, c = int(cell[0]), int(cell[1])
    m = int(round(scale * margin_frac))
    cv2.rectangle(image, (c * scale + m, r * scale + m), ((c + 1) * scale - 1 - m, (r + 1) * scale - 1 - m), color, thickness=-1)
    return image


def draw_arrow(image: np.ndarray, cell: tuple[int, int], direction: tuple[int, int], scale: int, color: tuple[int, int, int]) -> np.ndarray:
    """An arrow from the cell centre along ``direction`` = (drow, dcol) (in place)."""
    dr, dc = float(direction[0]), float(direction[1])
    norm = max(np.hypot(dr, dc), 1e-9)
    half = 0.4 * scale
    cx, cy = cell_centre(cell, scale)
    tail = (int(round(cx - half * dc / norm)), int(round(cy - half * dr / norm)))
    head = (int(round(cx + half * dc / norm)), int(round(cy + half * dr / norm)))
    thickness = max(1, scale // 8)
    cv2.arrowedLine(image, tail, head, color, thickness, line_type=cv2.LINE_AA, tipLength=0.45)
    return image


def render_grid(
    walls: np.ndarray,
    target: tuple[int, int],
    position: tuple[int, int],
    scale: int = 16,
    seen: Optional[np.ndarray] = None,
    direction: Optional[tuple[int, int]] = None,
) -> np.ndarray:
    """RGB uint8 (H*scale, W*scale, 3): walls, free cells, unseen cells shaded (if ``seen``
    is given), the target (square) and the agent (a disc, or an arrow along ``direction``)."""
    walls = np.asarray(walls, dtype=bool)
    colors = np.where(walls[..., None], np.array(WALL, np.float32), np.array(FREE, np.float32))
    if seen is not None:
        unseen = ~np.asarray(seen, dtype=bool)
        shaded = (1 - UNSEEN_SHADE) * colors + UNSEEN_SHADE * np.array(UNSEEN, np.float32)
        colors = np.where(unseen[..., None], shaded, colors)
    image = cell_image(np.round(colors).astype(np.uint8), scale)
    draw_grid_lines(image, scale)
    draw_square(image, target, scale, TARGET)
    if direction is None:
        draw_disc(image, position, scale, AGENT)
    else:
        draw_arrow(image, position, direction, scale, AGENT)
    return image
