"""What a run is built from: its fields, scene box, occupancy grid and optimizer."""

from __future__ import annotations

from typing import Optional

import keras
import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.data import Scene
from cheaper_nerf_tf.fields.hash_field import HashField
from cheaper_nerf_tf.fields.nerf import NeRFField
from cheaper_nerf_tf.rendering import marching, occupancy


def build_field(cfg: Config, stage: str, policy: str, aabb=None):
    """The field of one stage: the hash field for cheaper_hash (over aabb [2, 3], the
    scene box), the NeRF field otherwise."""
    m = cfg.model
    fine = stage == "fine"
    n = cfg.render.n_samples + (cfg.render.n_importance if fine else 0)
    if cfg.render.use_hash:
        return HashField(np.asarray(aabb).reshape(-1), m.hash_levels, m.hash_features,
                         m.hash_log2_size, m.hash_min_res, m.hash_max_res, m.hash_hidden,
                         pool_factor=cfg.render.stage_pool_factor(stage), xla=m.hash_xla,
                         kernel=cfg.render.kernels, dtype=policy, name=stage).build_for(n)
    field = NeRFField(depth=m.fine_depth if fine else m.netdepth,
                      width=m.fine_width if fine else m.netwidth, skips=m.skips,
                      use_viewdirs=m.use_viewdirs, multires=m.multires,
                      multires_views=m.multires_views,
                      pool_factor=cfg.render.stage_pool_factor(stage),
                      density_activation=m.density_activation, dtype=policy, name=stage)
    return field.build_for(n)


def scene_box(cfg: Config, scene: Scene) -> Optional[np.ndarray]:
    """[2, 3] the box rays are clipped to and the grid covers: --aabb, else the scene's."""
    if cfg.render.aabb:
        return np.asarray(cfg.render.aabb, np.float32).reshape(2, 3)
    return None if scene.aabb is None else np.asarray(scene.aabb, np.float32).reshape(2, 3)


# the finest hash level resolves half a pixel of the training views, and never less than
# this (the thumbnail scenes' tuned value: lego_100 spans ~100 pixels, lego_200 ~210)
HASH_MIN_FINEST = 512


def pixels_across(scene: Scene, box: np.ndarray) -> float:
    """How many pixels of a training view the box's widest side spans: in NDC, where the
    image spans [-1, 1], side * W / 2; otherwise side * focal / the mean distance from
    the training cameras to the box's centre."""
    lo, hi = np.asarray(box, np.float64).reshape(2, 3)
    if scene.ndc:
        return float(max((hi[0] - lo[0]) * scene.width, (hi[1] - lo[1]) * scene.height) / 2)
    centres = scene.poses[scene.splits["train"], :3, 3]
    dist = float(np.linalg.norm(centres - (lo + hi) / 2, axis=-1).mean())
    return float((hi - lo).max() * scene.focal / max(dist, 1e-6))


def scene_hash_max_res(scene: Scene, box: np.ndarray) -> int:
    """--hash_max_res=0: the power of 2 at or above twice pixels_across (at least
    HASH_MIN_FINEST)."""
    need = 2.0 * pixels_across(scene, box)
    return int(max(HASH_MIN_FINEST, 2 ** int(np.ceil(np.log2(max(need, 1.0))))))


def build_grid(cfg: Config, scene: Scene, box: np.ndarray) -> occupancy.OccupancyGrid:
    """The occupancy grid of cheaper_occ over box [2, 3].

    Its threshold is on opacity over the interval an MLP point stands for: k marching
    steps (--render_step), or with n_samples per ray the coarse stage's pooled spacing
    (far - near) k / n_samples.
    """
    r = cfg.render
    k = r.stage_pool_factor("coarse")
    step = (marching.step_for(r, box) * k if r.marches(box)
            else (scene.far - scene.near) * k / r.n_samples)
    return occupancy.OccupancyGrid(box, r.occ_resolution, threshold=r.occ_threshold,
                                   decay=r.occ_decay, step_size=step, name="grid")


def lr_schedule(cfg: Config) -> keras.optimizers.schedules.LearningRateSchedule:
    """The reference's decay: lr = lrate * 0.1 ** (step / decay_steps)."""
    t = cfg.train
    return keras.optimizers.schedules.ExponentialDecay(t.lrate, t.decay_steps, 0.1)


class FusedAdam(keras.optimizers.Adam):
    """Keras's Adam with each variable's update one fused op: TensorFlow's
    ResourceApplyAdam, the same formula (lr_t = lr sqrt(1 - b2^t) / (1 - b1^t);
    m += (g - m)(1 - b1); v += (g^2 - v)(1 - b2); x -= lr_t m / (sqrt(v) + eps)) in one
    pass over the variable instead of about ten ops of as many passes. For the hash
    table's 0.9 M entries: 4.5 ms a step on one core of the Xeon, and the step's largest
    elementwise cost after the field. Weight decay (applied before update_step) and the
    slots are Keras's own, so checkpoints do not change. Under a strategy with several
    replicas, and with amsgrad, it is Keras's Adam.
    """

    def update_step(self, gradient, variable, learning_rate):
        if self.amsgrad or tf.distribute.get_strategy().num_replicas_in_sync > 1:
            return super().update_step(gradient, variable, learning_rate)
        dtype = variable.dtype
        step = tf.cast(self.iterations + 1, dtype)
        b1, b2 = tf.cast(self.beta_1, dtype), tf.cast(self.beta_2, dtype)
        index = self._get_variable_index(variable)
        tf.raw_ops.ResourceApplyAdam(
            var=variable.handle, m=self._momentums[index].handle,
            v=self._velocities[index].handle, beta1_power=tf.pow(b1, step),
            beta2_power=tf.pow(b2, step), lr=tf.cast(learning_rate, dtype), beta1=b1,
            beta2=b2, epsilon=tf.cast(self.epsilon, dtype), grad=tf.cast(gradient, dtype))


def make_optimizer(cfg: Config, variables=()) -> keras.optimizers.Optimizer:
    """Adam on lr_schedule (loss-scaled under mixed_float16); for cheaper_hash, Instant-NGP's
    settings (--hash_lrate, betas 0.9 and 0.99, eps 1e-15) with --hash_weight_decay on the
    MLP kernels only (variables: the fields' trainable variables, to exclude the rest)."""
    t = cfg.train
    if cfg.render.use_hash:
        opt = FusedAdam(
            learning_rate=keras.optimizers.schedules.ExponentialDecay(
                t.hash_lrate, t.decay_steps, 0.1),
            beta_1=0.9, beta_2=0.99, epsilon=1e-15, weight_decay=t.hash_weight_decay or None)
        if t.hash_weight_decay:
            opt.exclude_from_weight_decay(
                var_list=[v for v in variables if "kernel" not in v.path])
    else:
        opt = keras.optimizers.Adam(learning_rate=lr_schedule(cfg))
    if cfg.train.precision == "mixed_float16":
        opt = keras.optimizers.LossScaleOptimizer(opt)
    return opt
