"""One batch of rays through the NeRF pipeline: sample, query the field, composite.

    rays -> sampler.sample -> samples.evaluate(field) -> samples.composite -> StageOutput
         [-> sampler.resample from its weights -> the fine pass, the same way]

Every method runs these lines: they differ in their sampler (samplers.py: stratified or
coarse-to-fine; estimators.py: the occupancy grid, pruning or marching; proposal.py:
the proposal rounds), in the field's pool factor (Cheaper-NeRF's pooled points) and in
whether compositing applies the density mask. A pruned sample gets sigma = 0, which
the masked compositing drops exactly, so kept samples composite with their original
deltas.
"""

from __future__ import annotations

from typing import Dict, Optional

import tensorflow as tf

from cheaper_nerf_tf.config import RenderConfig
from cheaper_nerf_tf.fields.base import Field
from cheaper_nerf_tf.rendering import regularizers, samplers
from cheaper_nerf_tf.rendering.outputs import RayOutputs, StageOutput
from cheaper_nerf_tf.rendering.rays import clip_to_box
from cheaper_nerf_tf.rendering.samples import Noise, RayBatch

# probes a ray in the skipped stretch [0, near) where --empty_near is on
EMPTY_NEAR_PROBES = 4


def query_points(field: Field, points: tf.Tensor, viewdirs: tf.Tensor, **noise):
    """The field at flat, already pooled points [N, 3] with view directions [N, 3]
    -> rgb [N, 3], sigma [N] (field.query; the mesh export's colours)."""
    return field.query(points, viewdirs, **noise)


def render_pass(field: Field, rays: RayBatch, samples, background: tf.Tensor, *,
                use_mask: bool, threshold: float = 0.0, kernel: str = "auto",
                noise: Noise = Noise(), distortion: bool = False) -> StageOutput:
    """One pass: the field at a sampler's samples (samples.py), composited.

    use_mask, threshold: Cheaper-NeRF's density mask (drop sigma <= threshold); kernel:
    packed compositing's ("auto", "native", "tf"); noise: the density noise of a train
    step; distortion: also each ray's distortion loss over its composited intervals.
    """
    evaluated = samples.evaluate(field, rays, noise)
    return samples.composite(evaluated, rays, background, use_mask=use_mask,
                             threshold=threshold, distortion=distortion, kernel=kernel)


def render_rays(coarse: Field, fine: Optional[Field], rays: Dict[str, tf.Tensor],
                near: tf.Tensor, far: tf.Tensor, background: tf.Tensor, cfg: RenderConfig, *,
                sampler: Optional[samplers.Sampler] = None, seed: Optional[tf.Tensor] = None,
                noise_std: float = 0.0, aabb=None, distortion: bool = False,
                empty_near: bool = False) -> RayOutputs:
    """The passes of a ray batch: coarse, and fine where the sampler has two passes and
    a fine field is given.

    Args:
      coarse, fine: fields (fine may be None).
      rays: origins, directions, viewdirs, each [R, 3].
      near, far: [R] or scalars.
      sampler: where the samples go (samplers.py); None: the config's stratified or
        coarse-to-fine sampler (samplers.from_config).
      seed: a stateless [2] seed for training (jitter, importance samples, density
        noise, the sampler's loss terms); None renders deterministically (evaluation).
      aabb: [2, 3] the scene box; rays are clipped to it when cfg.clips_rays.
      distortion: the final pass also gives each ray's distortion loss.
      empty_near: in training, also each ray's optical depth over [0, near) in the final
        pass's field (regularizers.skipped_optical_depth), as the term "skipped_depth".
    Returns:
      RayOutputs: coarse, fine (None without a fine pass) and, in training, the
      sampler's per-ray loss terms.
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
    batch = RayBatch(o, d, v, near, far)
    sampler = sampler or samplers.from_config(cfg)
    training = seed is not None
    # one stream each: jitter, coarse noise, importance samples, fine noise
    seeds = [None] * 4 if seed is None else tf.unstack(
        tf.random.experimental.stateless_split(seed, 4))
    jitter, importance = (seeds[0], seeds[2]) if cfg.perturb else (None, None)
    fields = [coarse] if fine is None or sampler.passes < 2 else [coarse, fine]
    samples = sampler.sample(batch, pool=coarse.pool_factor, jitter=jitter, training=training)
    outs = []
    for i, field in enumerate(fields):
        if i:
            samples = sampler.resample(batch, samples, outs[-1], pool=field.pool_factor,
                                       seed=importance, training=training)
        noise = Noise(noise_std if training else 0.0, seeds[1 + 2 * i])
        outs.append(render_pass(field, batch, samples, background, use_mask=cfg.density_mask,
                                threshold=cfg.mask_threshold, kernel=cfg.kernels,
                                noise=noise, distortion=distortion and i == len(fields) - 1))
    terms = sampler.loss_terms(samples, outs[-1]) if training else {}
    if training and empty_near:
        # its own stream, folded from the seed so that the four above stay as they were
        probe_seed = tf.random.experimental.stateless_fold_in(seed, 4)
        terms = {**terms, "skipped_depth": regularizers.skipped_optical_depth(
            fields[-1].density, o, d, near, EMPTY_NEAR_PROBES, probe_seed)}
    return RayOutputs(*outs, terms=terms)
