"""One pass of the NeRF pipeline over a batch of rays: sample, query the field, composite.

Vanilla NeRF and Cheaper-NeRF share every line here; they differ only in the field's
pool factor (the PooledPointEmbedding inside it) and in whether compositing applies the
density mask.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

import tensorflow as tf

from cheaper_nerf_tf import render, sampling
from cheaper_nerf_tf.config import RenderConfig

Field = Callable[..., tuple]


def render_stage(field: Field, z_vals: tf.Tensor, origins: tf.Tensor, directions: tf.Tensor,
                 viewdirs: tf.Tensor, far: tf.Tensor, background: tf.Tensor, *,
                 use_mask: bool, mask_threshold: float = 0.0, noise_std: float = 0.0,
                 noise_seed: Optional[tf.Tensor] = None) -> Dict[str, tf.Tensor]:
    """Render rays [R] at samples z_vals [R, S] with one field.

    Deltas are computed on all S samples before pooling or masking; pooling sums them
    in groups of k = field.pool_factor, so the pooled quadrature still spans [near, far].

    Returns:
      the compositing outputs (rgb [R, 3], depth, disp, acc [R], weights [R, S/k],
      kept []) plus z_vals [R, S/k] (the pooled parameters) and points [] (MLP points).
    """
    k = getattr(field, "pool_factor", 1)
    deltas = render.compute_deltas(z_vals, directions, far)
    z_pooled, deltas_pooled = sampling.pool_samples(z_vals, deltas, k)
    points = origins[:, None, :] + directions[:, None, :] * z_vals[..., None]
    if noise_std > 0 and noise_seed is not None:
        rgb, sigma = field(points, viewdirs, noise_std=noise_std, noise_seed=noise_seed)
    else:
        rgb, sigma = field(points, viewdirs)
    out = render.render_samples(rgb, sigma, z_pooled, deltas_pooled, background,
                                use_mask=use_mask, threshold=mask_threshold)
    out["z_vals"] = z_pooled
    out["points"] = tf.size(sigma)
    return out


def render_rays(coarse: Field, fine: Optional[Field], rays: Dict[str, tf.Tensor],
                near: tf.Tensor, far: tf.Tensor, background: tf.Tensor, cfg: RenderConfig, *,
                seed: Optional[tf.Tensor] = None, noise_std: float = 0.0
                ) -> Dict[str, Dict[str, tf.Tensor]]:
    """Coarse (and fine, with n_importance > 0) rendering of a ray batch.

    Args:
      coarse, fine: fields; fine may be None when cfg.n_importance == 0.
      rays: origins, directions, viewdirs, each [R, 3].
      near, far: [R] or scalars.
      seed: a stateless [2] seed for training (stratified jitter, importance samples,
        density noise); None renders deterministically (evaluation).
    Returns:
      {'coarse': stage outputs, 'fine': stage outputs (absent without a fine stage)}.
    """
    o, d, v = rays["origins"], rays["directions"], rays["viewdirs"]
    r = tf.shape(o)[0]
    near = tf.broadcast_to(tf.cast(near, tf.float32), [r])
    far = tf.broadcast_to(tf.cast(far, tf.float32), [r])
    seeds = [None] * 4 if seed is None else tf.unstack(
        tf.random.experimental.stateless_split(seed, 4))
    jitter = seeds[0] if cfg.perturb else None
    z = sampling.stratified_samples(near, far, cfg.n_samples, lindisp=cfg.lindisp, seed=jitter)
    common = dict(use_mask=cfg.use_mask, mask_threshold=cfg.mask_threshold,
                  noise_std=noise_std if seed is not None else 0.0)
    out = {"coarse": render_stage(coarse, z, o, d, v, far, background, noise_seed=seeds[1],
                                  **common)}
    if cfg.n_importance > 0 and fine is not None:
        c = out["coarse"]
        extra = sampling.sample_pdf(_midpoint_bins(c["z_vals"], near, far),
                                    c["weights"], cfg.n_importance,
                                    seed=seeds[2] if cfg.perturb else None)
        z_fine = tf.sort(tf.concat([z, extra], -1), axis=-1)
        out["fine"] = render_stage(fine, z_fine, o, d, v, far, background,
                                   noise_seed=seeds[3], **common)
    return out


def _midpoint_bins(z: tf.Tensor, near: tf.Tensor, far: tf.Tensor) -> tf.Tensor:
    """Bins [R, S + 1] around samples z [R, S]: midpoints, closed by near and far.

    Unlike the reference (bins between midpoints only, dropping the first and last
    weights) every coarse weight gets a bin, which also works for one coarse sample.
    """
    mids = 0.5 * (z[:, 1:] + z[:, :-1])
    return tf.concat([near[:, None], mids, far[:, None]], -1)


def final(out: Dict[str, Dict[str, tf.Tensor]]) -> Dict[str, tf.Tensor]:
    """The outputs that count: fine when there is a fine stage, else coarse."""
    return out.get("fine", out["coarse"])


class PooledField:
    """Wrap a per-point field (pool factor 1) so that it sees pooled points.

    Used to give the analytic scene the pooled-point embedding's geometry, so the
    renderer's quadrature can be measured without a network.
    """

    def __init__(self, field: Field, pool_factor: int):
        self.field = field
        self.pool_factor = int(pool_factor)

    def __call__(self, points, viewdirs, **kwargs):
        return self.field(sampling.group_mean(points, self.pool_factor), viewdirs)
