"""Pictures of a 3D-maze state (NumPy and OpenCV, outside jit): a top-down map with the
agent, its view cone and the target box, beside the first-person frame
(``envs.maze3d.Maze3D.render``)."""

from __future__ import annotations

import cv2
import numpy as np

from envs import render as render_lib
from envs.maze3d_geometry import boundary
from envs.maze3d_render import camera_coordinates, cast_rays, render_rgbd

FLOOR = (236, 236, 236)
CONE = (255, 214, 102)
BOX = (214, 39, 40)
AGENT = (31, 119, 180)


def top_down(state, params, scale: float = 24.0) -> np.ndarray:
    """RGB uint8 top-down map, ``scale`` pixels per world unit, y downwards (as the world
    frame): walls, the view cone (the floor the camera's columns see, up to the walls they
    hit), the target box and the agent (a disc with a heading tick)."""
    walls = np.asarray(state.walls, bool)
    n = walls.shape[-1]
    edges = np.asarray(boundary(np.arange(n + 1), float(params.room_size), float(params.gap_size)), np.float64)
    origin = edges[0]
    size = int(np.ceil((edges[-1] - origin) * scale))
    image = np.zeros((size, size, 3), np.uint8)
    image[:] = FLOOR

    def px(x, y):
        return int(round((x - origin) * scale)), int(round((y - origin) * scale))

    for r in range(n):
        for c in range(n):
            if walls[r, c]:
                cv2.rectangle(image, px(edges[c], edges[r]), px(edges[c + 1], edges[r + 1]), render_lib.WALL, -1)
    pose = np.asarray(state.pose, np.float64)
    x, y, theta = pose
    # The cone: the rays of the image's columns, cut at the walls they hit.
    xc, _ = camera_coordinates(int(params.width), int(params.height), float(params.fov_y))
    xc = np.asarray(xc, np.float64)
    dx = np.cos(theta) - xc * np.sin(theta)
    dy = np.sin(theta) + xc * np.cos(theta)
    hit = cast_rays(state.walls, float(x), float(y), np.float32(dx), np.float32(dy), float(params.room_size), float(params.gap_size))
    t = np.asarray(hit["t"], np.float64)
    ends = [px(x + ti * a, y + ti * b) for ti, a, b in zip(t, dx, dy)]
    overlay = image.copy()
    for a, b in zip(ends[:-1], ends[1:]):  # one triangle per pair of neighbouring columns
        cv2.fillConvexPoly(overlay, np.array([px(x, y), a, b], np.int32), CONE, lineType=cv2.LINE_AA)
    image = cv2.addWeighted(overlay, 0.55, image, 0.45, 0)
    tx, ty = np.asarray(state.target, np.float64)
    half = float(params.box_size) / 2.0
    cv2.rectangle(image, px(tx - half, ty - half), px(tx + half, ty + half), BOX, -1)
    cv2.circle(image, px(tx, ty), max(1, int(round(float(params.success_radius) * scale))), BOX, 1, cv2.LINE_AA)
    radius = max(2, int(round(float(params.agent_radius) * scale)))
    cv2.circle(image, px(x, y), radius, AGENT, -1, cv2.LINE_AA)
    tip = px(x + np.cos(theta) * 1.6 * params.agent_radius, y + np.sin(theta) * 1.6 * params.agent_radius)
    cv2.line(image, px(x, y), tip, (255, 255, 255), max(1, radius // 3), cv2.LINE_AA)
    return image


def render_side_by_side(state, params, scale: float = 24.0) -> np.ndarray:
    """The top-down map (``top_down``) and the first-person RGB frame scaled to its height."""
    left = top_down(state, params, scale)
    rgb, _ = render_rgbd(state.walls, state.pose, state.target, params)
    rgb = np.asarray(rgb)
    h = left.shape[0]
    w = max(1, int(round(rgb.shape[1] * h / rgb.shape[0])))
    right = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_NEAREST)
    gap = np.full((h, max(2, h // 60), 3), 255, np.uint8)
    return np.concatenate([left, gap, right], axis=1)


def save_picture(path, size: int = 3, seed: int = 0, steps: int = 0, scale: float = 24.0) -> np.ndarray:
    """Write ``Maze3D.render`` of one state as a PNG: the reset of ``key(seed)`` in a maze of
    ``size`` x ``size`` rooms, then ``steps`` steps of the lattice expert (the README's
    picture: ``python -m envs.maze3d_draw docs/maze3d.png --steps 8``)."""
    import jax

    from envs.maze3d import Maze3D
    from envs.maze3d_expert import expert_rollout
    from envs.maze3d_lattice import planning_grid

    env = Maze3D(size=size, render_scale=scale)
    params = env.default_params
    key = jax.random.key(seed)
    _, state = env.reset(key, params)
    if steps:
        # poses[t] is the pose before action t: poses[steps] is the pose after ``steps`` actions
        rollout, _ = expert_rollout(jax.random.fold_in(key, 1), state, planning_grid(params), params, steps + 1)
        state = state.replace(pose=rollout.poses[min(steps, int(rollout.length) - 1)])
    image = env.render(state, params)
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
    return image


def main(argv=None) -> None:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m envs.maze3d_draw", description=save_picture.__doc__)
    parser.add_argument("path")
    parser.add_argument("--size", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=0)
    args = parser.parse_args(argv)
    save_picture(args.path, args.size, args.seed, args.steps)


if __name__ == "__main__":
    main()


__all__ = ["render_side_by_side", "save_picture", "top_down"]
