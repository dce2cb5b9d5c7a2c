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
from typing import Callable, Dict, NamedTuple, Optional, Tuple

import tensorflow as tf

from cheaper_nerf_tf.config import RenderConfig
from cheaper_nerf_tf.rendering import compositing, marching, occupancy, sampling

Field = Callable[..., tuple]
# what every stage returns, whatever its sampler: rgb [R, 3], depth, disp, acc [R] (the
# composited ray), kept [] (samples composited), points [] (MLP points), live [] (MLP
# points with sigma > 0), pool [] (the pool factor used: the field's, or larger where a
# point bound merged more), samples [] (samples before pooling)
STAGE_KEYS = ("rgb", "depth", "disp", "acc", "kept", "points", "live", "pool", "samples")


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


def _query_in_segments(field: Field, points: tf.Tensor, views: tf.Tensor, ray_ids: tf.Tensor,
                       deltas: tf.Tensor, segment: tf.Tensor, num_rays, *, segments: int,
                       early_stop: float, noise_std: float,
                       noise_seed: Optional[tf.Tensor]):
    """The field at flat points, piece by piece along the rays, with early stopping.

    Args:
      points: [N, 3] points to evaluate; views: [N, 3]; ray_ids: [N] their rays (in
        [0, num_rays)); deltas: [N] their intervals; segment: [N] int32 in [0, segments):
        the piece of its ray a point belongs to.
      early_stop: transmittance below which a ray's points in later pieces are not
        evaluated (0: off); the transmittance is accumulated without gradient (it only
        selects points).
    Returns:
      rgb [N, 3], sigma [N] (zeros where not evaluated), count [] (field evaluations).
    """
    seeds = ([None] * segments if noise_seed is None else
             tf.unstack(tf.random.experimental.stateless_split(noise_seed, segments)))
    tau_max = -math.log(early_stop) if early_stop > 0 else None
    tau = tf.zeros([num_rays])
    idxs, rgbs, sigmas = [], [], []
    for g in range(segments):
        sel = segment == g
        if tau_max is not None and g > 0:
            sel &= tf.gather(tau < tau_max, ray_ids)
        idx = tf.where(sel)[:, 0]
        noise = ({} if noise_std <= 0 or seeds[g] is None else
                 {"noise_std": noise_std, "noise_seed": seeds[g]})
        rgb_k, sig_k = query_points(field, tf.gather(points, idx), tf.gather(views, idx),
                                    **noise)
        idxs.append(idx)
        rgbs.append(tf.cast(rgb_k, tf.float32))
        sigmas.append(tf.cast(sig_k, tf.float32))
        if tau_max is not None:
            tau += tf.stop_gradient(tf.math.unsorted_segment_sum(
                compositing.optical_depth(sigmas[-1], tf.gather(deltas, idx)),
                tf.gather(ray_ids, idx), num_rays))
    where = tf.concat(idxs, 0)[:, None]
    n = tf.shape(ray_ids, out_type=tf.int64)
    sigma = tf.scatter_nd(where, tf.concat(sigmas, 0), n)
    rgb = tf.scatter_nd(where, tf.concat(rgbs, 0), tf.concat([n, [3]], 0))
    return rgb, sigma, tf.shape(where)[0]


class Pruned(NamedTuple):
    """The field's outputs at a stage's pooled samples after pruning.

    rgb [R, P, 3] and sigma [R, P] (zeros where pruned or merged away); z_vals and deltas
    [R, P] (a merged group's mean z in all its columns, its summed delta in its first);
    evaluated [] the field evaluations; merge [] int32 the columns merged per group (1:
    plain pruning).
    """

    rgb: tf.Tensor
    sigma: tf.Tensor
    z_vals: tf.Tensor
    deltas: tf.Tensor
    evaluated: tf.Tensor
    merge: tf.Tensor


def _kept(grid: occupancy.OccupancyGrid, points: tf.Tensor, deltas: tf.Tensor,
          segments: int, early_stop: float):
    """The pooled samples the grid keeps, and where a ray's pieces begin.

    Returns idx [K, 2] int64 (ray, column) in row-major order, edges [pieces - 1] int64
    (the first column of each later piece), pieces (1 without early stopping)."""
    p = points.shape[1]
    idx = tf.where(grid.query(points) & (deltas > 0))
    pieces = max(1, min(segments if early_stop > 0 else 1, p))
    edges = tf.constant([round(i * p / pieces) for i in range(1, pieces)], tf.int64)
    return idx, edges, pieces


def _prune(field: Field, grid: occupancy.OccupancyGrid, points: tf.Tensor,
           z_vals: tf.Tensor, deltas: tf.Tensor, viewdirs: tf.Tensor, *,
           early_stop: float, segments: int, noise_std: float,
           noise_seed: Optional[tf.Tensor]) -> Pruned:
    """Run the field only where the grid is occupied (and the ray is not yet opaque).

    Args:
      points: [R, P, 3] pooled sample points; z_vals, deltas: [R, P]; viewdirs: [R, 3].
      early_stop, segments: as _query_in_segments, the pieces being equal column ranges.
    """
    r, p = tf.shape(points)[0], points.shape[1]
    idx, edges, pieces = _kept(grid, points, deltas, segments, early_stop)
    segment = tf.cast(tf.searchsorted(edges, idx[:, 1], side="right"), tf.int32)
    rgb_k, sig_k, evaluated = _query_in_segments(
        field, tf.gather_nd(points, idx), tf.gather(viewdirs, idx[:, 0]), idx[:, 0],
        tf.gather_nd(deltas, idx), segment, r, segments=pieces, early_stop=early_stop,
        noise_std=noise_std, noise_seed=noise_seed)
    shape = tf.stack([tf.cast(r, tf.int64), p])
    return Pruned(tf.scatter_nd(idx, rgb_k, tf.concat([shape, [3]], 0)),
                  tf.scatter_nd(idx, sig_k, shape), z_vals, deltas, evaluated,
                  tf.constant(1, tf.int32))


def _prune_merged(field: Field, grid: occupancy.OccupancyGrid, points: tf.Tensor,
                  z_vals: tf.Tensor, deltas: tf.Tensor, viewdirs: tf.Tensor, *,
                  early_stop: float, segments: int, noise_std: float,
                  noise_seed: Optional[tf.Tensor], points_per_ray: int) -> Pruned:
    """_prune with the warm-up's point bound (points_per_ray > 0).

    Before the grid's first refresh nothing is pruned yet: if the K kept points exceed
    R * points_per_ray, each ray's kept points are merged in groups of m consecutive
    columns, m = ceil(K / (R * points_per_ray)): a group is the mean of its kept points,
    its z the mean z and its delta the sum of theirs (pruned columns inside a group are
    left out). A group's result goes to its first column and its z to all of its
    columns; the others keep sigma = 0, which composites as if absent. With m = 1 (and
    always once the grid has been refreshed) this is _prune, exactly.
    """
    r, p = tf.shape(points)[0], points.shape[1]
    idx, edges, pieces = _kept(grid, points, deltas, segments, early_stop)
    shape = tf.stack([tf.cast(r, tf.int64), p])
    budget = tf.cast(tf.maximum(r * points_per_ray, 1), tf.int64)
    kept = tf.shape(idx, out_type=tf.int64)[0]
    m = tf.minimum(tf.maximum(tf.constant(1, tf.int64), -(-kept // budget)), p)
    # a refreshed grid prunes: from then on the MLP sees Cheaper-NeRF's own points
    # (bounding them for good keeps the density smeared and the grid full)
    m = tf.where(grid.refreshes > 0, tf.constant(1, tf.int64), m)
    groups = -(-p // m)  # per ray
    group, slot = tf.unique(idx[:, 0] * groups + idx[:, 1] // m)  # in row-major order
    n = tf.shape(group)[0]
    count = tf.math.unsorted_segment_sum(tf.ones_like(slot, tf.float32), slot, n)
    by_group = tf.stack([group // groups, group % groups], -1)  # [G, 2] (ray, group)
    where = by_group * tf.stack([tf.constant(1, tf.int64), m])  # (ray, first column)
    g_points = tf.math.unsorted_segment_sum(tf.gather_nd(points, idx), slot, n) / count[:, None]
    g_z = tf.math.unsorted_segment_sum(tf.gather_nd(z_vals, idx), slot, n) / count
    g_deltas = tf.math.unsorted_segment_sum(tf.gather_nd(deltas, idx), slot, n)
    segment = tf.cast(tf.searchsorted(edges, where[:, 1], side="right"), tf.int32)
    rgb_k, sig_k, evaluated = _query_in_segments(
        field, g_points, tf.gather(viewdirs, where[:, 0]), where[:, 0], g_deltas, segment, r,
        segments=pieces, early_stop=early_stop, noise_std=noise_std, noise_seed=noise_seed)
    heads = tf.scatter_nd(where, tf.ones_like(g_z, tf.bool), shape)  # a group's first column
    # every column of a kept group takes its mean z, so z stays sorted along the ray
    g_shape = tf.stack([tf.cast(r, tf.int64), groups])
    col_group = tf.range(p, dtype=tf.int64) // m
    in_group = tf.gather(tf.scatter_nd(by_group, tf.ones_like(g_z, tf.bool), g_shape),
                         col_group, axis=1)
    z_out = tf.where(in_group, tf.gather(tf.scatter_nd(by_group, g_z, g_shape), col_group,
                                         axis=1), z_vals)
    return Pruned(tf.scatter_nd(where, rgb_k, tf.concat([shape, [3]], 0)),
                  tf.scatter_nd(where, sig_k, shape), z_out,
                  tf.where(heads, tf.scatter_nd(where, g_deltas, shape), deltas),
                  evaluated, tf.cast(m, tf.int32))


def render_stage(field: Field, z_vals: tf.Tensor, origins: tf.Tensor, directions: tf.Tensor,
                 viewdirs: tf.Tensor, far: tf.Tensor, background: tf.Tensor, *,
                 use_mask: bool, mask_threshold: float = 0.0, noise_std: float = 0.0,
                 noise_seed: Optional[tf.Tensor] = None,
                 grid: Optional[occupancy.OccupancyGrid] = None, early_stop: float = 0.0,
                 march_segments: int = 1, points_per_ray: int = 0) -> Dict[str, tf.Tensor]:
    """Render rays [R] at samples z_vals [R, S] with one field.

    Deltas are computed on all S samples before pooling or masking; pooling sums them
    in groups of k = field.pool_factor, so the pooled quadrature still spans [near, far].
    With a grid, the pooled points in empty cells are pruned before the field runs.

    Returns the STAGE_KEYS plus weights [R, S/k] and z_vals [R, S/k] (the pooled
    parameters, which the fine stage samples from).
    """
    k = getattr(field, "pool_factor", 1)
    deltas = compositing.compute_deltas(z_vals, directions, far)
    z_pooled, deltas_pooled = sampling.pool_samples(z_vals, deltas, k)
    if grid is not None:
        # p = o + d mean(z) is the mean of the k points: the pooled points, directly
        points = origins[:, None, :] + directions[:, None, :] * z_pooled[..., None]
        opts = dict(early_stop=early_stop, segments=march_segments, noise_std=noise_std,
                    noise_seed=noise_seed)
        pruned = (_prune_merged(field, grid, points, z_pooled, deltas_pooled, viewdirs,
                                points_per_ray=points_per_ray, **opts) if points_per_ray > 0
                  else _prune(field, grid, points, z_pooled, deltas_pooled, viewdirs, **opts))
        rgb, sigma, z_pooled, deltas_pooled = pruned[:4]
        count, pool = pruned.evaluated, pruned.merge * k
    else:
        points = origins[:, None, :] + directions[:, None, :] * z_vals[..., None]
        if noise_std > 0 and noise_seed is not None:
            rgb, sigma = field(points, viewdirs, noise_std=noise_std, noise_seed=noise_seed)
        else:
            rgb, sigma = field(points, viewdirs)
        count, pool = tf.size(sigma), tf.constant(k, tf.int32)
    out = compositing.render_samples(rgb, sigma, z_pooled, deltas_pooled, background,
                                use_mask=use_mask, threshold=mask_threshold)
    out["z_vals"] = z_pooled
    out["points"] = count
    out["pool"] = pool
    out["samples"] = tf.size(z_vals)
    # evaluated points with density > 0 (pruned ones have sigma 0 and are not counted in
    # `points`): 0 on every sample means a dead stage, whatever the method
    out["live"] = tf.math.count_nonzero(sigma > 0, dtype=tf.int32)
    return out


def render_stage_packed(field: Field, origins: tf.Tensor, directions: tf.Tensor,
                        viewdirs: tf.Tensor, near: tf.Tensor, far: tf.Tensor,
                        background: tf.Tensor, grid: occupancy.OccupancyGrid, *, step: float,
                        max_per_ray: int, use_mask: bool, mask_threshold: float = 0.0,
                        jitter_seed: Optional[tf.Tensor] = None, noise_std: float = 0.0,
                        noise_seed: Optional[tf.Tensor] = None, early_stop: float = 0.0,
                        march_segments: int = 1, points_per_ray: int = 0,
                        kernel: str = "auto") -> Dict[str, tf.Tensor]:
    """Render rays [R] with samples that follow the grid, pooled by the field's pool
    factor without crossing empty gaps (marching.march_pooled).

    points_per_ray > 0 bounds the MLP's work: when the K kept samples would give more
    than R * points_per_ray points, every ray is pooled by a larger factor k m, the
    smallest with K / (k m) <= R * points_per_ray (runs that end a group early add a few
    more points), as while the young grid is still mostly occupied.

    The field runs on the pooled points only, in march_segments pieces along the rays;
    with early_stop, a ray whose transmittance fell below early_stop is not evaluated in
    later pieces (its unevaluated points keep sigma = 0, which composites exactly as if
    they were absent). Cheaper-NeRF's density mask then drops sigma <= mask_threshold.

    kernel: marching.march_pooled's ("auto", "native", "tf").

    Returns the STAGE_KEYS (samples: the kept samples before pooling).
    """
    k = getattr(field, "pool_factor", 1)
    num_rays = tf.shape(origins)[0]
    budget = tf.maximum(num_rays * points_per_ray, 1) if points_per_ray > 0 else 0
    pts, kept, factor = marching.march_pooled(origins, directions, near, far, grid, step,
                                              max_per_ray, k, budget, seed=jitter_seed,
                                              kernel=kernel)
    deltas = (pts.t_ends - pts.t_starts) * tf.gather(tf.norm(directions, axis=-1), pts.ray_ids)
    segments = max(1, march_segments if early_stop > 0 else 1)
    rgb, sigma, count = _query_in_segments(
        field, pts.points, tf.gather(viewdirs, pts.ray_ids), pts.ray_ids, deltas,
        marching.segments_of(pts.order, segments), num_rays, segments=segments,
        early_stop=early_stop, noise_std=noise_std, noise_seed=noise_seed)
    keep = sigma > (mask_threshold if use_mask else -1.0)
    out = compositing.render_packed(tf.boolean_mask(rgb, keep), tf.boolean_mask(sigma, keep),
                               tf.boolean_mask(pts.t_points, keep),
                               tf.boolean_mask(deltas, keep),
                               tf.boolean_mask(pts.ray_ids, keep), num_rays, background)
    out.pop("weights")
    out["kept"] = tf.reduce_sum(tf.cast(keep, tf.int32))
    out["points"] = count
    out["live"] = tf.math.count_nonzero(sigma > 0, dtype=tf.int32)
    out["samples"] = kept
    out["pool"] = factor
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
    if grid is not None and cfg.marches(aabb):
        step = marching.step_for(cfg, aabb)
        return {"coarse": render_stage_packed(
            coarse, o, d, v, near, far, background, grid, step=step,
            max_per_ray=marching.max_per_ray(aabb, step), use_mask=cfg.use_mask,
            mask_threshold=cfg.mask_threshold, jitter_seed=jitter,
            noise_std=noise_std if seed is not None else 0.0, noise_seed=seeds[1],
            early_stop=cfg.early_stop, march_segments=cfg.segments(True),
            points_per_ray=cfg.budget_per_ray(True), kernel=cfg.kernels)}
    z = sampling.stratified_samples(near, far, cfg.n_samples, lindisp=cfg.lindisp, seed=jitter)
    common = dict(use_mask=cfg.use_mask, mask_threshold=cfg.mask_threshold,
                  noise_std=noise_std if seed is not None else 0.0, grid=grid,
                  early_stop=cfg.early_stop, march_segments=cfg.segments(False),
                  points_per_ray=cfg.budget_per_ray(False) if seed is not None else 0)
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
