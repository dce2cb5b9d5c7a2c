"""One pass of the NeRF pipeline over a batch of rays: sample, query the field, composite.

Vanilla NeRF and Cheaper-NeRF share every line here; they differ only in the field's
pool factor (the PooledPointEmbedding inside it) and in whether compositing applies the
density mask. cheaper_occ adds an estimator (estimators.py: the occupancy grid) that
decides which samples reach the field, n_samples per ray pruned or samples along the
grid; the rest get sigma = 0, which the masked compositing drops exactly, so the kept
samples are composited with their original deltas.
"""

from __future__ import annotations

from typing import Dict, Optional, Tuple

import tensorflow as tf

from cheaper_nerf_tf.config import RenderConfig
from cheaper_nerf_tf.fields.base import Field
from cheaper_nerf_tf.rendering import compositing, marching, proposal, regularizers, sampling
from cheaper_nerf_tf.rendering.estimators import OccupancyEstimator, query_in_segments
from cheaper_nerf_tf.rendering.outputs import RayOutputs, StageOutput
from cheaper_nerf_tf.rendering.proposal import ProposalSampler
from cheaper_nerf_tf.rendering.rays import clip_to_box


def query_points(field: Field, points: tf.Tensor, viewdirs: tf.Tensor, **noise
                 ) -> Tuple[tf.Tensor, tf.Tensor]:
    """The field at flat, already pooled points [N, 3] with view directions [N, 3]
    -> rgb [N, 3], sigma [N] (field.query)."""
    return field.query(points, viewdirs, **noise)


def render_stage(field: Field, z_vals: tf.Tensor, origins: tf.Tensor, directions: tf.Tensor,
                 viewdirs: tf.Tensor, far: tf.Tensor, background: tf.Tensor, *,
                 use_mask: bool, mask_threshold: float = 0.0, noise_std: float = 0.0,
                 noise_seed: Optional[tf.Tensor] = None,
                 estimator: Optional[OccupancyEstimator] = None, early_stop: float = 0.0,
                 march_segments: int = 1, points_per_ray: int = 0,
                 distortion: bool = False) -> StageOutput:
    """Render rays [R] at samples z_vals [R, S] with one field.

    Deltas are computed on all S samples before pooling or masking; pooling sums them
    in groups of k = field.pool_factor, so the pooled quadrature still spans [near, far].
    With an estimator, the pooled points in empty cells are pruned before the field runs.

    Returns a StageOutput with weights and z_vals [R, S/k] (the pooled samples, which
    the fine stage samples from), and with distortion the rays' distortion loss (each
    sample's interval starting at its parameter, as compute_deltas measures it).
    """
    k = field.pool_factor
    deltas = compositing.compute_deltas(z_vals, directions, far)
    z_pooled, deltas_pooled = sampling.pool_samples(z_vals, deltas, k)
    if estimator is not None:
        # p = o + d mean(z) is the mean of the k points: the pooled points, directly
        points = origins[:, None, :] + directions[:, None, :] * z_pooled[..., None]
        pruned = estimator.sampling(field, points, z_pooled, deltas_pooled, viewdirs,
                                    early_stop=early_stop, segments=march_segments,
                                    noise_std=noise_std, noise_seed=noise_seed,
                                    points_per_ray=points_per_ray)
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
    # pruned points have sigma 0 and are not in count, so live <= count
    dist = None
    if distortion:
        widths = deltas_pooled / tf.norm(directions, axis=-1, keepdims=True)
        dist = regularizers.distortion_dense(out["weights"], tf.cast(z_pooled, tf.float32),
                                             tf.cast(widths, tf.float32))
    return StageOutput(out["rgb"], out["depth"], out["disp"], out["acc"],
                       composited=out["composited"], mlp_points=count,
                       live_points=tf.math.count_nonzero(sigma > 0, dtype=tf.int32),
                       pool=pool, samples=tf.size(z_vals), weights=out["weights"],
                       z_vals=z_pooled, distortion=dist)


def render_stage_packed(field: Field, origins: tf.Tensor, directions: tf.Tensor,
                        viewdirs: tf.Tensor, near: tf.Tensor, far: tf.Tensor,
                        background: tf.Tensor, estimator: OccupancyEstimator, *, step: float,
                        max_per_ray: int, use_mask: bool, mask_threshold: float = 0.0,
                        jitter_seed: Optional[tf.Tensor] = None, noise_std: float = 0.0,
                        noise_seed: Optional[tf.Tensor] = None, early_stop: float = 0.0,
                        march_segments: int = 1, points_per_ray: int = 0,
                        kernel: str = "auto", distortion: bool = False) -> StageOutput:
    """Render rays [R] with samples that follow the grid, pooled by the field's pool
    factor without crossing empty gaps (the estimator's march).

    points_per_ray > 0 bounds the MLP's work: when the K kept samples would give more
    than R * points_per_ray points, every ray is pooled by a larger factor k m, the
    smallest with K / (k m) <= R * points_per_ray (runs that end a group early add a few
    more points), as while the young grid is still mostly occupied.

    The field runs on the pooled points only, in march_segments pieces along the rays;
    with early_stop, a ray whose transmittance fell below early_stop is not evaluated in
    later pieces (its unevaluated points keep sigma = 0, which composites exactly as if
    they were absent). Cheaper-NeRF's density mask then drops sigma <= mask_threshold.

    kernel: marching.march_pooled's and compositing.render_packed's ("auto", "native",
    "tf"). distortion: also each
    ray's distortion loss over its composited samples' intervals.

    Returns a StageOutput (samples: those in occupied cells, before pooling; no
    weights or z_vals).
    """
    k = field.pool_factor
    num_rays = tf.shape(origins)[0]
    budget = tf.maximum(num_rays * points_per_ray, 1) if points_per_ray > 0 else 0
    pts, kept, factor = estimator.march(origins, directions, near, far, step, max_per_ray, k,
                                        budget, seed=jitter_seed, kernel=kernel)
    deltas = (pts.t_ends - pts.t_starts) * tf.gather(tf.norm(directions, axis=-1), pts.ray_ids)
    segments = max(1, march_segments if early_stop > 0 else 1)
    rgb, sigma, count = query_in_segments(
        field, pts.points, tf.gather(viewdirs, pts.ray_ids), pts.ray_ids, deltas,
        marching.segments_of(pts.order, segments), num_rays, segments=segments,
        early_stop=early_stop, noise_std=noise_std, noise_seed=noise_seed)
    keep = sigma > (mask_threshold if use_mask else -1.0)
    packed = [pts.ray_ids, rgb, sigma, pts.t_points, deltas]
    if distortion:
        packed += [pts.t_starts, pts.t_ends]
    # the density mask; where it drops nothing (the grid has left only live points, the
    # common case) the masks and their gradients are skipped: 0.9 ms of a 25-ms lego_100
    # step for the same tensors
    ray_ids, rgb, sigma_k, t_points, deltas, *ends = tf.cond(
        tf.reduce_all(keep), lambda: packed,
        lambda: [tf.boolean_mask(x, keep) for x in packed])
    out = compositing.render_packed(rgb, sigma_k, t_points, deltas, ray_ids, num_rays,
                                    background, kernel=kernel)
    dist = None
    if distortion:
        dist = regularizers.distortion_packed(out["weights"], ends[0], ends[1], ray_ids,
                                              num_rays)
    return StageOutput(out["rgb"], out["depth"], out["disp"], out["acc"],
                       composited=tf.reduce_sum(tf.cast(keep, tf.int32)), mlp_points=count,
                       live_points=tf.math.count_nonzero(sigma > 0, dtype=tf.int32),
                       pool=factor, samples=kept, distortion=dist)


def render_stage_proposal(field: Field, sampler: ProposalSampler, origins: tf.Tensor,
                          directions: tf.Tensor, viewdirs: tf.Tensor, near: tf.Tensor,
                          far: tf.Tensor, background: tf.Tensor, *, n_samples: int,
                          use_mask: bool, mask_threshold: float = 0.0,
                          seed: Optional[tf.Tensor] = None,
                          jitter_seed: Optional[tf.Tensor] = None, noise_std: float = 0.0,
                          distortion: bool = False) -> StageOutput:
    """Render rays [R] on the n_samples intervals the proposal rounds place
    (proposal.py), the field at their midpoints pooled by its pool factor (k intervals
    a point, their deltas summed: the paper's pooling on the proposal's samples).

    seed: training (annealed histograms, density noise, and each ray's interlevel loss
    in the output) or None (evaluation); jitter_seed: the rounds jittered (--perturb).
    Returns a StageOutput with weights and z_vals [R, n_samples / k] (the pooled
    intervals' weights and mean midpoints) and, in training, interlevel [R].
    """
    k = field.pool_factor
    props = sampler.sample(origins, directions, near, far, n_samples,
                           training=seed is not None, seed=jitter_seed)
    edges = props.edges
    z, points, deltas = proposal.intervals(origins, directions, edges)
    z_pooled, deltas_pooled = sampling.pool_samples(z, deltas, k)
    noise = ({"noise_std": noise_std, "noise_seed": seed}
             if noise_std > 0 and seed is not None else {})
    rgb, sigma = field(points, viewdirs, **noise)
    out = compositing.render_samples(rgb, sigma, z_pooled, deltas_pooled, background,
                                     use_mask=use_mask, threshold=mask_threshold)
    pooled_edges = edges[:, ::k]  # [R, n / k + 1]
    interlevel = dist = None
    if seed is not None:
        interlevel = proposal.interlevel_loss(pooled_edges, out["weights"], props.rounds)
    if distortion:
        dist = regularizers.distortion_dense(
            out["weights"], pooled_edges[:, :-1], pooled_edges[:, 1:] - pooled_edges[:, :-1])
    return StageOutput(out["rgb"], out["depth"], out["disp"], out["acc"],
                       composited=out["composited"], mlp_points=tf.size(sigma),
                       live_points=tf.math.count_nonzero(sigma > 0, dtype=tf.int32),
                       pool=tf.constant(k, tf.int32), samples=tf.size(z),
                       weights=out["weights"], z_vals=z_pooled, distortion=dist,
                       interlevel=interlevel)


def render_rays(coarse: Field, fine: Optional[Field], rays: Dict[str, tf.Tensor],
                near: tf.Tensor, far: tf.Tensor, background: tf.Tensor, cfg: RenderConfig, *,
                seed: Optional[tf.Tensor] = None, noise_std: float = 0.0,
                estimator: Optional[OccupancyEstimator] = None, aabb=None,
                distortion: bool = False,
                proposal_sampler: Optional[ProposalSampler] = None) -> RayOutputs:
    """Coarse (and fine, with n_importance > 0) rendering of a ray batch.

    Args:
      coarse, fine: fields; fine may be None when cfg.n_importance == 0.
      rays: origins, directions, viewdirs, each [R, 3].
      near, far: [R] or scalars.
      seed: a stateless [2] seed for training (stratified jitter, importance samples,
        density noise); None renders deterministically (evaluation).
      estimator: the occupancy grid's estimator, which prunes samples before the fields
        (the grid methods), or None.
      aabb: [2, 3] the scene box; rays are clipped to it when cfg.clips_rays.
      distortion: the final pass also gives each ray's distortion loss.
      proposal_sampler: the proposal estimator (cheaper_prop), which places the
        field's n_samples per ray; or None.
    Returns:
      RayOutputs: coarse, and fine (None without a fine stage).
    """
    cfg.require_resolved()
    o, d, v = rays["origins"], rays["directions"], rays["viewdirs"]
    r = tf.shape(o)[0]
    near = tf.broadcast_to(tf.cast(near, tf.float32), [r])
    far = tf.broadcast_to(tf.cast(far, tf.float32), [r])
    if cfg.clips_rays:
        if aabb is None:
            raise ValueError("ray clipping needs the scene box (aabb)")
        near, far = clip_to_box(o, d, near, far, aabb)
    seeds = [None] * 4 if seed is None else tf.unstack(
        tf.random.experimental.stateless_split(seed, 4))
    jitter = seeds[0] if cfg.perturb else None
    if proposal_sampler is not None:
        return RayOutputs(render_stage_proposal(
            coarse, proposal_sampler, o, d, v, near, far, background,
            n_samples=cfg.n_samples, use_mask=cfg.density_mask,
            mask_threshold=cfg.mask_threshold, seed=seeds[1], jitter_seed=jitter,
            noise_std=noise_std if seed is not None else 0.0, distortion=distortion))
    if estimator is not None and cfg.marches(aabb):
        step = marching.step_for(cfg, aabb)
        return RayOutputs(render_stage_packed(
            coarse, o, d, v, near, far, background, estimator, step=step,
            max_per_ray=marching.max_per_ray(aabb, step), use_mask=cfg.density_mask,
            mask_threshold=cfg.mask_threshold, jitter_seed=jitter,
            noise_std=noise_std if seed is not None else 0.0, noise_seed=seeds[1],
            early_stop=cfg.early_stop, march_segments=cfg.segments(True),
            points_per_ray=cfg.budget_per_ray(True), kernel=cfg.kernels,
            distortion=distortion))
    z = sampling.stratified_samples(near, far, cfg.n_samples, lindisp=cfg.lindisp, seed=jitter)
    common = dict(use_mask=cfg.density_mask, mask_threshold=cfg.mask_threshold,
                  noise_std=noise_std if seed is not None else 0.0, estimator=estimator,
                  early_stop=cfg.early_stop, march_segments=cfg.segments(False),
                  points_per_ray=cfg.budget_per_ray(False) if seed is not None else 0)
    two_pass = cfg.n_importance > 0 and fine is not None
    c = render_stage(coarse, z, o, d, v, far, background, noise_seed=seeds[1],
                     distortion=distortion and not two_pass, **common)
    if not two_pass:
        return RayOutputs(c)
    extra = sampling.sample_pdf(_midpoint_bins(c.z_vals, near, far), c.weights,
                                cfg.n_importance, seed=seeds[2] if cfg.perturb else None)
    z_fine = tf.sort(tf.concat([z, extra], -1), axis=-1)
    return RayOutputs(c, render_stage(fine, z_fine, o, d, v, far, background,
                                      noise_seed=seeds[3], distortion=distortion, **common))


def _midpoint_bins(z: tf.Tensor, near: tf.Tensor, far: tf.Tensor) -> tf.Tensor:
    """Bins [R, S + 1] around samples z [R, S]: midpoints, closed by near and far.

    Unlike the reference (bins between midpoints only, dropping the first and last
    weights) every coarse weight gets a bin, which also works for one coarse sample.
    """
    mids = 0.5 * (z[:, 1:] + z[:, :-1])
    return tf.concat([near[:, None], mids, far[:, None]], -1)
