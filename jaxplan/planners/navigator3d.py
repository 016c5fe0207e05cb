"""A planner on the 3D mazes' lattice fed by a backbone (thesis, sec:calvin/experiments/miniworld):
first-person frames -> points with embeddings in lattice cells -> pooled map -> VIN, GPPN or
CALVIN in their embodied form (5 actions, 8 orientations, 5 x 5 motion kernels).

The backbone (``jaxplan.planners.lpn``) turns each frame into points: an embedding and the
flat index of the lattice cell it falls in (the LPN: one point per feature pixel, placed by
its depth and the camera pose; the CNN backbone: one point per lattice cell, its decoded
map). A map pools the points of a set of frames by cell, ``lpn.frame_sums`` (sums and counts:
eq:calvin/method/lpn's mean is their ratio), and the backbone's ``decode`` turns the pooled
sums into the planner's input map. Training pools each sample's past frames
(``jaxplan.planners.training3d``); a rollout keeps running sums.
"""

from __future__ import annotations

from typing import Any, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from envs.maze3d_lattice import PlanningGrid
from jaxplan.planners.lpn import cnn_backbone_for, frame_sums, lpn_for
from jaxplan.planners.models import Plan, Planner, make_model

BACKBONES = ("lpn", "cnn")
MOTION_SIZE = 5  # a forward move spans up to 2 lattice cells (thesis, sec:calvin/baselines)


class Navigator3D(nn.Module):
    """``backbone`` (an ``LPN`` or ``CNNBackbone``) and ``planner`` (embodied VIN, GPPN or
    CALVIN) with one parameter set. Methods: ``points`` (frames -> points), ``plan``
    (pooled sums and counts -> ``Plan``), ``initialise`` (for ``init``)."""

    backbone: nn.Module
    planner: Planner

    @property
    def num_cells(self) -> int:
        return int(self.backbone.num_cells)

    def points(self, rgb: jax.Array, depth: jax.Array, poses: jax.Array, train: bool = False):
        """(features (F, P, C), cells (F, P) int32, valid (F, P) bool) of F frames."""
        return self.backbone.frame_points(rgb, depth, poses, deterministic=not train)

    def plan(self, sums: jax.Array, counts: jax.Array, v0: Optional[jax.Array] = None,
             warm: Optional[jax.Array] = None, train: bool = False) -> Plan:
        """The plan on the maps decoded from pooled sums (B, M, C) and counts (B, M)."""
        maps = self.backbone.decode(sums, counts, deterministic=not train)
        return self.planner(maps, v0, warm)

    def initialise(self) -> Plan:
        """One blank frame through every layer (creates all parameters)."""
        cam = self.backbone.camera
        rgb = jnp.zeros((1, cam.height, cam.width, 3), jnp.uint8)
        depth = jnp.ones((1, cam.height, cam.width), jnp.float32)
        pose = jnp.zeros((1, 3), jnp.float32)
        features, cells, valid = self.points(rgb, depth, pose)
        sums, counts = frame_sums(features, cells, valid, self.num_cells)
        return self.plan(sums[None], counts[None])


def make_navigator(config: Any, lattice: PlanningGrid, env_params: Any) -> Navigator3D:
    """The navigator of a resolved ``training3d.Planner3DConfig``."""
    c = config
    if c.backbone == "lpn":
        backbone = lpn_for(env_params, lattice, height_bins=c.height_bins, image_channels=tuple(c.channels[:2]),
                           map_channels=tuple(c.channels[2:]), group_norm=c.group_norm, dropout=c.dropout,
                           window=c.window)
    else:
        layers = {k: v for k, v in (("encoder_channels", c.cnn_encoder_channels), ("hidden", c.cnn_hidden),
                                    ("decoder_channels", c.cnn_decoder_channels)) if v is not None}
        backbone = cnn_backbone_for(env_params, lattice, group_norm=c.group_norm, dropout=c.dropout, window=c.window,
                                    **layers)
    planner = make_model(c.algorithm, embodied=True, iterations=c.iterations, hidden=c.hidden,
                         vin_q_channels=c.vin_q_channels, gppn_kernel=c.gppn_kernel, gamma=c.gamma,
                         motion_size=MOTION_SIZE, motion_init_std=c.motion_init_std)
    return Navigator3D(backbone=backbone, planner=planner)
