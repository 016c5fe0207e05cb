"""Lattice PointNet (LPN): first-person RGB-D frames to a map on the planning lattice
(thesis, sec:calvin/method/lpn, sec:calvin/method/lpn_design), and the CNN backbone of
the control experiment (thesis, sec:calvin/method/cnn_backbone_design).

Projection. A pixel p of depth d_t(p) seen from pose (x, y, theta) lies at the world point
c + d_t(p) (F + x_u R + y_v U) of ``envs.maze3d_render``'s camera model (its module
docstring: c the camera centre at height cam_height, F, R, U the forward, right and up
axes, (x_u, y_v) the pixel's camera coordinates, the depth a z-depth along F). This is the
thesis' [x, y, z, 1] = c_t + R_t K [p_1, p_2, d_t(p), 1]^T for that camera.

Lattice. The map has Z x N x N cells: (i, j) the cell of ``envs.maze3d_lattice``'s
``PlanningGrid`` (row i along y, column j along x: x in [j c, (j + 1) c), y in
[i c, (i + 1) c)) and h one of Z equal height bins over z in [0, max_height). (The thesis'
eq:calvin/method/lpn writes i for x and j for y; the map is indexed like the planners'
lattice instead, so that map[i, j] is the planner's state (i, j).) A cell's flat index is
h N^2 + i N + j.

Pooling (thesis, eq:calvin/method/lpn). e_{t,h,i,j} = avg {phi_p(I_t') : t' <= t, p in
I_t' whose point lies in cell (h, i, j)}: the mean of the embeddings of every point of
every past frame that falls in the cell, 0 where none does. With e'_t and n'_t the sum of
the embeddings and the number of points per cell of frame t alone (``frame_sums``), the
mean is (sum_{t' <= t} e'_t') / (sum_{t' <= t} n'_t'): a cumulative sum over frames for a
whole trajectory (``cumulative_maps``), a running sum during a rollout
(sec:calvin/method/lpn, "Memory-efficient mapping": e_t = e_{t-1} + e'_t,
n_t = n_{t-1} + n'_t; ``Backbone.encode_frame``, ``decode``, ``step``).

Backbone (thesis, sec:calvin/method/lpn_design). Image encoder phi (``ImageEncoder``), the
pooling, map encoder (``MapEncoder``), on frames whose RGB is scaled to [0, 1].
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from envs.maze3d_lattice import PlanningGrid, planning_grid
from envs.maze3d_render import camera_coordinates
from jaxplan.errors import ConfigError

DEFAULT_HEIGHT_BINS = 3
DEFAULT_TOLERANCE = 1e-3  # of a cell or a height bin (``point_cells``)
MAX_GROUPS = 8  # group norm: 8 groups where the channels allow, as the CALVIN authors' code


@dataclasses.dataclass(frozen=True)
class Camera:
    """The camera fields of a ``Maze3DParams`` as Python values (hashable, so a module can
    hold it as a field): image ``width`` and ``height`` in pixels, vertical field of view
    ``fov_y`` (radians), ``cam_height`` (world units). ``pixel_points`` accepts it or the
    params themselves."""

    width: int
    height: int
    fov_y: float
    cam_height: float

    @classmethod
    def of(cls, params) -> "Camera":
        return cls(width=int(params.width), height=int(params.height), fov_y=float(params.fov_y),
                   cam_height=float(params.cam_height))


# --------------------------------------------------------------------------- projection


def _centres(n: int, stride: int) -> slice:
    """Indices stride a + stride // 2, a = 0 .. n // stride - 1: the blocks' centre pixels."""
    s = int(stride)
    return slice(s // 2, (n // s) * s, s)


def sample_pixels(image: jax.Array, stride: int) -> jax.Array:
    """image[stride a + stride // 2, stride b + stride // 2]: one pixel per stride x stride
    block, image (H, W, ...) -> (H // stride, W // stride, ...)."""
    H, W = image.shape[:2]
    return image[_centres(H, stride), _centres(W, stride)]


def pixel_points(depth: jax.Array, pose: jax.Array, params, stride: int = 1) -> jax.Array:
    """World points (H // stride, W // stride, 3) = (x, y, z) of the pixels
    (stride a + stride // 2, stride b + stride // 2) of ``depth`` (H, W), seen from ``pose``
    (3,) = (x, y, theta): c + depth (F + x_u R + y_v U), the ray of ``envs.maze3d_render``'s
    module docstring at the pixel's depth (a z-depth, so the forward component is 1).
    ``params`` has the camera fields (a ``Maze3DParams`` or a ``Camera``). A non-finite depth
    gives a non-finite point, which ``point_cells`` rejects. Pure ``jnp``, vmappable."""
    H, W = depth.shape
    xu, yv = camera_coordinates(W, H, params.fov_y)  # (W,), (H,): the renderer's own
    xu, yv = xu[_centres(W, stride)], yv[_centres(H, stride)]
    # The centre pixel's own depth: a block's mean depth would put points between a near and
    # a far surface at a depth edge.
    d = sample_pixels(depth, stride).astype(jnp.float32)
    pose = jnp.asarray(pose, jnp.float32)
    cos, sin = jnp.cos(pose[2]), jnp.sin(pose[2])
    rx = cos - xu[None, :] * sin  # F + x_u R, in the floor plane
    ry = sin + xu[None, :] * cos
    x = pose[0] + d * rx
    y = pose[1] + d * ry
    z = jnp.asarray(params.cam_height, jnp.float32) + d * yv[:, None]
    return jnp.stack([x, y, z], axis=-1)


def point_cells(points: jax.Array, lattice: PlanningGrid, height_bins: int, max_height: float,
                tolerance: float = DEFAULT_TOLERANCE) -> tuple[jax.Array, jax.Array]:
    """(cells int32 (...), valid bool (...)) of world points (..., 3): the flat index
    h N^2 + i N + j into the (Z, N, N) lattice (module docstring; Z = ``height_bins`` bins of
    max_height / Z), and whether the point is finite and lies in the lattice's box
    [0, N c]^2 x [0, max_height]. Invalid points get index 0 (use ``valid``).

    The box is taken closed and widened by ``tolerance`` of a cell (of a bin in height), the
    points on its faces clipped into the edge cells: the inner faces of the maze's border
    walls lie exactly on the lattice's edges x, y = 0 and x, y = N c, the floor at z = 0 and
    the ceiling at z = wall_height, so the half-open cells of eq:calvin/method/lpn would drop
    the far faces always and the near ones by the rounding of each point."""
    N, c, Z = lattice.size, float(lattice.cell), int(height_bins)
    bin_height = float(max_height) / Z
    points = jnp.asarray(points, jnp.float32)
    scaled = (points[..., 0] / c, points[..., 1] / c, points[..., 2] / bin_height)  # j, i, h units
    valid = jnp.all(jnp.isfinite(points), axis=-1)
    for q, n in zip(scaled, (N, N, Z)):
        valid = valid & (q >= -tolerance) & (q <= n + tolerance)
    j, i, h = (jnp.clip(jnp.floor(jnp.where(valid, q, 0.0)), 0, n - 1).astype(jnp.int32)
               for q, n in zip(scaled, (N, N, Z)))
    cells = jnp.where(valid, (h * N + i) * N + j, 0)
    return cells, valid


# --------------------------------------------------------------------------- pooling


def frame_sums(features: jax.Array, cells: jax.Array, valid: jax.Array, num_cells: int) -> tuple[jax.Array, jax.Array]:
    """(sums (num_cells, C), counts int32 (num_cells,)) of one frame: e'_t and n'_t of the
    module docstring, the sum of the ``features`` (..., C) and the number of the points per
    cell (``cells`` (...) flat indices, ``valid`` (...) bool), by ``jax.ops.segment_sum``.
    Invalid points contribute nothing (their index is moved past the last segment, which
    segment_sum drops)."""
    C = features.shape[-1]
    feats = features.reshape(-1, C)
    ok = jnp.asarray(valid, bool).reshape(-1)
    ids = jnp.where(ok, cells.reshape(-1), num_cells)
    sums = jax.ops.segment_sum(feats, ids, num_segments=num_cells)
    counts = jax.ops.segment_sum(jnp.ones_like(ids), ids, num_segments=num_cells)
    return sums, counts.astype(jnp.int32)


def mean_map(sums: jax.Array, counts: jax.Array) -> jax.Array:
    """sums / counts where counts > 0, else 0: sums (..., C), counts (...)."""
    n = counts[..., None]
    return jnp.where(n > 0, sums / jnp.maximum(n, 1).astype(sums.dtype), 0.0).astype(sums.dtype)


def _lag(x: jax.Array, k: int) -> jax.Array:
    """y[t] = x[t - k] (0 for t < k) along axis 0."""
    return jnp.concatenate([jnp.zeros((k,) + x.shape[1:], x.dtype), x[:-k]], axis=0)


def cumulative_maps(frame_sums_over_time: jax.Array, frame_counts_over_time: jax.Array,
                    valid_frames: Optional[jax.Array] = None,
                    window: Optional[int] = None) -> tuple[jax.Array, jax.Array]:
    """(means (T, ..., C), counts int32 (T, ...)): for every t the mean map over frames
    t' <= t (eq:calvin/method/lpn) and its point counts, from per-frame sums (T, ..., C) and
    counts (T, ...) (``frame_sums``). Frames where ``valid_frames`` (T,) is False contribute
    nothing (padding after an episode's end). With a ``window`` W, only frames
    t - W < t' <= t count (the last W time steps, masked ones included in the W; the thesis
    keeps the most recent 40 frames for 8 x 8 mazes, sec:calvin/method/lpn_design).

    Computed as cumulative sums over frames, the window as their difference
    S_t - S_{t-W}: static shapes, no loop over frames. The counts are integers, so a cell
    whose points all left the window has count 0 and mean 0 exactly; the sums' difference
    carries the float32 rounding of S_t (relative to the whole trajectory's sum)."""
    sums = jnp.asarray(frame_sums_over_time)
    counts = jnp.asarray(frame_counts_over_time).astype(jnp.int32)
    T = sums.shape[0]
    if valid_frames is not None:
        v = jnp.asarray(valid_frames, bool)
        # where, not a product: a padded frame may hold anything, NaN included
        sums = jnp.where(v.reshape((T,) + (1,) * (sums.ndim - 1)), sums, 0.0)
        counts = jnp.where(v.reshape((T,) + (1,) * (counts.ndim - 1)), counts, 0)
    sums, counts = jnp.cumsum(sums, axis=0), jnp.cumsum(counts, axis=0)
    if window is not None and int(window) < T:
        sums, counts = sums - _lag(sums, int(window)), counts - _lag(counts, int(window))
    return mean_map(sums, counts), counts


# --------------------------------------------------------------------------- modules


def _groups(channels: int) -> int:
    """Group norm's groups: the largest divisor of ``channels`` up to MAX_GROUPS (1 for RGB)."""
    return math.gcd(int(channels), MAX_GROUPS)


def _frame_inputs(rgb: jax.Array, extra: Optional[jax.Array] = None) -> jax.Array:
    """RGB (..., H, W, 3) uint8 scaled to [0, 1], with ``extra`` channels (..., H, W, k)."""
    x = jnp.asarray(rgb).astype(jnp.float32) / 255.0
    return x if extra is None else jnp.concatenate([x, extra.astype(jnp.float32)], axis=-1)


class ImageEncoder(nn.Module):
    """phi: frames (B, H, W, C_in) -> embeddings (B, H / 2^k, W / 2^k, channels[-1]), k =
    len(channels) (thesis, sec:calvin/method/lpn_design): k blocks of [optional group norm,
    3x3 convolution (dilation 2, 'SAME', no bias, as the CALVIN authors' code), dropout, ReLU,
    3x3 max pooling of stride 2 ('SAME')]. Convolutions are ``flax.linen.Conv``
    (``models.patch_conv2d`` has no dilation)."""

    channels: tuple = (80, 80)
    group_norm: bool = False
    dropout: float = 0.0

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        for k, c in enumerate(self.channels):
            if self.group_norm:
                x = nn.GroupNorm(num_groups=_groups(x.shape[-1]), name=f"norm_{k}")(x)
            x = nn.Conv(c, (3, 3), kernel_dilation=(2, 2), padding="SAME", use_bias=False, name=f"conv_{k}")(x)
            x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
            x = nn.relu(x)
            x = nn.max_pool(x, (3, 3), strides=(2, 2), padding="SAME")
        return x


class MapEncoder(nn.Module):
    """Mean map (B, Z, N, N, C) and counts (B, Z, N, N) -> planner input (B, N, N,
    channels[-1] + Z) (thesis, sec:calvin/method/lpn_design). The Z height bins are stacked
    as channels (B, N, N, Z C) (so the first layer is the 3D convolution over the whole
    height of the CALVIN authors' code), then [3x3 convolution (dilation 2, 'SAME'), dropout,
    ReLU, optional group norm] for every channel count but the last, and a last 3x3
    convolution (dilation 2).

    Appended, not learnt: Z "observed" channels, 1 where the cell's height bin has received
    at least one point. The mean of eq:calvin/method/lpn is 0 both where nothing was seen and
    where the features are 0, which is common as the image encoder ends with a ReLU and a max
    pooling; the indicator tells the planner which cells are unexplored, the regions that
    exploration must reach (the authors' code appends a like indicator: counts above a
    threshold)."""

    channels: tuple = (80, 40)
    group_norm: bool = False
    dropout: float = 0.0

    @nn.compact
    def __call__(self, mean: jax.Array, counts: jax.Array, deterministic: bool = True) -> jax.Array:
        B, Z, N, M, C = mean.shape
        x = mean.transpose(0, 2, 3, 1, 4).reshape(B, N, M, Z * C)  # channel h C + c
        last = len(self.channels) - 1
        for k, c in enumerate(self.channels):
            x = nn.Conv(c, (3, 3), kernel_dilation=(2, 2), padding="SAME", name=f"conv_{k}")(x)
            if k == last:
                break
            x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
            x = nn.relu(x)
            if self.group_norm:
                x = nn.GroupNorm(num_groups=_groups(c), name=f"norm_{k}")(x)
        observed = (counts > 0).astype(x.dtype).transpose(0, 2, 3, 1)  # (B, N, N, Z)
        return jnp.concatenate([x, observed], axis=-1)


def _check_frames(camera: Camera, stride: int, window: Optional[int]) -> None:
    if camera.width % stride or camera.height % stride:
        raise ConfigError(f"image {camera.width} x {camera.height} must be divisible by the stride {stride}")
    if window is not None and int(window) < 1:
        raise ConfigError(f"window must be None or >= 1, got {window}")


class Backbone(nn.Module):
    """What ``LPN`` and ``CNNBackbone`` share: a frame is a set of points, each an embedding
    (C,) in a flat lattice cell (``frame_points``); a map pools points by cell into sums and
    counts (``frame_sums``), and ``decode`` turns them into the planner's input. Methods:

    * ``__call__(rgb (T, H, W, 3) uint8, depth (T, H, W), poses (T, 3), valid (T,) or None)``
      -> maps (T, N, N, out_channels), map t pooled from the valid frames t' <= t (the last
      ``window`` only, if set; ``cumulative_maps``), all T frames through each network at
      once. Memory: the per-frame sums are (T, num_cells, C) floats.
    * ``frame_points(rgb, depth, poses)`` -> (features (T, P, C), cells int32 (T, P), valid
      bool (T, P)); ``encode_frames`` -> per-frame (sums (T, M, C), counts (T, M)), M =
      ``num_cells``.
    * ``encode_frame(rgb (H, W, 3), depth (H, W), pose (3,), valid=True)`` -> one frame's
      (sums (M, C), counts (M,)): e'_t and n'_t of sec:calvin/method/lpn, zero if not ``valid``.
    * ``decode(sums (..., M, C), counts (..., M))`` -> maps (..., N, N, out_channels).
    * ``step(memory, rgb, depth, pose, valid=True)`` -> (memory', map): the rollout's running
      sums (e_t, n_t) = (e_{t-1} + e'_t, n_{t-1} + n'_t) ("Memory-efficient mapping"; start
      from ``empty_memory``). Without a window its maps are ``__call__``'s; with one, a
      rollout must also subtract the sums of the frame that leaves the window.

    One parameter set serves all (``init`` through ``__call__``; ``apply(...,
    method=...)``). Dropout needs a 'dropout' rng when ``deterministic=False``. Batch
    trajectories with ``jax.vmap`` over ``apply``, splitting the dropout key per trajectory.
    """

    @property
    def num_cells(self) -> int:
        raise NotImplementedError

    @property
    def point_channels(self) -> int:
        raise NotImplementedError

    def memory_shapes(self) -> tuple[tuple, tuple]:
        """Shapes of (sums, counts) of the rollout memory."""
        return (self.num_cells, self.point_channels), (self.num_cells,)

    def frame_points(self, rgb: jax.Array, depth: jax.Array, poses: jax.Array,
                     deterministic: bool = True) -> tuple[jax.Array, jax.Array, jax.Array]:
        raise NotImplementedError

    def _decode_means(self, means: jax.Array, counts: jax.Array, deterministic: bool) -> jax.Array:
        raise NotImplementedError

    def encode_frames(self, rgb: jax.Array, depth: jax.Array, poses: jax.Array,
                      deterministic: bool = True) -> tuple[jax.Array, jax.Array]:
        """Per-frame (sums (T, M, C), counts (T, M)) of T frames."""
        features, cells, valid = self.frame_points(rgb, depth, poses, deterministic)
        return jax.vmap(lambda f, c, o: frame_sums(f, c, o, self.num_cells))(features, cells, valid)

    def encode_frame(self, rgb: jax.Array, depth: jax.Array, pose: jax.Array, valid=True,
                     deterministic: bool = True) -> tuple[jax.Array, jax.Array]:
        """One frame's (sums (M, C), counts (M,)), zero if not ``valid``."""
        sums, counts = self.encode_frames(rgb[None], depth[None], pose[None], deterministic)
        valid = jnp.asarray(valid, bool)
        return jnp.where(valid, sums[0], 0.0), jnp.where(valid, counts[0], 0)

    def decode(self, sums: jax.Array, counts: jax.Array, deterministic: bool = True) -> jax.Array:
        """The planner's maps (..., N, N, out_channels) from pooled sums (..., M, C) and
        counts (..., M): decoded from their mean."""
        return self._decode_means(mean_map(sums, counts), counts, deterministic)

    def step(self, memory: tuple[jax.Array, jax.Array], rgb: jax.Array, depth: jax.Array, pose: jax.Array,
             valid=True, deterministic: bool = True) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        """(sums + e'_t, counts + n'_t) and the map they decode to."""
        e, n = self.encode_frame(rgb, depth, pose, valid, deterministic)
        memory = (memory[0] + e, memory[1] + n)
        return memory, self.decode(*memory, deterministic=deterministic)

    def __call__(self, rgb: jax.Array, depth: jax.Array, poses: jax.Array, valid: Optional[jax.Array] = None,
                 deterministic: bool = True) -> jax.Array:
        sums, counts = self.encode_frames(rgb, depth, poses, deterministic)
        means, total = cumulative_maps(sums, counts, valid, self.window)
        return self._decode_means(means, total, deterministic)


class LPN(Backbone):
    """The Lattice PointNet backbone (module docstring; thesis, sec:calvin/method/lpn_design;
    methods: ``Backbone``): points are the image encoder's embeddings at the world points of
    their pixels, cells the (Z, N, N) lattice's (M = Z N^2), maps (T, N, N,
    map_channels[-1] + Z).

    Fields: ``lattice`` the planning lattice, ``camera``, ``max_height`` the top of the height
    bins (``lpn_for``: the wall height), ``height_bins`` Z, ``stride`` the image encoder's
    downsampling 2^len(image_channels) (the embedding of feature pixel (a, b) is placed at
    the point of image pixel (stride a + stride / 2, stride b + stride / 2), the centre of its
    stride x stride block; the feature's receptive field is centred a pixel further, at
    4 a + 3 for stride 4, as 'SAME' pooling pads after the image), ``image_channels`` and
    ``map_channels`` (the thesis' (80, 80, 80, 40) for MiniWorld is (80, 80) and (80, 40)),
    ``group_norm``, ``dropout``, ``window`` (``cumulative_maps``), ``depth_input`` (feed the
    depth, divided by the lattice's side, to the image encoder as a fourth channel; the
    thesis feeds RGB only).
    """

    lattice: PlanningGrid
    camera: Camera
    max_height: float
    height_bins: int = DEFAULT_HEIGHT_BINS
    stride: int = 4
    image_channels: tuple = (80, 80)
    map_channels: tuple = (80, 40)
    group_norm: bool = False
    dropout: float = 0.0
    window: Optional[int] = None
    depth_input: bool = False

    @property
    def num_cells(self) -> int:
        return int(self.height_bins) * self.lattice.size * self.lattice.size

    @property
    def point_channels(self) -> int:
        return int(self.image_channels[-1])

    @property
    def out_channels(self) -> int:
        return int(self.map_channels[-1]) + int(self.height_bins)

    def setup(self) -> None:
        if self.stride != 2 ** len(self.image_channels):
            raise ConfigError(f"stride {self.stride} must be the image encoder's downsampling "
                              f"2^{len(self.image_channels)}")
        _check_frames(self.camera, self.stride, self.window)
        if int(self.height_bins) < 1 or not float(self.max_height) > 0:
            raise ConfigError(f"need height_bins >= 1 and max_height > 0, got {self.height_bins}, {self.max_height}")
        self.image_encoder = ImageEncoder(tuple(self.image_channels), self.group_norm, self.dropout)
        self.map_encoder = MapEncoder(tuple(self.map_channels), self.group_norm, self.dropout)

    def frame_points(self, rgb: jax.Array, depth: jax.Array, poses: jax.Array,
                     deterministic: bool = True) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(features (T, P, C), cells (T, P), valid (T, P)), P = (H / stride)(W / stride): the
        embedding of every feature pixel, its point's cell, and whether it has one."""
        depth = jnp.asarray(depth, jnp.float32)
        extra = None
        if self.depth_input:
            extra = (jnp.where(jnp.isfinite(depth), depth, 0.0) / (self.lattice.size * self.lattice.cell))[..., None]
        features = self.image_encoder(_frame_inputs(rgb, extra), deterministic=deterministic)  # (T, h, w, C)
        points = jax.vmap(lambda d, p: pixel_points(d, p, self.camera, self.stride))(depth, poses)
        cells, ok = point_cells(points, self.lattice, self.height_bins, self.max_height)
        # A depth of 0 is a missing reading (the RGB-D convention), not a point at the camera.
        ok = ok & (jax.vmap(lambda d: sample_pixels(d, self.stride))(depth) > 0)
        T = features.shape[0]
        return features.reshape(T, -1, features.shape[-1]), cells.reshape(T, -1), ok.reshape(T, -1)

    def _decode_means(self, means: jax.Array, counts: jax.Array, deterministic: bool) -> jax.Array:
        lead = means.shape[:-2]
        Z, N, C = int(self.height_bins), self.lattice.size, means.shape[-1]
        maps = self.map_encoder(means.reshape((-1, Z, N, N, C)), counts.reshape((-1, Z, N, N)),
                                deterministic=deterministic)
        return maps.reshape(lead + maps.shape[1:])


class CNNBackbone(Backbone):
    """The control experiment's backbone (thesis, sec:calvin/method/cnn_backbone_design): an
    encoder-decoder from image space to map space, with no pooling of points into lattice
    cells (methods: ``Backbone``; a frame's points are its decoded map, one per lattice cell,
    M = N^2).

    Input per frame: RGB in [0, 1] and the world coordinates of every pixel
    (``pixel_points``, x and y divided by the lattice's side, z by ``max_height``, fixed
    scales where the authors' code learns a mean and a scale; 0 where the depth is missing),
    as the CALVIN authors' control model takes RGB plus per-pixel xyz: without them a
    frame-wise decoder could not tell where in the world the frame was taken. Encoder:
    [optional group norm, 3x3 convolution, dropout, ReLU, 3x3 max pooling of stride 2] for
    each of ``encoder_channels`` but the last, then [optional group norm, 3x3 convolution].
    Two dense layers with dropout and ReLU (flattened features -> ``hidden`` -> g x g x
    encoder_channels[-1], g = ceil(N / 2^(len(decoder_channels) - 1))). Decoder: [optional
    group norm, 3x3 transposed convolution of stride 2, dropout, ReLU] for each of
    ``decoder_channels`` but the last, a linear resize to N x N, a last 3x3 convolution to
    decoder_channels[-1] (the thesis' hand-chosen strides and paddings only fit 30 and 80;
    the resize fits any N). The thesis' channels are the defaults. Group norm replaces the
    thesis' batch norm, whose batch statistics would make a frame's map depend on the other
    frames of its batch (and the rollout's maps differ from training's).

    Temporal aggregation: map t is the mean of the decoded maps of the valid frames t' <= t
    (each frame one point per cell, so ``cumulative_maps`` averages over frames), the
    analogue of eq:calvin/method/lpn. ``decode`` has no parameters.
    """

    lattice: PlanningGrid
    camera: Camera
    max_height: float
    encoder_channels: tuple = (64, 128, 128, 128)
    hidden: int = 128
    decoder_channels: tuple = (128, 128, 64, 20)
    group_norm: bool = False
    dropout: float = 0.0
    window: Optional[int] = None

    @property
    def num_cells(self) -> int:
        return self.lattice.size * self.lattice.size

    @property
    def point_channels(self) -> int:
        return int(self.decoder_channels[-1])

    @property
    def out_channels(self) -> int:
        return self.point_channels

    @nn.compact
    def _frame_maps(self, rgb: jax.Array, depth: jax.Array, poses: jax.Array, deterministic: bool) -> jax.Array:
        """Decoded maps (T, N, N, C) of T frames."""
        _check_frames(self.camera, 1, self.window)
        N, side = self.lattice.size, self.lattice.size * self.lattice.cell
        depth = jnp.asarray(depth, jnp.float32)
        xyz = jax.vmap(lambda d, p: pixel_points(d, p, self.camera))(depth, poses)
        scale = jnp.asarray([side, side, float(self.max_height)], jnp.float32)
        seen = jnp.all(jnp.isfinite(xyz), axis=-1, keepdims=True) & (depth[..., None] > 0)
        x = _frame_inputs(rgb, jnp.where(seen, xyz / scale, 0.0))
        drop = lambda y: nn.Dropout(self.dropout)(y, deterministic=deterministic)
        norm = lambda y, name: nn.GroupNorm(num_groups=_groups(y.shape[-1]), name=name)(y) if self.group_norm else y
        for k, c in enumerate(self.encoder_channels[:-1]):
            x = nn.Conv(c, (3, 3), padding="SAME", name=f"encoder_conv_{k}")(norm(x, f"encoder_norm_{k}"))
            x = nn.max_pool(nn.relu(drop(x)), (3, 3), strides=(2, 2), padding="SAME")
        k = len(self.encoder_channels) - 1
        x = nn.Conv(self.encoder_channels[-1], (3, 3), padding="SAME", name=f"encoder_conv_{k}")(
            norm(x, f"encoder_norm_{k}"))
        T = x.shape[0]
        g = -(-N // 2 ** (len(self.decoder_channels) - 1))
        C0 = int(self.encoder_channels[-1])
        x = nn.relu(drop(nn.Dense(self.hidden, name="fc_0")(x.reshape(T, -1))))
        x = nn.relu(drop(nn.Dense(g * g * C0, name="fc_1")(x))).reshape(T, g, g, C0)
        for k, c in enumerate(self.decoder_channels[:-1]):
            x = norm(x, f"decoder_norm_{k}")
            x = nn.ConvTranspose(c, (3, 3), strides=(2, 2), padding="SAME", name=f"decoder_deconv_{k}")(x)
            x = nn.relu(drop(x))
        if x.shape[1] != N:
            x = jax.image.resize(x, (T, N, N, x.shape[-1]), "linear")
        return nn.Conv(self.decoder_channels[-1], (3, 3), padding="SAME", name="decoder_out")(x)

    def frame_points(self, rgb: jax.Array, depth: jax.Array, poses: jax.Array,
                     deterministic: bool = True) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(features (T, N^2, C), cells (T, N^2), valid (T, N^2)): cell i N + j holds the
        frame's decoded map at (i, j)."""
        maps = self._frame_maps(rgb, depth, poses, deterministic)
        T, M = maps.shape[0], self.num_cells
        cells = jnp.broadcast_to(jnp.arange(M, dtype=jnp.int32), (T, M))
        return maps.reshape(T, M, maps.shape[-1]), cells, jnp.ones((T, M), bool)

    def _decode_means(self, means: jax.Array, counts: jax.Array, deterministic: bool) -> jax.Array:
        del counts, deterministic
        N = self.lattice.size
        return means.reshape(means.shape[:-2] + (N, N, means.shape[-1]))


def empty_memory(model: Backbone) -> tuple[jax.Array, jax.Array]:
    """Zero (sums (M, C), counts (M,)) to start a rollout's ``step`` with."""
    sums_shape, counts_shape = model.memory_shapes()
    return jnp.zeros(sums_shape, jnp.float32), jnp.zeros(counts_shape, jnp.int32)


def lpn_for(params, lattice: Optional[PlanningGrid] = None, **fields) -> LPN:
    """An ``LPN`` for a ``Maze3DParams``: its camera, its planning lattice (or ``lattice``),
    height bins up to the wall height; ``fields`` override the rest."""
    fields.setdefault("max_height", float(params.wall_height))
    return LPN(lattice=lattice or planning_grid(params), camera=Camera.of(params), **fields)


def cnn_backbone_for(params, lattice: Optional[PlanningGrid] = None, **fields) -> CNNBackbone:
    """A ``CNNBackbone`` for a ``Maze3DParams`` (as ``lpn_for``)."""
    fields.setdefault("max_height", float(params.wall_height))
    return CNNBackbone(lattice=lattice or planning_grid(params), camera=Camera.of(params), **fields)


__all__ = [
    "Backbone", "CNNBackbone", "Camera", "ImageEncoder", "LPN", "MapEncoder", "cnn_backbone_for", "cumulative_maps",
    "empty_memory", "frame_sums", "lpn_for", "mean_map", "pixel_points", "point_cells", "sample_pixels",
]
