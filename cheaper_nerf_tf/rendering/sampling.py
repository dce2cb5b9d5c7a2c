"""Sample placement along rays: stratified, inverse-CDF importance, and pooling.

Randomness is explicit: functions take a stateless seed ([2] int) or None for the
deterministic (evaluation) mode.
"""

from __future__ import annotations

from typing import Optional, Tuple

import tensorflow as tf

from cheaper_nerf_tf.fields.pooling import check_poolable, group_mean, group_sum


def stratified_samples(near: tf.Tensor, far: tf.Tensor, num_samples: int, *,
                       lindisp: bool = False, seed: Optional[tf.Tensor] = None) -> tf.Tensor:
    """Samples in [near, far], one per bin of an even partition.

    Args:
      near, far: [R] bounds per ray.
      num_samples: S.
      lindisp: place bins evenly in disparity (1/z) instead of depth.
      seed: stateless seed; None places every sample at its bin's edge grid
        (linspace(near, far, S), the reference's deterministic mode).
    Returns:
      [R, S] sorted z values in [near, far].
    """
    near = tf.cast(near, tf.float32)[:, None]
    far = tf.cast(far, tf.float32)[:, None]
    t = tf.linspace(0.0, 1.0, num_samples)[None, :]
    if lindisp:
        z = 1.0 / (1.0 / tf.maximum(near, 1e-10) * (1.0 - t) + 1.0 / far * t)
    else:
        z = near * (1.0 - t) + far * t
    if seed is None or num_samples == 1:
        return tf.broadcast_to(z, [tf.shape(near)[0], num_samples])
    mids = 0.5 * (z[:, 1:] + z[:, :-1])
    upper = tf.concat([mids, z[:, -1:]], -1)
    lower = tf.concat([z[:, :1], mids], -1)
    u = tf.random.stateless_uniform(tf.shape(upper), seed=seed)
    return lower + (upper - lower) * u


def sample_pdf(bins: tf.Tensor, weights: tf.Tensor, num_samples: int, *,
               seed: Optional[tf.Tensor] = None) -> tf.Tensor:
    """Inverse-CDF samples from the piecewise-constant density given by weights.

    Weights are normalized per ray before a small floor (1e-5 of the mass, spread
    evenly) is added, so all-zero weights sample uniformly and tiny weights (1e-30)
    keep the histogram's shape. Gradients are stopped: samples are not differentiated.

    Args:
      bins: [R, M + 1] sorted bin edges.
      weights: [R, M] non-negative bin weights.
      num_samples: N.
      seed: stateless seed; None uses evenly spaced quantiles (deterministic).
    Returns:
      [R, N] sorted samples inside [bins[:, 0], bins[:, -1]].
    """
    bins = tf.stop_gradient(tf.cast(bins, tf.float32))
    pdf, uniform = normalised(weights)
    pdf = pdf + 1e-5 * uniform
    pdf = pdf / tf.reduce_sum(pdf, -1, keepdims=True)
    r = tf.shape(bins)[0]
    if seed is None:
        u = tf.broadcast_to(tf.linspace(0.0, 1.0, num_samples)[None], [r, num_samples])
    else:
        u = tf.random.stateless_uniform([r, num_samples], seed=seed)
    return tf.sort(inverse_cdf(bins, pdf, u), axis=-1)


def normalised(weights: tf.Tensor) -> Tuple[tf.Tensor, tf.Tensor]:
    """Per-ray bin probabilities of weights [R, M] (not finite or negative: 0; all 0:
    uniform), and the uniform ones [R, M]; gradients stopped."""
    weights = tf.stop_gradient(tf.cast(weights, tf.float32))
    weights = tf.where(tf.math.is_finite(weights), tf.maximum(weights, 0.0), 0.0)
    total = tf.reduce_sum(weights, -1, keepdims=True)
    uniform = tf.ones_like(weights) / tf.cast(tf.shape(weights)[-1], tf.float32)
    return tf.where(total > 0, weights / tf.where(total > 0, total, 1.0), uniform), uniform


def inverse_cdf(bins: tf.Tensor, pdf: tf.Tensor, u: tf.Tensor) -> tf.Tensor:
    """Where the piecewise-linear CDF of the bin probabilities pdf [R, M] (summing to 1)
    over the bin edges bins [R, M + 1] reaches each quantile u [R, N] in [0, 1]:
    [R, N], inside [bins[:, 0], bins[:, -1]], in u's order."""
    m = tf.shape(pdf)[-1]
    cdf = tf.math.cumsum(pdf, -1)
    cdf = tf.concat([tf.zeros_like(cdf[:, :1]), cdf[:, :-1], tf.ones_like(cdf[:, :1])], -1)
    idx = tf.searchsorted(cdf, u, side="right")  # cdf[idx - 1] <= u < cdf[idx]
    below = tf.maximum(idx - 1, 0)
    above = tf.minimum(idx, m)
    cdf_lo, cdf_hi = tf.gather(cdf, below, batch_dims=1), tf.gather(cdf, above, batch_dims=1)
    bin_lo, bin_hi = tf.gather(bins, below, batch_dims=1), tf.gather(bins, above, batch_dims=1)
    frac = tf.clip_by_value(tf.math.divide_no_nan(u - cdf_lo, cdf_hi - cdf_lo), 0.0, 1.0)
    return bin_lo + frac * (bin_hi - bin_lo)


def pool_samples(z_vals: tf.Tensor, deltas: tf.Tensor, k: int) -> Tuple[tf.Tensor, tf.Tensor]:
    """Cheaper-NeRF pooling of the sample parameters.

    The pooled sample sits at the mean of its k parameters (so its point is the mean of
    the k points, p = o + d mean(z)) and owns the union of their intervals: deltas are
    summed, never dropped, so the pooled quadrature still covers [near, far].

    Args: z_vals, deltas: [R, S]. Returns: z [R, S/k], deltas [R, S/k].
    """
    check_poolable(z_vals.shape[-1] if z_vals.shape[-1] is not None else k, k)
    return group_mean(z_vals, k), group_sum(deltas, k)
