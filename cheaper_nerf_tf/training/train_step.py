"""The compiled functions of a run: the train step and the chunk renderer.

tf.function is applied here only, so every other module runs eagerly in tests. Both
take what they use explicitly: the config, the fields, a RenderContext (the scene's
bounds and background, its box, the run's sampler), and for training the method (whose
loss terms the step sums), the optimizer, the step counter and the distribution
strategy.

Both are traced without AutoGraph (autograph=False), as is the grid's refresh
(estimators.py): the code they call is plain Python over tensors, whose one
data-dependent branch is an explicit tf.cond, and AutoGraph's first conversion of every
function a cheaper_hash step calls took nearly all of its first step (docs/roofline.md).
A Python `if` on a tensor there fails when it is traced.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Dict, Optional

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.evaluation import metrics
from cheaper_nerf_tf.fields import hash_field
from cheaper_nerf_tf.methods.hooks import StepStats
from cheaper_nerf_tf.rendering import pipeline
from cheaper_nerf_tf.rendering.appearance import PhotoColour, apply_to_outputs
from cheaper_nerf_tf.rendering.outputs import ChunkOutput, RayOutputs
from cheaper_nerf_tf.rendering.samplers import Sampler


@dataclasses.dataclass(frozen=True)
class RenderContext:
    """What rendering a run's rays needs besides the fields and the RenderConfig.

    near, far: the scene's ray bounds; background: [3] float32; aabb: [2, 3] the scene box
    (None when the scene has none); sampler: the run's (rendering/samplers.py; None: the
    config's stratified or coarse-to-fine one); appearance: the training photos' colour
    transforms (rendering/appearance.py; --appearance), applied in training alone.
    """

    near: float
    far: float
    background: tf.Tensor
    aabb: Optional[np.ndarray] = None
    sampler: Optional[Sampler] = None
    appearance: Optional[PhotoColour] = None

    @property
    def trainable_variables(self) -> list:
        """What the sampler trains (the proposal networks) and the photos' colour
        transforms, beside the fields."""
        out = [] if self.sampler is None else list(self.sampler.trainable_variables)
        return out + ([] if self.appearance is None else self.appearance.trainable_variables)

    def render(self, coarse, fine, rays, cfg: Config, **kwargs) -> RayOutputs:
        """pipeline.render_rays of a ray batch with this context."""
        return pipeline.render_rays(coarse, fine, rays, self.near, self.far, self.background,
                                    cfg.render, sampler=self.sampler, aabb=self.aabb, **kwargs)


def make_train_step(cfg: Config, method, coarse, fine, optimizer, step: tf.Variable,
                    ctx: RenderContext,
                    strategy: Optional[tf.distribute.Strategy] = None) -> Callable:
    """The compiled train step: one optimizer update on one global ray batch.

    The loss is the sum of the method's loss terms (Method.losses), in their order. Each
    replica renders its share of the batch and computes gradients of its loss
    divided by the number of replicas; the gradients are summed across replicas in
    cross-replica context (so the update is that of the global mean loss) and applied
    once, unless the loss or any gradient is non-finite: then the step is skipped
    (finite = 0 in the returned metrics). Applying in cross-replica context keeps the
    skip a plain tf.cond, with no synchronisation inside a branch.

    Returns step_fn(batch) -> StepStats (methods/hooks.py) of tensors.
    """
    strategy = strategy or tf.distribute.get_strategy()
    replicas = strategy.num_replicas_in_sync
    float16 = cfg.train.precision == "mixed_float16"
    variables = [v for f in (coarse, fine) if f is not None for v in f.trainable_variables]
    variables += ctx.trainable_variables

    def replica_step(batch):
        replica_ctx = tf.distribute.get_replica_context()
        replica = tf.cast(replica_ctx.replica_id_in_sync_group, tf.int64)
        seed = tf.stack([tf.constant(cfg.train.seed, tf.int64),
                         step * replicas + replica + 1])
        with tf.GradientTape() as tape, hash_field.for_backward():
            rendered = ctx.render(coarse, fine, batch, cfg, seed=seed,
                                  **method.train_render_options(cfg))
            if ctx.appearance is not None:  # in each training photo's own colours
                rendered = apply_to_outputs(ctx.appearance, rendered, batch["pixels"][:, 0])
            out = rendered.stages()
            target = batch["rgb"]
            terms = method.losses(cfg, rendered, target)
            loss = sum_terms(terms)
            scaled = loss / replicas
            if float16:
                scaled = optimizer.scale_loss(scaled)
        grads = tape.gradient(scaled, variables)
        f32 = lambda x: tf.cast(x, tf.float32)  # noqa: E731
        points = tf.add_n([f32(o.mlp_points) for o in out.values()])
        composited = tf.add_n([f32(o.composited) for o in out.values()])
        stats = StepStats(
            loss=loss, finite=tf.constant(1.0), mlp_points=points,
            composited_fraction=composited / tf.maximum(points, 1.0),
            coarse_composited=f32(out["coarse"].composited),
            pool_factor=f32(out["coarse"].pool),
            psnr={s: metrics.mse_to_psnr(tf.reduce_mean(tf.square(o.rgb - target)))
                  for s, o in out.items()},
            losses=terms,
            live_fraction={s: f32(o.live_points) / tf.maximum(f32(o.mlp_points), 1.0)
                           for s, o in out.items()})
        return stats, grads

    def apply(grads):
        optimizer.apply(grads, variables)
        return tf.no_op()

    def step_fn(batch):
        per_replica, per_replica_grads = strategy.run(replica_step, args=(batch,))
        stats = tf.nest.map_structure(
            lambda v: None if v is None else strategy.reduce(tf.distribute.ReduceOp.MEAN, v,
                                                             axis=None), per_replica)
        # totals over replicas, not means
        stats = stats._replace(mlp_points=stats.mlp_points * replicas,
                               coarse_composited=stats.coarse_composited * replicas)
        grads = [strategy.reduce(tf.distribute.ReduceOp.SUM, g, axis=None)
                 for g in per_replica_grads]
        finite = tf.math.is_finite(stats.loss)
        if not float16:  # LossScaleOptimizer checks (and skips) scaled gradients itself
            for g in grads:
                finite = tf.logical_and(finite, tf.reduce_all(tf.math.is_finite(g)))
        tf.cond(finite, lambda: apply(grads), lambda: tf.no_op())
        step.assign_add(1)
        return stats._replace(finite=tf.cast(finite, tf.float32))

    return tf.function(step_fn, reduce_retracing=True, autograph=False)


def sum_terms(terms: Dict[str, tf.Tensor]) -> tf.Tensor:
    """The loss: the terms added in their order (one after another, so that the sum's
    rounding follows the order the method gives them)."""
    values = list(terms.values())
    total = values[0]
    for v in values[1:]:
        total = total + v
    return total


def make_chunk_renderer(cfg: Config, coarse, fine, ctx: RenderContext) -> Callable:
    """Compiled deterministic rendering of a chunk of rays [C, 3] (no retracing):
    render_chunk(origins, directions, viewdirs) -> ChunkOutput."""
    spec = tf.TensorSpec([None, 3], tf.float32)

    @tf.function(input_signature=[spec, spec, spec], autograph=False)
    def render_chunk(origins, directions, viewdirs):
        out = ctx.render(coarse, fine, {"origins": origins, "directions": directions,
                                        "viewdirs": viewdirs}, cfg)
        f = out.final
        return ChunkOutput(f.rgb, f.depth, f.disp, f.acc, mlp_points=out.total("mlp_points"),
                           composited=out.total("composited"))

    return render_chunk
