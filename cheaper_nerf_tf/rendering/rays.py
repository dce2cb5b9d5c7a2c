"""Camera rays: pixel centres to world rays, NDC, and camera paths (pure geometry).

Camera convention (Blender and LLFF after the loader's axis fix): OpenGL, x right, y up,
the camera looks along -z; poses are camera-to-world [.., 4, 4] (or [.., 3, 4]).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import tensorflow as tf


def camera_directions(px: tf.Tensor, py: tf.Tensor, height: int, width: int,
                      focal: float) -> tf.Tensor:
    """Camera-space directions through pixel centres.

    Args:
      px, py: [...] pixel column and row indices (integers or floats); the ray goes
        through the pixel centre (px + 0.5, py + 0.5).
    Returns:
      [..., 3] float32 directions with z = -1 (not normalized).
    """
    px = tf.cast(px, tf.float32)
    py = tf.cast(py, tf.float32)
    x = (px + 0.5 - 0.5 * width) / focal
    y = -(py + 0.5 - 0.5 * height) / focal
    return tf.stack([x, y, -tf.ones_like(x)], axis=-1)


def rays_from_pixels(px: tf.Tensor, py: tf.Tensor, c2w: tf.Tensor, height: int, width: int,
                     focal: float, table: Optional[tf.Tensor] = None
                     ) -> Tuple[tf.Tensor, tf.Tensor]:
    """World rays through pixel centres.

    Args:
      px, py: [R] pixel indices.
      c2w: [R, 4, 4] or [R, 3, 4] camera-to-world per ray (or [4, 4] shared).
      table: [H * W, 3] camera-space directions of every pixel (a real lens: data/
        cameras.py), row-major; None: the centred pinhole of `focal`.
    Returns:
      origins [R, 3], directions [R, 3] (not normalized: |d| scales the sample deltas).
    """
    if table is None:
        dirs_cam = camera_directions(px, py, height, width, focal)
    else:
        flat = tf.cast(py, tf.int64) * width + tf.cast(px, tf.int64)
        dirs_cam = tf.gather(table, flat)
    c2w = tf.convert_to_tensor(c2w, tf.float32)
    rot = c2w[..., :3, :3]
    dirs = tf.linalg.matvec(rot, dirs_cam)
    origins = tf.broadcast_to(c2w[..., :3, 3], tf.shape(dirs))
    return origins, dirs


def image_rays(height: int, width: int, focal: float, c2w,
               table: Optional[np.ndarray] = None) -> Tuple[tf.Tensor, tf.Tensor]:
    """All rays of one image: origins, directions, each [H, W, 3]; table: [H, W, 3]
    camera-space directions (a real lens), None for the centred pinhole of `focal`."""
    c2w = tf.convert_to_tensor(c2w, tf.float32)
    if table is None:
        py, px = tf.meshgrid(tf.range(height), tf.range(width), indexing="ij")
        cam = camera_directions(px, py, height, width, focal)
    else:
        cam = tf.convert_to_tensor(table, tf.float32)
    dirs = tf.linalg.matvec(c2w[:3, :3], cam)
    origins = tf.broadcast_to(c2w[:3, 3], tf.shape(dirs))
    return origins, dirs


def ndc_rays(height: int, width: int, focal: float, near: float, origins: tf.Tensor,
             directions: tf.Tensor, eps: float = 1e-6) -> Tuple[tf.Tensor, tf.Tensor]:
    """Map forward-facing rays to normalized device coordinates (NeRF appendix C).

    Origins are first moved onto the plane z = -near. Directions parallel to the image
    plane (d_z = 0) and origins at z = 0 would divide by zero; both are kept a small eps
    away from zero with their sign, so every output is finite.

    Args:
      origins, directions: [..., 3].
    Returns:
      NDC origins and directions [..., 3]; t in [0, 1] spans z from -near to -inf.
    """
    ox, oy, oz = tf.unstack(tf.cast(origins, tf.float32), axis=-1)
    dx, dy, dz = tf.unstack(tf.cast(directions, tf.float32), axis=-1)
    dz = _away_from_zero(dz, eps)
    t = -(near + oz) / dz
    ox, oy, oz = ox + t * dx, oy + t * dy, oz + t * dz
    oz = _away_from_zero(oz, eps)
    ax, ay = -focal / (0.5 * width), -focal / (0.5 * height)
    o = tf.stack([ax * ox / oz, ay * oy / oz, 1.0 + 2.0 * near / oz], -1)
    d = tf.stack([ax * (dx / dz - ox / oz), ay * (dy / dz - oy / oz), -2.0 * near / oz], -1)
    # A ray nearly parallel to the image plane leaves the frustum at once: clip its huge
    # NDC coordinates so that later products stay finite.
    return tf.clip_by_value(o, -1e6, 1e6), tf.clip_by_value(d, -1e6, 1e6)


def _away_from_zero(x: tf.Tensor, eps: float) -> tf.Tensor:
    sign = tf.where(x < 0, -1.0, 1.0)
    return tf.where(tf.abs(x) < eps, sign * eps, x)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world [4, 4] for a camera at eye looking at target (OpenGL axes)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along `up`
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, cam_up, -forward, eye
    return c2w.astype(np.float32)


def orbit_pose(theta_deg: float, phi_deg: float, radius: float) -> np.ndarray:
    """A camera on a sphere around the origin, z up, looking at the origin.

    theta is the azimuth; phi the elevation with the Blender convention (phi = -30 puts
    the camera 30 degrees above the horizon).
    """
    t, e = np.deg2rad(theta_deg), np.deg2rad(-phi_deg)
    eye = radius * np.array([np.cos(e) * np.sin(t), -np.cos(e) * np.cos(t), np.sin(e)])
    return look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))


def clip_to_box(origins: tf.Tensor, directions: tf.Tensor, near: tf.Tensor, far: tf.Tensor,
                aabb) -> tuple:
    """Ray bounds clipped to a box (the slab method).

    Args:
      origins, directions: [R, 3]; near, far: [R]; aabb: [2, 3].
    Returns:
      near [R], far [R] inside the original bounds; a ray that misses the box gets
      near = far = its far bound, so every interval has zero length.
    """
    aabb = tf.constant(np.asarray(aabb, np.float32).reshape(2, 3))
    d = tf.cast(directions, tf.float32)
    o = tf.cast(origins, tf.float32)
    tiny = 1e-12
    safe = tf.where(tf.abs(d) < tiny, tf.where(d < 0, -tiny, tiny), d)
    t0 = (aabb[0] - o) / safe
    t1 = (aabb[1] - o) / safe
    t_in = tf.reduce_max(tf.minimum(t0, t1), -1)
    t_out = tf.reduce_min(tf.maximum(t0, t1), -1)
    lo = tf.maximum(near, t_in)
    hi = tf.minimum(far, t_out)
    hit = lo < hi
    return tf.where(hit, lo, far), tf.where(hit, hi, far)
