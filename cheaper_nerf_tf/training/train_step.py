"""The compiled functions of a run: the train step and the chunk renderer.

tf.function is applied here only, so every other module runs eagerly in tests. Both
take what they use explicitly: the config, the fields, a RenderContext (the scene's
bounds and background, its box and the occupancy grid), and for training the
optimizer, the step counter and the distribution strategy.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.evaluation import metrics
from cheaper_nerf_tf.rendering import pipeline
from cheaper_nerf_tf.rendering.estimators import OccupancyEstimator


@dataclasses.dataclass(frozen=True)
class RenderContext:
    """What rendering a run's rays needs besides the fields and the RenderConfig.

    near, far: the scene's ray bounds; background: [3] float32; aabb: [2, 3] the scene box
    (None when the scene has none); estimator: the occupancy grid's (the grid methods)
    or None.
    """

    near: float
    far: float
    background: tf.Tensor
    aabb: Optional[np.ndarray] = None
    estimator: Optional[OccupancyEstimator] = None

    def render(self, coarse, fine, rays, cfg: Config, **kwargs):
        """pipeline.render_rays of a ray batch with this context."""
        return pipeline.render_rays(coarse, fine, rays, self.near, self.far, self.background,
                                    cfg.render, estimator=self.estimator, aabb=self.aabb,
                                    **kwargs)


def make_train_step(cfg: Config, coarse, fine, optimizer, step: tf.Variable,
                    ctx: RenderContext,
                    strategy: Optional[tf.distribute.Strategy] = None) -> Callable:
    """The compiled train step: one optimizer update on one global ray batch.

    Each replica renders its share of the batch and computes gradients of its loss
    divided by the number of replicas; the gradients are summed across replicas in
    cross-replica context (so the update is that of the global mean loss) and applied
    once, unless the loss or any gradient is non-finite: then the step is skipped
    (finite = 0 in the returned metrics). Applying in cross-replica context keeps the
    skip a plain tf.cond, with no synchronisation inside a branch.

    Returns step_fn(batch) -> {loss, psnr_<stage>, mlp_points, kept_fraction (samples
    the mask keeps for compositing / MLP points), live_fraction_<stage> (the stage's MLP
    points with sigma > 0 / its MLP points), coarse_kept, finite}.
    """
    strategy = strategy or tf.distribute.get_strategy()
    replicas = strategy.num_replicas_in_sync
    float16 = cfg.train.precision == "mixed_float16"
    variables = [v for f in (coarse, fine) if f is not None for v in f.trainable_variables]

    def replica_step(batch):
        replica_ctx = tf.distribute.get_replica_context()
        replica = tf.cast(replica_ctx.replica_id_in_sync_group, tf.int64)
        seed = tf.stack([tf.constant(cfg.train.seed, tf.int64),
                         step * replicas + replica + 1])
        with tf.GradientTape() as tape:
            out = ctx.render(coarse, fine, batch, cfg, seed=seed,
                             noise_std=cfg.model.raw_noise_std)
            target = batch["rgb"]
            losses = {s: tf.reduce_mean(tf.square(o["rgb"] - target)) for s, o in out.items()}
            loss = tf.add_n(list(losses.values()))
            scaled = loss / replicas
            if float16:
                scaled = optimizer.scale_loss(scaled)
        grads = tape.gradient(scaled, variables)
        stats = {"loss": loss}
        for s, stage_loss in losses.items():
            stats[f"psnr_{s}"] = metrics.mse_to_psnr(stage_loss)
            stage_points = tf.maximum(tf.cast(out[s]["points"], tf.float32), 1.0)
            stats[f"live_fraction_{s}"] = tf.cast(out[s]["live"], tf.float32) / stage_points
        points = tf.add_n([tf.cast(o["points"], tf.float32) for o in out.values()])
        kept = tf.add_n([tf.cast(o["kept"], tf.float32) for o in out.values()])
        stats["mlp_points"] = points
        stats["kept_fraction"] = kept / tf.maximum(points, 1.0)
        stats["coarse_kept"] = tf.cast(out["coarse"]["kept"], tf.float32)
        stats["pool_factor"] = tf.cast(out["coarse"]["pool"], tf.float32)
        return stats, grads

    def apply(grads):
        optimizer.apply(grads, variables)
        return tf.no_op()

    def step_fn(batch):
        per_replica, per_replica_grads = strategy.run(replica_step, args=(batch,))
        stats = {k: strategy.reduce(tf.distribute.ReduceOp.MEAN, v, axis=None)
                 for k, v in per_replica.items()}
        for k in ("mlp_points", "coarse_kept"):  # totals over replicas, not means
            stats[k] = stats[k] * replicas
        grads = [strategy.reduce(tf.distribute.ReduceOp.SUM, g, axis=None)
                 for g in per_replica_grads]
        finite = tf.math.is_finite(stats["loss"])
        if not float16:  # LossScaleOptimizer checks (and skips) scaled gradients itself
            for g in grads:
                finite = tf.logical_and(finite, tf.reduce_all(tf.math.is_finite(g)))
        tf.cond(finite, lambda: apply(grads), lambda: tf.no_op())
        stats["finite"] = tf.cast(finite, tf.float32)
        step.assign_add(1)
        return stats

    return tf.function(step_fn, reduce_retracing=True)


def make_chunk_renderer(cfg: Config, coarse, fine, ctx: RenderContext) -> Callable:
    """Compiled deterministic rendering of a chunk of rays [C, 3] (no retracing):
    render_chunk(origins, directions, viewdirs) -> rgb [C, 3], depth, disp, acc [C],
    points [] and kept [] (summed over the stages)."""
    spec = tf.TensorSpec([None, 3], tf.float32)

    @tf.function(input_signature=[spec, spec, spec])
    def render_chunk(origins, directions, viewdirs):
        out = ctx.render(coarse, fine, {"origins": origins, "directions": directions,
                                        "viewdirs": viewdirs}, cfg)
        res = dict(pipeline.final(out))
        res["points"] = tf.add_n([tf.cast(o["points"], tf.int64) for o in out.values()])
        res["kept"] = tf.add_n([tf.cast(o["kept"], tf.int64) for o in out.values()])
        return {k: res[k] for k in ("rgb", "depth", "disp", "acc", "points", "kept")}

    return render_chunk
