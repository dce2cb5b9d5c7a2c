"""Volume rendering as pure tensor functions: no Keras, no flags, no state.

Quadrature of the emission-absorption integral (NeRF eq. 3):
    tau_i   = sigma_i * delta_i                      optical depth of interval i
    alpha_i = 1 - exp(-tau_i)
    T_i     = exp(-sum_{j<i} tau_j)                  transmittance before interval i
    w_i     = T_i * alpha_i
    C       = sum_i w_i c_i + (1 - sum_i w_i) * background

Stability by construction: transmittance is exp(-exclusive cumsum), never a cumprod of
(1 - alpha); alpha uses expm1, exact for tiny tau; tau is capped at TAU_MAX, beyond which
exp(-tau) is 0 in float32 anyway, so +inf densities and 1e10 deltas stay finite in the
forward and the backward pass; divisions by the accumulated opacity are guarded. All
of this runs in float32 (or float64) whatever the MLP's precision.
"""

from __future__ import annotations

from typing import Dict, Tuple

import tensorflow as tf

from cheaper_nerf_tf import native

# exp(-TAU_MAX) underflows to 0 in float32 (the smallest subnormal is about exp(-103.3)),
# so capping tau there changes no float32 result; it only keeps sums and products finite.
TAU_MAX = 1e4
SIGMA_MAX = 1e30


def compute_deltas(z_vals: tf.Tensor, directions: tf.Tensor, far) -> tf.Tensor:
    """Interval lengths in world units for samples z_vals along rays.

    delta_i = (z_{i+1} - z_i) |d| and, for the last sample, (far - z_last) |d|: a
    finite far bound, not the reference's 1e10, so the last sample is not made opaque.

    Args:
      z_vals: [R, S] sorted sample parameters.
      directions: [R, 3] ray directions (not necessarily unit length).
      far: [R] or scalar far bound.
    Returns:
      [R, S] non-negative deltas.
    """
    z_vals = tf.convert_to_tensor(z_vals)
    far = tf.cast(far, z_vals.dtype)
    far = tf.broadcast_to(tf.reshape(far, [-1, 1]) if far.shape.rank else far,
                          tf.shape(z_vals[:, -1:]))
    last = tf.maximum(far - z_vals[:, -1:], 0.0)
    deltas = tf.concat([z_vals[:, 1:] - z_vals[:, :-1], last], axis=-1)
    return deltas * tf.norm(tf.cast(directions, z_vals.dtype), axis=-1, keepdims=True)


def optical_depth(sigma: tf.Tensor, deltas: tf.Tensor) -> tf.Tensor:
    """tau = sigma * delta, capped at TAU_MAX, with 0 * inf = 0 and finite gradients.

    Args: sigma, deltas: [...] non-negative. Returns: [...].
    """
    sigma = tf.convert_to_tensor(sigma)
    deltas = tf.cast(deltas, sigma.dtype)
    # Capping sigma first keeps sigma * delta at most about 1e40 (inf in float32, which
    # the cap on tau then removes) and keeps d(tau)/d(delta) finite.
    sigma = tf.minimum(tf.where(deltas > 0, sigma, tf.zeros_like(sigma)), SIGMA_MAX)
    return tf.minimum(sigma * deltas, TAU_MAX)


def compute_weights(sigma: tf.Tensor, deltas: tf.Tensor
                    ) -> Tuple[tf.Tensor, tf.Tensor, tf.Tensor]:
    """Compositing weights of a dense sample grid.

    Args:
      sigma: [R, S] non-negative densities.
      deltas: [R, S] interval lengths.
    Returns:
      weights [R, S] (w_i = T_i alpha_i), transmittance [R, S] (T_i, before sample i),
      alpha [R, S].
    """
    tau = optical_depth(sigma, deltas)
    alpha = -tf.math.expm1(-tau)
    trans = tf.exp(-tf.math.cumsum(tau, axis=-1, exclusive=True))
    return trans * alpha, trans, alpha


def composite(rgb: tf.Tensor, weights: tf.Tensor, z_vals: tf.Tensor,
              background: tf.Tensor) -> Dict[str, tf.Tensor]:
    """Per-ray colour, depth, disparity and opacity from weights.

    Args:
      rgb: [R, S, 3]; weights: [R, S]; z_vals: [R, S]; background: [3].
    Returns:
      rgb [R, 3], depth [R] (sum w z, NeRF's depth map), disp [R] (1 / normalized depth;
      0 where the ray is empty), acc [R].
    """
    rgb = tf.cast(rgb, weights.dtype)
    acc = tf.reduce_sum(weights, -1)
    color = tf.reduce_sum(weights[..., None] * rgb, -2)
    depth = tf.reduce_sum(weights * tf.cast(z_vals, weights.dtype), -1)
    return _finish(color, depth, acc, tf.cast(background, weights.dtype))


def _finish(color, depth, acc, background) -> Dict[str, tf.Tensor]:
    rgb = color + (1.0 - acc)[..., None] * background
    disp = acc / tf.maximum(depth, 1e-10)  # = 1 / (depth / acc), 0 where acc = 0
    return {"rgb": rgb, "depth": depth, "disp": disp, "acc": acc}


def _at_least_float32(sigma) -> tf.Tensor:
    """Compositing never runs in 16 bits: float64 stays, anything else becomes float32."""
    sigma = tf.convert_to_tensor(sigma)
    return sigma if sigma.dtype == tf.float64 else tf.cast(sigma, tf.float32)


def render_dense(rgb: tf.Tensor, sigma: tf.Tensor, z_vals: tf.Tensor, deltas: tf.Tensor,
                 background: tf.Tensor) -> Dict[str, tf.Tensor]:
    """Composite every sample. Shapes as compute_weights / composite; adds 'weights'."""
    weights, _, _ = compute_weights(_at_least_float32(sigma), deltas)
    out = composite(rgb, weights, z_vals, background)
    out["weights"] = weights
    return out


def exclusive_per_ray(x: tf.Tensor, ray_ids: tf.Tensor, num_rays) -> tf.Tensor:
    """sum_{j<i, same ray} x_j of packed x [K] (each ray's samples contiguous, ray_ids
    [K] sorted): a global cumsum minus each ray's offset. Pass float64: the global sum
    grows with K, and a float32 difference of two large sums loses later rays' terms."""
    offset = tf.math.cumsum(tf.math.unsorted_segment_sum(x, ray_ids, num_rays), exclusive=True)
    return tf.math.cumsum(x) - x - tf.gather(offset, ray_ids)


def render_packed(rgb: tf.Tensor, sigma: tf.Tensor, t: tf.Tensor, deltas: tf.Tensor,
                  ray_ids: tf.Tensor, num_rays, background: tf.Tensor,
                  kernel: str = "tf") -> Dict[str, tf.Tensor]:
    """Compositing of packed samples: flat [K] arrays, each ray's samples contiguous and
    in order (ray_ids sorted), as nerfacc keeps them.

    The per-ray exclusive cumsum of tau over the ragged rows is a global cumsum minus
    each ray's offset; it runs in float64 because the global sum grows with K and a
    float32 difference of two large sums would lose the transmittance of later rays.
    Per-ray sums are unsorted_segment_sums; a ray with no sample gets the background,
    acc = 0, depth = 0.

    Args:
      rgb: [K, 3]; sigma, t, deltas: [K] (t: where each sample sits, for depth);
      ray_ids: [K] int; num_rays: R; background: [3].
      kernel: "tf" (these ops), "native" (native.composite: the per-ray sums in one C++
        op and its gradient in one more, float32 only) or "auto" (native where the ops
        are available and the samples are not float64).
    Returns:
      rgb [R, 3], depth [R], disp [R], acc [R], weights [K].
    """
    sigma = _at_least_float32(sigma)
    dtype = sigma.dtype
    if dtype == tf.float32 and kernel != "tf" and native.resolve(kernel) == "native":
        color, depth, acc, w = native.composite(
            tf.cast(rgb, dtype), sigma, tf.cast(t, dtype), tf.cast(deltas, dtype), ray_ids,
            num_rays)
        out = _finish(color, depth, acc, tf.cast(background, dtype))
        out["weights"] = w
        return out
    ray_id = tf.cast(ray_ids, tf.int32)
    tau = tf.cast(optical_depth(sigma, tf.cast(deltas, dtype)), tf.float64)
    excl = exclusive_per_ray(tau, ray_id, num_rays)
    # round-off can leave a tiny negative: transmittance never exceeds 1
    trans = tf.cast(tf.exp(-tf.maximum(excl, 0.0)), dtype)
    w = trans * tf.cast(-tf.math.expm1(-tau), dtype)
    acc = tf.math.unsorted_segment_sum(w, ray_id, num_rays)
    color = tf.math.unsorted_segment_sum(w[:, None] * tf.cast(rgb, dtype), ray_id, num_rays)
    depth = tf.math.unsorted_segment_sum(w * tf.cast(t, dtype), ray_id, num_rays)
    out = _finish(color, depth, acc, tf.cast(background, dtype))
    out["weights"] = w
    return out


def render_masked(rgb: tf.Tensor, sigma: tf.Tensor, z_vals: tf.Tensor, deltas: tf.Tensor,
                  background: tf.Tensor, threshold: float = 0.0) -> Dict[str, tf.Tensor]:
    """Cheaper-NeRF's density mask: composite only samples with sigma > threshold.

    The kept samples are gathered with tf.boolean_mask into flat [K] arrays (row-major,
    so each ray's samples stay contiguous and in order) and composited packed
    (render_packed) with their original deltas, so with threshold 0 the result equals
    render_dense: a dropped sample has tau = 0 and changes neither T nor the sums.

    Args:
      rgb: [R, S, 3]; sigma: [R, S]; z_vals: [R, S]; deltas: [R, S]; background: [3].
    Returns:
      rgb [R, 3], depth [R], disp [R], acc [R], weights [R, S] (zeros where dropped),
      composited [] the number of samples composited.
    """
    sigma = _at_least_float32(sigma)
    mask = sigma > threshold
    idx = tf.where(mask)  # [K, 2] (ray, sample), row-major
    out = render_packed(tf.boolean_mask(rgb, mask), tf.boolean_mask(sigma, mask),
                        tf.boolean_mask(z_vals, mask), tf.boolean_mask(deltas, mask),
                        idx[:, 0], tf.shape(sigma)[0], background)
    out["weights"] = tf.scatter_nd(idx, out["weights"], tf.shape(sigma, out_type=tf.int64))
    out["composited"] = tf.shape(idx)[0]
    return out


def render_samples(rgb, sigma, z_vals, deltas, background, *, use_mask: bool,
                   threshold: float = 0.0) -> Dict[str, tf.Tensor]:
    """Dense or masked compositing; both return the same keys ('composited' counts the
    samples composited)."""
    if use_mask:
        return render_masked(rgb, sigma, z_vals, deltas, background, threshold)
    out = render_dense(rgb, sigma, z_vals, deltas, background)
    out["composited"] = tf.size(sigma)
    return out
