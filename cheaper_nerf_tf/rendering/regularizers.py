"""Losses on a ray's weights, as pure tensor functions (no Keras, no flags, no state).

The distortion loss of mip-NeRF 360 (Barron et al., CVPR 2022, eq. 15) pulls each ray's
weight into as short a stretch as it can, against floaters and background haze: for the
intervals [s_i, s_i+1] of one ray with weights w_i, midpoints m_i and widths d_i,

    L = sum_i sum_j w_i w_j |m_i - m_j|  +  1/3 sum_i w_i^2 d_i.

The double sum is O(N^2) as written; with the samples in order (m sorted) it equals
2 sum_i w_i (m_i W_i - S_i), W_i = sum_{j<i} w_j, S_i = sum_{j<i} w_j m_j (DVGOv2's O(N)
form), and on packed samples the exclusive sums are a global cumsum minus each ray's
offset (compositing.exclusive_per_ray), in float64 as the transmittance is. The parameter is
the ray's own t (NDC scenes: [0, 1]; Blender scenes: world units along a unit ray, so
a loss weight tuned on one kind does not carry to the other).

skipped_optical_depth measures the density a field keeps in the stretch each ray skips
before the near bound, and near_camera_scale scales the gradients a field gets near a
camera: both against floaters in front of the cameras.
"""

from __future__ import annotations

from typing import Callable

import tensorflow as tf

from cheaper_nerf_tf.rendering import compositing


def distortion_packed(weights: tf.Tensor, t_starts: tf.Tensor, t_ends: tf.Tensor,
                      ray_ids: tf.Tensor, num_rays) -> tf.Tensor:
    """The distortion loss of each ray from its packed samples (the module docstring).

    Args:
      weights, t_starts, t_ends: [K] (each ray's samples contiguous and in order, as
        compositing.render_packed takes them; intervals need not touch: a gap is
        empty space); ray_ids: [K] int, sorted; num_rays: R.
    Returns:
      [R] in the weights' dtype (float32 or float64); 0 for a ray without samples.
    """
    dtype = weights.dtype
    ray_id = tf.cast(ray_ids, tf.int32)
    w = tf.cast(weights, tf.float64)
    t0, t1 = tf.cast(t_starts, tf.float64), tf.cast(t_ends, tf.float64)
    m = 0.5 * (t0 + t1)
    cross = 2.0 * w * (m * compositing.exclusive_per_ray(w, ray_id, num_rays)
                       - compositing.exclusive_per_ray(w * m, ray_id, num_rays))
    own = w * w * (t1 - t0) / 3.0
    return tf.cast(tf.math.unsorted_segment_sum(cross + own, ray_id, num_rays), dtype)


def distortion_dense(weights: tf.Tensor, z_vals: tf.Tensor, widths: tf.Tensor) -> tf.Tensor:
    """distortion_packed of a dense sample grid: weights, z_vals (interval starts) and
    widths [R, S] (in the same parameter) -> [R]."""
    r, s = tf.shape(weights)[0], tf.shape(weights)[1]
    ids = tf.repeat(tf.range(r), s)
    z = tf.reshape(z_vals, [-1])
    return distortion_packed(tf.reshape(weights, [-1]), z, z + tf.reshape(widths, [-1]),
                             ids, r)


def skipped_optical_depth(density: Callable[[tf.Tensor], tf.Tensor], origins: tf.Tensor,
                          directions: tf.Tensor, near: tf.Tensor, probes: int,
                          seed: tf.Tensor) -> tf.Tensor:
    """Each ray's optical depth over [0, near), the stretch rendering skips, from
    `probes` stratified points: sum_k sigma(o + t_k d) |d| near / probes.

    Nothing lies within near of a camera (that is why rays start there), yet the field
    is never told so by the camera's own rays; a camera beside it, whose rays do cross
    that stretch, sees whatever fog was left there.

    Args:
      density: flat points [N, 3] -> sigma [N] (a field's density).
      origins, directions: [R, 3]; near: [R]; probes: points a ray; seed: [2] stateless.
    Returns:
      [R] float32.
    """
    r = tf.shape(origins)[0]
    u = tf.random.stateless_uniform([r, probes], seed)
    t = near[:, None] * (tf.range(probes, dtype=tf.float32)[None] + u) / probes
    points = origins[:, None, :] + directions[:, None, :] * t[..., None]
    sigma = tf.reshape(tf.cast(density(tf.reshape(points, [-1, 3])), tf.float32),
                       [r, probes])
    width = near * tf.norm(directions, axis=-1) / probes
    return tf.reduce_sum(sigma, -1) * width


@tf.custom_gradient
def scale_gradient(x: tf.Tensor, scale: tf.Tensor):
    """x unchanged, its gradient multiplied by scale (broadcast to x; no gradient for
    scale)."""
    def grad(dy):
        return dy * tf.cast(scale, dy.dtype), None

    return tf.identity(x), grad


def near_camera_scale(distance: tf.Tensor, reach: float = 1.0) -> tf.Tensor:
    """min(1, (distance / reach)^2): the gradient scale of a sample `distance` from its camera
    (Philip and Deschaintre 2023, "Floaters No More"; nerfstudio's use_gradient_scaling).
    A point near a camera is seen by few rays, each from that camera, and is the cheapest
    place to paint one photo's colour: scaling its gradient by the square of the distance
    evens out how many rays' worth of gradient a unit of volume gets near and far."""
    return tf.clip_by_value(tf.square(distance / reach), 0.0, 1.0)
