"""A procedural 360-degree capture with analytic ground truth, written as a capture tool
would write it (transforms.json, OPENCV distortion, JPEG-free PNGs): a checkered ball
on the origin inside a textured shell far beyond the cameras, photographed from a ring
of cameras that look at the ball. It exercises what a real walk-around does (the
reader, the lens, the scene kind, the contraction of the far shell) in seconds.

Each pixel's ray goes through the lens (data/cameras.py) and is intersected with the
ball (radius BALL) and the shell (radius SHELL): the colour is the ball's checker where
the ray meets it, else the shell's texture at the direction it meets the shell.
"""

from __future__ import annotations

import json
import os

import numpy as np

from cheaper_nerf_tf.data.cameras import Intrinsics
from cheaper_nerf_tf.rendering.rays import look_at

BALL, SHELL = 0.5, 30.0
RING, HEIGHT = 2.0, 0.6
DIST = (-0.05, 0.01, 0.0, 0.0, 0.002, -0.001)  # k1, k2, k3, k4, p1, p2


def _hit(o: np.ndarray, d: np.ndarray, radius: float) -> np.ndarray:
    """[N] the nearest t >= 0 where rays o + t d [N, 3] meet the origin's sphere (inf: miss)."""
    b = np.sum(o * d, -1)
    c = np.sum(o * o, -1) - radius ** 2
    disc = b * b - c
    root = np.sqrt(np.maximum(disc, 0.0))
    t0, t1 = -b - root, -b + root
    t = np.where(t0 >= 0, t0, t1)
    return np.where((disc >= 0) & (t >= 0), t, np.inf)


def _texture(p: np.ndarray, freq: float) -> np.ndarray:
    """[N, 3] colour of unit directions p [N, 3]: smooth stripes in three hues."""
    lon, lat = np.arctan2(p[:, 1], p[:, 0]), np.arcsin(np.clip(p[:, 2], -1, 1))
    return np.stack([0.5 + 0.4 * np.sin(freq * lon), 0.5 + 0.4 * np.cos(freq * lat),
                     0.5 + 0.3 * np.sin(freq * (lon + lat))], -1)


def colours(origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """[N, 3] the scene's colour along rays [N, 3] (unit directions)."""
    t_ball, t_shell = _hit(origins, dirs, BALL), _hit(origins, dirs, SHELL)
    ball = np.isfinite(t_ball)
    p_ball = origins + np.where(ball, t_ball, 0.0)[:, None] * dirs
    checker = (np.floor(2 * p_ball / BALL).sum(-1) % 2)[:, None]
    ball_rgb = 0.15 + 0.7 * checker * np.array([0.9, 0.5, 0.2])
    p_shell = origins + np.where(np.isfinite(t_shell), t_shell, 0.0)[:, None] * dirs
    shell_rgb = _texture(p_shell / SHELL, 5.0)
    return np.where(ball[:, None], ball_rgb, shell_rgb)


def write_capture(root: str, *, n_views: int = 24, width: int = 64, height: int = 48,
                  scale: float = 3.0) -> str:
    """Write the capture into root (transforms.json and images/): n_views cameras on a
    ring, in world units `scale` times the scene's (so that normalising has work to do).
    Returns root."""
    import imageio.v3 as iio

    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    focal = 0.9 * width
    intr = Intrinsics(width, height, focal, focal * 1.02, 0.5 * width + 0.7,
                      0.5 * height - 0.4, "OPENCV", DIST)
    table = intr.directions().reshape(-1, 3).astype(np.float64)
    frames = []
    for i in range(n_views):
        th = 2 * np.pi * i / n_views
        eye = np.array([RING * np.cos(th), RING * np.sin(th), HEIGHT])
        c2w = look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0])).astype(np.float64)
        d = table @ c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        rgb = colours(np.broadcast_to(eye, d.shape), d).reshape(height, width, 3)
        name = f"images/view_{i:03d}.png"
        iio.imwrite(os.path.join(root, name),
                    (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8))
        world = c2w.copy()
        world[:3, 3] *= scale
        frames.append({"file_path": name, "transform_matrix": world.tolist()})
    k1, k2, _, _, p1, p2 = DIST
    meta = {"fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx, "cy": intr.cy, "w": width,
            "h": height, "camera_model": "OPENCV", "k1": k1, "k2": k2, "p1": p1, "p2": p2,
            "aabb_scale": 16, "frames": frames}
    with open(os.path.join(root, "transforms.json"), "w") as f:
        json.dump(meta, f, indent=1)
    return root
