"""One pass of the NeRF pipeline over a batch of rays: sample, query the field, composite.

Vanilla NeRF and Cheaper-NeRF share every line here; they differ only in the field's
pool factor (the PooledPointEmbedding inside it) and in whether compositing applies the
density mask. cheaper_occ adds an occupancy grid: samples in empty cells (and, with early
stopping, behind opaque matter) are removed with tf.boolean_mask before the MLP, which
then runs on the kept points only; the rest get sigma = 0, which the masked compositing
drops exactly, so the kept samples are composited with their original deltas.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, Optional, Tuple

import tensorflow as tf

from cheaper_nerf_tf import occupancy, render, sampling
from cheaper_nerf_tf.config import RenderConfig

Field = Callable[..., tuple]


def query_points(field: Field, points: tf.Tensor, viewdirs: tf.Tensor, **noise
                 ) -> Tuple[tf.Tensor, tf.Tensor]:
    """The field at flat, already pooled points [N, 3] with view directions [N, 3]
    -> rgb [N, 3], sigma [N]. Uses field.query when the field has it; otherwise the
    field contract with one sample per ray (for fields of pool factor 1)."""
    if hasattr(field, "query"):
        return field.query(points, viewdirs, **noise)
    if getattr(field, "pool_factor", 1) != 1:
        raise ValueError("a pooled field needs a query() method for flat points")
    rgb, sigma = field(points[:, None, :], viewdirs)
    return rgb[:, 0], sigma[:, 0]


def _pruned_field(field: Field, grid: occupancy.OccupancyGrid, points: tf.Tensor,
                  deltas: tf.Tensor, viewdirs: tf.Tensor, *, early_stop: float,
                  segments: int, noise_std: float, noise_seed: Optional[tf.Tensor]):
    """Run the field only where the grid is occupied (and the ray is not yet opaque).

    Args:
      points: [R, P, 3] pooled sample points; deltas: [R, P]; viewdirs: [R, 3].
      early_stop: transmittance below which a ray's later samples are not evaluated
        (0: off); segments: the ray is marched in this many pieces, the transmittance
        being checked between them (without gradient: it only selects samples).
    Returns:
      rgb [R, P, 3], sigma [R, P] (zeros where pruned), points [] (field evaluations).
    """
    r, p = tf.shape(points)[0], points.shape[1]
    live = grid.query(points) & (deltas > 0)
    segments = max(1, min(segments if early_stop > 0 else 1, p))
    edges = [round(i * p / segments) for i in range(segments + 1)]
    seeds = ([None] * segments if noise_seed is None else
             tf.unstack(tf.random.experimental.stateless_split(noise_seed, segments)))
    tau_max = -math.log(early_stop) if early_stop > 0 else None
    tau = tf.zeros([r])
    rgbs, sigmas, count = [], [], 0
    for g in range(segments):
        a, b = edges[g], edges[g + 1]
        keep = live[:, a:b]
        if tau_max is not None and g > 0:
            keep &= (tau < tau_max)[:, None]
        idx = tf.where(keep)  # [K, 2] (ray, sample within the segment)
        noise = ({} if noise_std <= 0 or seeds[g] is None else
                 {"noise_std": noise_std, "noise_seed": seeds[g]})
        rgb_k, sig_k = query_points(field, tf.gather_nd(points[:, a:b], idx),
                                    tf.gather(viewdirs, idx[:, 0]), **noise)
        shape = tf.stack([tf.cast(r, tf.int64), b - a])
        sigma = tf.scatter_nd(idx, tf.cast(sig_k, tf.float32), shape)
        rgbs.append(tf.scatter_nd(idx, tf.cast(rgb_k, tf.float32), tf.concat([shape, [3]], 0)))
        sigmas.append(sigma)
        count += tf.shape(idx)[0]
        if tau_max is not None:
            tau += tf.stop_gradient(tf.reduce_sum(render.optical_depth(sigma, deltas[:, a:b]),
                                                  -1))
    return tf.concat(rgbs, 1), tf.concat(sigmas, 1), count


def render_stage(field: Field, z_vals: tf.Tensor, origins: tf.Tensor, directions: tf.Tensor,
                 viewdirs: tf.Tensor, far: tf.Tensor, background: tf.Tensor, *,
                 use_mask: bool, mask_threshold: float = 0.0, noise_std: float = 0.0,
                 noise_seed: Optional[tf.Tensor] = None,
                 grid: Optional[occupancy.OccupancyGrid] = None, early_stop: float = 0.0,
                 march_segments: int = 1) -> Dict[str, tf.Tensor]:
    """Render rays [R] at samples z_vals [R, S] with one field.

    Deltas are computed on all S samples before pooling or masking; pooling sums them
    in groups of k = field.pool_factor, so the pooled quadrature still spans [near, far].
    With a grid, the pooled points in empty cells are pruned before the field runs.

    Returns:
      the compositing outputs (rgb [R, 3], depth, disp, acc [R], weights [R, S/k],
      kept []) plus z_vals [R, S/k] (the pooled parameters), points [] (MLP points) and
      live [] (MLP points with sigma > 0).
    """
    k = getattr(field, "pool_factor", 1)
    deltas = render.compute_deltas(z_vals, directions, far)
    z_pooled, deltas_pooled = sampling.pool_samples(z_vals, deltas, k)
    if grid is not None:
        # p = o + d mean(z) is the mean of the k points: the pooled points, directly
        points = origins[:, None, :] + directions[:, None, :] * z_pooled[..., None]
        rgb, sigma, count = _pruned_field(field, grid, points, deltas_pooled, viewdirs,
                                          early_stop=early_stop, segments=march_segments,
                                          noise_std=noise_std, noise_seed=noise_seed)
    else:
        points = origins[:, None, :] + directions[:, None, :] * z_vals[..., None]
        if noise_std > 0 and noise_seed is not None:
            rgb, sigma = field(points, viewdirs, noise_std=noise_std, noise_seed=noise_seed)
        else:
            rgb, sigma = field(points, viewdirs)
        count = tf.size(sigma)
    out = render.render_samples(rgb, sigma, z_pooled, deltas_pooled, background,
                                use_mask=use_mask, threshold=mask_threshold)
    out["z_vals"] = z_pooled
    out["points"] = count
    # evaluated points with density > 0 (pruned ones have sigma 0 and are not counted in
    # `points`): 0 on every sample means a dead stage, whatever the method
    out["live"] = tf.math.count_nonzero(sigma > 0, dtype=tf.int32)
    return out


def render_rays(coarse: Field, fine: Optional[Field], rays: Dict[str, tf.Tensor],
                near: tf.Tensor, far: tf.Tensor, background: tf.Tensor, cfg: RenderConfig, *,
                seed: Optional[tf.Tensor] = None, noise_std: float = 0.0,
                grid: Optional[occupancy.OccupancyGrid] = None, aabb=None
                ) -> Dict[str, Dict[str, tf.Tensor]]:
    """Coarse (and fine, with n_importance > 0) rendering of a ray batch.

    Args:
      coarse, fine: fields; fine may be None when cfg.n_importance == 0.
      rays: origins, directions, viewdirs, each [R, 3].
      near, far: [R] or scalars.
      seed: a stateless [2] seed for training (stratified jitter, importance samples,
        density noise); None renders deterministically (evaluation).
      grid: an occupancy grid that prunes samples before the fields (cheaper_occ).
      aabb: [2, 3] the scene box; rays are clipped to it when cfg.clips_rays.
    Returns:
      {'coarse': stage outputs, 'fine': stage outputs (absent without a fine stage)}.
    """
    o, d, v = rays["origins"], rays["directions"], rays["viewdirs"]
    r = tf.shape(o)[0]
    near = tf.broadcast_to(tf.cast(near, tf.float32), [r])
    far = tf.broadcast_to(tf.cast(far, tf.float32), [r])
    if cfg.clips_rays:
        if aabb is None:
            raise ValueError("ray clipping needs the scene box (aabb)")
        near, far = occupancy.clip_to_box(o, d, near, far, aabb)
    seeds = [None] * 4 if seed is None else tf.unstack(
        tf.random.experimental.stateless_split(seed, 4))
    jitter = seeds[0] if cfg.perturb else None
    z = sampling.stratified_samples(near, far, cfg.n_samples, lindisp=cfg.lindisp, seed=jitter)
    common = dict(use_mask=cfg.use_mask, mask_threshold=cfg.mask_threshold,
                  noise_std=noise_std if seed is not None else 0.0, grid=grid,
                  early_stop=cfg.early_stop, march_segments=cfg.march_segments)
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

    def query(self, points, viewdirs, **kwargs):
        """Flat points [N, 3] are pooled already: the wrapped (per-point) field at each."""
        return query_points(self.field, points, viewdirs)
