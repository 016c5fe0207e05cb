"""First-person RGB-D rendering of the 3D mazes by exact ray casting (thesis,
sec:calvin/experiments/miniworld: a monocular RGB-D camera at eye height).

Camera. A pinhole at height ``cam_height`` looking along the heading theta (level, no
pitch), vertical field of view ``fov_y``, an image of ``height`` x ``width`` pixels with
focal length f = (height / 2) / tan(fov_y / 2) in pixels. Pixel (v, u) (row, column) has
camera coordinates x_u = (u + 1/2 - width / 2) / f (to the right) and
y_v = (height / 2 - v - 1/2) / f (up), and its ray is

    p(t) = c + t (F + x_u R + y_v U),   F = (cos theta, sin theta, 0),
                                         R = (-sin theta, cos theta, 0), U = (0, 0, 1),

with c the camera centre. The forward component of the direction is 1, so the ray parameter
t of a hit IS its depth along the optical axis (z-depth, the depth of an RGB-D camera):
the depth image reports t, not the Euclidean length of the ray. (The world's top-down frame
is drawn like an image, y downwards; R = F turned by +90 degrees is the camera's right.)

Walls. The walls are vertical prisms of height ``wall_height`` over the wall cells of the
rectilinear grid of ``envs.maze3d_geometry``, so every pixel column u shares one 2D ray
c + t (F + x_u R) in the floor plane. It is walked through the grid with a DDA
(Amanatides and Woo's voxel traversal on non-uniform cell boundaries): from the camera's
cell, step into the x- or y-neighbour whose boundary the ray crosses first,
t_x = (b_{k_x + [d_x > 0]} - c_x) / d_x (likewise y), until a wall cell is entered; the
crossing parameter is the exact wall depth t_w(u). A pixel sees that wall where the hit
height c_z + t_w y_v lies in [0, wall_height]; otherwise it sees the floor at
t = c_z / (-y_v) (y_v < 0) or the ceiling at t = (wall_height - c_z) / y_v (y_v > 0), both
exact. A 4R-step walk always ends: the border is wall and each step crosses one of at most
2R - 1 interior boundaries per axis.

Target box. An axis-aligned cube of side ``box_size`` standing on the floor, intersected
per pixel with the 3D slab method (t_enter = max of the slab entries, hit iff
t_enter <= t_exit); its depth replaces the scene's where it is nearer, so it occludes and
is occluded exactly.

Shading (so that places look different): every wall face (cell and side) takes a colour
from ``WALL_PALETTE`` by a hash of its grid position, with a procedural pattern in wall
coordinates (vertical panels along the face, a band and a baseboard in height); the floor is
one colour with a checker of ``FLOOR_TILE`` tiles (a per-pixel palette lookup, as the
walls' per-column one, is a gather per pixel, the slowest part of the image; the walls
already tell places apart); x- and y-facing faces are lit differently; brightness falls
off with depth. ``render_xla`` is all elementwise ``jnp`` (static shapes; the walk is a
``lax.fori_loop``), jit- and vmap-friendly, and runs on every platform.

On CPU ``render_rgbd`` runs the same image as a native XLA FFI call
(``jaxplan/kernels/native/maze3d_render.cc``: each column's walk once, then the pixels row
by row from per-column and per-row quantities, the same float32 operations), since XLA:CPU
spends tens of cycles a pixel on ``render_xla``'s fused selects. The two agree pixel for
pixel but where the rounding of a fused multiply-add or of exp takes a colour to the next
byte (tested: the same depths, colours within one byte). ``JAXPLAN_NATIVE=0`` turns the native form
off (read when a function is traced), as for the kernels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.maze3d_geometry import boundary, interval_index
from jaxplan.kernels import _native

# Wall face colours (RGB in [0, 1]): distinct hues, so that a face's colour hints at where it is.
WALL_PALETTE = np.array(
    [
        [0.78, 0.36, 0.30], [0.30, 0.55, 0.78], [0.40, 0.70, 0.38], [0.85, 0.70, 0.30],
        [0.60, 0.40, 0.75], [0.30, 0.72, 0.70], [0.85, 0.50, 0.65], [0.65, 0.62, 0.55],
        [0.50, 0.35, 0.25], [0.75, 0.80, 0.45], [0.35, 0.40, 0.60], [0.90, 0.60, 0.45],
    ],
    np.float32,
)
FLOOR_RGB = np.array([0.55, 0.52, 0.48], np.float32)
CEILING_RGB = np.array([0.82, 0.82, 0.86], np.float32)
BOX_RGB = np.array([0.85, 0.10, 0.10], np.float32)  # MiniWorld's goal: a red box
PANEL_WIDTH = 0.75  # walls are vertical panels of alternating brightness ...
PANEL_CONTRAST = 0.86
STRIPE = (0.8, 1.0, 0.72)  # ... with a darker horizontal band (from, to, brightness) ...
BASEBOARD = (0.15, 0.55)  # ... and a dark baseboard (height, brightness): coarse features
# that survive 80 x 60 pixels and give perspective cues.
FLOOR_TILE = 0.5
X_FACE_LIGHT, Y_FACE_LIGHT = 1.0, 0.78  # faces whose normal is along x / y
FOG_DISTANCE = 10.0  # brightness falls with depth (_fog)
FOG_FLOOR = 0.45
FLOOR_CHECKER = (0.86, 0.14)  # floor brightness: base + step * (checker parity)
BOX_TOP_LIGHT = 1.15  # the box's top is its brightest face
# The constants above in the order of the native renderer's ``Shading`` (maze3d_render.cc).
SHADING = np.array(
    [PANEL_WIDTH, PANEL_CONTRAST, *STRIPE, *BASEBOARD, FLOOR_TILE, X_FACE_LIGHT, Y_FACE_LIGHT, FOG_DISTANCE,
     FOG_FLOOR, 1.0 - FOG_FLOOR, *FLOOR_CHECKER, BOX_TOP_LIGHT, *FLOOR_RGB, *CEILING_RGB, *BOX_RGB],
    np.float32,
)


def focal_length(height: int, fov_y):
    """f = (height / 2) / tan(fov_y / 2), in pixels."""
    return (height / 2.0) / jnp.tan(jnp.asarray(fov_y, jnp.float32) / 2.0)


def camera_coordinates(width: int, height: int, fov_y) -> tuple[jax.Array, jax.Array]:
    """(x_u (width,), y_v (height,)): the pixels' camera coordinates (module docstring)."""
    f = focal_length(height, fov_y)
    x = (jnp.arange(width, dtype=jnp.float32) + 0.5 - width / 2.0) / f
    y = (height / 2.0 - jnp.arange(height, dtype=jnp.float32) - 0.5) / f
    return x, y


def _fog(depth: jax.Array) -> jax.Array:
    """FOG_FLOOR + (1 - FOG_FLOOR) exp(-depth / FOG_DISTANCE): brightness, falling with depth."""
    return FOG_FLOOR + (1.0 - FOG_FLOOR) * jnp.exp(-depth / FOG_DISTANCE)


def _parity(q: jax.Array) -> jax.Array:
    """q mod 2 for integer-valued floats, as q - 2 floor(q / 2) (exact; a float remainder
    lowers to a slower sequence)."""
    return q - 2.0 * jnp.floor(q / 2.0)


def _hash(a: jax.Array) -> jax.Array:
    """A 32-bit integer mix (xor-shift-multiply) of a non-negative int array."""
    h = a.astype(jnp.uint32) * jnp.uint32(0x9E3779B1)
    h = h ^ (h >> 15)
    h = h * jnp.uint32(0x85EBCA77)
    return h ^ (h >> 13)


def cast_rays(walls: jax.Array, px, py, dx: jax.Array, dy: jax.Array, room_size, gap_size) -> dict[str, jax.Array]:
    """Walk 2D rays (px, py) + t (dx, dy) through the wall grid (module docstring).

    ``walls`` (2R+1, 2R+1) bool; ``dx``, ``dy`` of any one shape S. Returns a dict of arrays of
    shape S: ``t`` the ray parameter of the first wall boundary crossed, ``side`` 0 for an
    x-boundary (a face whose normal is along x) or 1 for a y-boundary, ``kx`` / ``ky`` the
    hit wall cell. The start point must lie in a free cell.
    """
    n = walls.shape[-1]
    rooms = (n - 1) // 2
    flat = jnp.asarray(walls, bool).reshape(-1)
    kx0 = interval_index(px, rooms, room_size, gap_size)
    ky0 = interval_index(py, rooms, room_size, gap_size)
    shape = jnp.shape(dx)
    kx = jnp.broadcast_to(kx0, shape)
    ky = jnp.broadcast_to(ky0, shape)
    pos_x, pos_y = dx > 0, dy > 0
    step_x = jnp.where(pos_x, 1, -1)
    step_y = jnp.where(pos_y, 1, -1)
    tiny = jnp.float32(1e-12)
    # A zero component never crosses a boundary on its axis: its next crossing is at infinity.
    inv_x = jnp.where(jnp.abs(dx) > tiny, 1.0 / jnp.where(jnp.abs(dx) > tiny, dx, 1.0), jnp.inf)
    inv_y = jnp.where(jnp.abs(dy) > tiny, 1.0 / jnp.where(jnp.abs(dy) > tiny, dy, 1.0), jnp.inf)

    def next_crossing(k, positive, origin, inv):
        edge = boundary(k + positive.astype(jnp.int32), room_size, gap_size)
        return jnp.where(jnp.isinf(inv), jnp.inf, (edge - origin) * inv)

    tx = next_crossing(kx, pos_x, px, inv_x)
    ty = next_crossing(ky, pos_y, py, inv_y)
    init = (kx, ky, tx, ty, jnp.zeros(shape, bool), jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.int32))

    def body(_, carry):
        kx, ky, tx, ty, hit, t, side = carry
        go_x = tx < ty
        moving = ~hit
        nkx = jnp.where(moving & go_x, jnp.clip(kx + step_x, 0, n - 1), kx)
        nky = jnp.where(moving & ~go_x, jnp.clip(ky + step_y, 0, n - 1), ky)
        t = jnp.where(moving, jnp.where(go_x, tx, ty), t)
        side = jnp.where(moving, jnp.where(go_x, 0, 1), side)
        tx = jnp.where(moving & go_x, next_crossing(nkx, pos_x, px, inv_x), tx)
        ty = jnp.where(moving & ~go_x, next_crossing(nky, pos_y, py, inv_y), ty)
        hit = hit | flat[nky * n + nkx]
        return nkx, nky, tx, ty, hit, t, side

    kx, ky, _, _, _, t, side = jax.lax.fori_loop(0, 4 * rooms, body, init)
    return {"t": t, "side": side, "kx": kx, "ky": ky}


def _slab(origin, direction, lo, hi):
    """Entry and exit parameters of the ray origin + t direction through lo <= x <= hi
    (a ray parallel to the slab is inside for all t or for none)."""
    parallel = jnp.abs(direction) < 1e-12
    safe = jnp.where(parallel, 1.0, direction)
    t1, t2 = (lo - origin) / safe, (hi - origin) / safe
    inside = (origin >= lo) & (origin <= hi)
    near = jnp.where(parallel, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
    far = jnp.where(parallel, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    return near, far


def render_rgbd(walls: jax.Array, pose: jax.Array, target: jax.Array, params) -> tuple[jax.Array, jax.Array]:
    """(rgb uint8 (H, W, 3), depth float32 (H, W)) seen from ``pose`` = (x, y, theta).

    ``walls`` (2R+1, 2R+1) bool layout, ``target`` (2,) the box centre on the floor;
    ``params`` a ``envs.maze3d.Maze3DParams`` (room_size, gap_size, wall_height, cam_height,
    fov_y, box_size, width, height). Depth is the z-depth t (module docstring), in world units.
    The native renderer on CPU when it is built, ``render_xla`` elsewhere (module docstring).
    """
    if not _native.enabled():
        return render_xla(walls, pose, target, params)
    return jax.lax.platform_dependent(walls, pose, target, params, cpu=render_native, default=render_xla)


def render_native(walls: jax.Array, pose: jax.Array, target: jax.Array, params) -> tuple[jax.Array, jax.Array]:
    """``render_xla``'s image by the native CPU renderer (``jaxplan.kernels._native.maze3d_render``)."""
    xc, yc = camera_coordinates(params.width, params.height, params.fov_y)
    theta = pose[2]
    scalars = (pose[0], pose[1], jnp.cos(theta), jnp.sin(theta), target[0], target[1], params.room_size,
               params.gap_size, params.wall_height, params.cam_height, params.box_size)
    frame = jnp.stack([jnp.asarray(x, jnp.float32) for x in scalars])
    camera = jnp.concatenate([xc, yc])
    return _native.maze3d_render(jnp.asarray(walls, bool), frame, camera, WALL_PALETTE, SHADING,
                                 params.width, params.height)


def render_xla(walls: jax.Array, pose: jax.Array, target: jax.Array, params) -> tuple[jax.Array, jax.Array]:
    """``render_rgbd``'s image in elementwise ``jnp`` (module docstring)."""
    W, H = params.width, params.height
    s, g = params.room_size, params.gap_size
    px, py, theta = pose[0], pose[1], pose[2]
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    xc, yc = camera_coordinates(W, H, params.fov_y)
    dx = cos - xc * sin  # (W,): F + x_u R in the floor plane
    dy = sin + xc * cos
    hit = cast_rays(walls, px, py, dx, dy, s, g)
    t_wall = hit["t"]  # (W,)
    cam_h = jnp.asarray(params.cam_height, jnp.float32)
    wall_h = jnp.asarray(params.wall_height, jnp.float32)

    # --- walls, floor and ceiling
    height = cam_h + t_wall[None, :] * yc[:, None]  # (H, W) hit height on the column's wall
    sees_wall = (height >= 0.0) & (height <= wall_h)
    down = yc < 0
    safe_y = jnp.where(yc == 0, 1.0, yc)
    t_plane = jnp.where(down, cam_h / -safe_y, (wall_h - cam_h) / safe_y)  # (H,) floor or ceiling
    t_plane = jnp.where(yc == 0, jnp.inf, t_plane)
    depth = jnp.where(sees_wall, t_wall[None, :], t_plane[:, None])

    # --- target box (3D slabs: x, y per column, height per row)
    half = jnp.asarray(params.box_size, jnp.float32) / 2.0
    bxn, bxf = _slab(px, dx, target[0] - half, target[0] + half)
    byn, byf = _slab(py, dy, target[1] - half, target[1] + half)
    col_near, col_far = jnp.maximum(bxn, byn), jnp.minimum(bxf, byf)  # (W,)
    bzn, bzf = _slab(cam_h, yc, 0.0, 2.0 * half)  # (H,)
    t_enter = jnp.maximum(col_near[None, :], bzn[:, None])
    t_exit = jnp.minimum(col_far[None, :], bzf[:, None])
    sees_box = (t_enter <= t_exit) & (t_enter > 0) & (t_enter < depth)
    depth = jnp.where(sees_box, t_enter, depth)

    # --- colours
    n = walls.shape[-1]
    face = 2 * hit["side"] + jnp.where(hit["side"] == 0, dx > 0, dy > 0).astype(jnp.int32)
    face_id = _hash((hit["ky"] * n + hit["kx"]) * 4 + face)
    wall_rgb = jnp.asarray(WALL_PALETTE)[(face_id % WALL_PALETTE.shape[0]).astype(jnp.int32)]  # (W, 3)
    along = jnp.where(hit["side"] == 0, py + t_wall * dy, px + t_wall * dx)  # (W,) position on the face
    panel = jnp.where(_parity(jnp.floor(along / PANEL_WIDTH)) == 0, 1.0, PANEL_CONTRAST)  # (W,)
    face_light = jnp.where(hit["side"] == 0, X_FACE_LIGHT, Y_FACE_LIGHT)  # (W,)
    band = jnp.where((height >= STRIPE[0]) & (height <= STRIPE[1]), STRIPE[2], 1.0)
    band = jnp.where(height < BASEBOARD[0], BASEBOARD[1], band)

    fx = px + t_plane[:, None] * dx[None, :]  # floor / ceiling point of each pixel
    fy = py + t_plane[:, None] * dy[None, :]
    checker = _parity(jnp.floor(fx / FLOOR_TILE) + jnp.floor(fy / FLOOR_TILE))
    floor_shade = FLOOR_CHECKER[0] + FLOOR_CHECKER[1] * checker

    box_side = jnp.where(bxn > byn, X_FACE_LIGHT, Y_FACE_LIGHT)  # (W,) lit like the walls
    box_shade = jnp.where(bzn[:, None] > col_near[None, :], BOX_TOP_LIGHT, box_side[None, :])

    # Fog by depth: a wall pixel's depth is its column's, a floor or ceiling pixel's its
    # row's, so their fog is computed per column and per row; a box pixel's depth is
    # max(col_near, bzn) and fog falls with depth, so its fog is the min of the two.
    fog_wall, fog_plane = _fog(t_wall), _fog(t_plane)  # (W,), (H,)
    fog_box = jnp.minimum(_fog(col_near)[None, :], _fog(bzn)[:, None])
    wall_column = panel * face_light * fog_wall  # (W,)
    channels = []
    for c in range(3):
        plane = jnp.where(down[:, None], (FLOOR_RGB[c] * fog_plane)[:, None] * floor_shade,
                          (CEILING_RGB[c] * fog_plane)[:, None])
        colour = jnp.where(sees_wall, band * (wall_rgb[:, c] * wall_column)[None, :], plane)
        channels.append(jnp.where(sees_box, BOX_RGB[c] * box_shade * fog_box, colour))
    rgb = jnp.stack(channels, axis=-1)
    rgb = jnp.clip(jnp.round(rgb * 255.0), 0, 255).astype(jnp.uint8)
    return rgb, depth.astype(jnp.float32)


__all__ = ["camera_coordinates", "cast_rays", "focal_length", "render_native", "render_rgbd", "render_xla"]
