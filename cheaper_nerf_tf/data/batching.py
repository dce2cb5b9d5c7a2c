"""Training rays as a tf.data pipeline: random pixels of the training images, as rays.

A batch is a pure function of (seed, step), so a resumed run sees the batches an
uninterrupted one would have, and nothing about the pipeline is checkpointed.
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.data.images import ImageSet, Split
from cheaper_nerf_tf.errors import UserError
from cheaper_nerf_tf.rendering.rays import ndc_rays, rays_from_pixels


def device_pixels(images) -> tf.Tensor:
    """Every pixel of images [N, H, W, 3] as one [N*H*W, 3] tensor: uint8 stays uint8 (a
    quarter of float32's memory; batches convert), float32 stays float32. A data.images.
    Split is copied in image by image into a variable, each image forgotten by the
    ImageSet once copied: the peak is the split once plus one image."""
    if not isinstance(images, Split):
        images = np.asarray(images)
        return tf.constant(images.reshape(-1, 3),
                           tf.uint8 if images.dtype == np.uint8 else tf.float32)
    n, h, w, _ = images.shape
    pixels = tf.Variable(tf.zeros([n * h * w, 3], tf.uint8), trainable=False)
    for k in range(n):
        pixels[k * h * w:(k + 1) * h * w].assign(images.take(k).reshape(-1, 3))
    return pixels


class RayBatcher:
    """Random training rays as a tf.data pipeline.

    A batch is a pure function of (seed, step): resuming at step s yields the batches an
    uninterrupted run would have seen, and nothing about the pipeline needs checkpointing.
    Pixels are drawn uniformly over all training images (with replacement); during the
    first `precrop_iters` steps only from the central `precrop_frac` of each image.
    `images` are [N, H, W, 3], uint8 (the batch divides by 255) or float32 in [0, 1], or
    a data.images.Split; `directions` [H, W, 3] the camera's ray of each pixel where it is
    not the centred pinhole of `focal` (Scene.directions).
    """

    def __init__(self, images: np.ndarray, poses: np.ndarray, focal: float, *,
                 batch_size: int, seed: int, precrop_iters: int = 0,
                 precrop_frac: float = 0.5, ndc_near: Optional[float] = None,
                 directions: Optional[np.ndarray] = None):
        self.images = device_pixels(images)  # [N*H*W, 3]
        self.poses = tf.constant(poses[:, :3, :4], tf.float32)
        self.n, self.h, self.w = images.shape[:3]
        self.focal = float(focal)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.precrop_iters = int(precrop_iters)
        self.ndc_near = ndc_near
        # a real lens's ray of every pixel (Scene.directions), looked up per batch
        self.table = None if directions is None else tf.constant(
            np.asarray(directions, np.float32).reshape(-1, 3))
        dh = max(1, int(self.h // 2 * precrop_frac))
        dw = max(1, int(self.w // 2 * precrop_frac))
        self.crop = (self.h // 2 - dh, self.h // 2 + dh, self.w // 2 - dw, self.w // 2 + dw)

    def batch(self, step: tf.Tensor, draw: Optional[tf.Tensor] = None) -> Dict[str, tf.Tensor]:
        """The batch of one step: origins, directions, viewdirs, rgb [B, 3], pixels [B, 3]
        (image, row, column) and step [].

        draw: the counter that seeds the random pixels (default: the step); distributed
        input pipelines give each replica's share its own draw.
        """
        step = tf.cast(step, tf.int64)
        draw = step if draw is None else tf.cast(draw, tf.int64)
        seed = tf.stack([tf.constant(self.seed, tf.int64), draw])
        u = tf.random.stateless_uniform([self.batch_size, 3], seed=seed, dtype=tf.float32)
        r0, r1, c0, c1 = self.crop
        crop = step < self.precrop_iters
        lo_r = tf.where(crop, float(r0), 0.0)
        hi_r = tf.where(crop, float(r1), float(self.h))
        lo_c = tf.where(crop, float(c0), 0.0)
        hi_c = tf.where(crop, float(c1), float(self.w))
        img = tf.minimum(tf.cast(u[:, 0] * self.n, tf.int64), self.n - 1)
        row = tf.minimum(tf.cast(lo_r + u[:, 1] * (hi_r - lo_r), tf.int64), self.h - 1)
        col = tf.minimum(tf.cast(lo_c + u[:, 2] * (hi_c - lo_c), tf.int64), self.w - 1)
        flat = (img * self.h + row) * self.w + col
        origins, dirs = rays_from_pixels(col, row, tf.gather(self.poses, img), self.h, self.w,
                                         self.focal, self.table)
        viewdirs = tf.math.l2_normalize(dirs, axis=-1)
        if self.ndc_near is not None:
            origins, dirs = ndc_rays(self.h, self.w, self.focal, self.ndc_near, origins, dirs)
        return {"origins": origins, "directions": dirs, "viewdirs": viewdirs,
                "rgb": self._colours(flat), "pixels": tf.stack([img, row, col], -1),
                "step": step}

    def _colours(self, flat: tf.Tensor) -> tf.Tensor:
        rgb = tf.gather(self.images, flat)
        if rgb.dtype == tf.uint8:
            return tf.cast(rgb, tf.float32) / 255.0
        return rgb

    def dataset(self, start_step: int, end_step: int, *, per_step: int = 1,
                pipeline: int = 0, num_pipelines: int = 1) -> tf.data.Dataset:
        """Batches for steps [start_step, end_step).

        With per_step > 1 (several local replicas consuming consecutive elements), each
        step yields per_step batches; element e of input pipeline p draws with counter
        1 + e * num_pipelines + p, so no two replicas on any worker share their rays.
        """
        if per_step == 1 and num_pipelines == 1:
            return tf.data.Dataset.range(start_step, end_step).map(self.batch).prefetch(2)
        ds = tf.data.Dataset.range(start_step * per_step, end_step * per_step)
        return ds.map(lambda e: self.batch(e // per_step, 1 + e * num_pipelines + pipeline)
                      ).prefetch(2)


def scene_batcher(scene, train_cfg, batch_size: int) -> RayBatcher:
    """The batcher of a scene's training split (a data.Scene and a TrainConfig)."""
    idx = scene.splits["train"]
    # an ImageSet hands its training images over (they then live in the batcher only)
    images = Split(scene.images, idx) if isinstance(scene.images, ImageSet) \
        else scene.images[idx]
    return RayBatcher(images, scene.poses[idx], scene.focal, batch_size=batch_size,
                      seed=train_cfg.seed, precrop_iters=train_cfg.precrop_iters,
                      precrop_frac=train_cfg.precrop_frac,
                      ndc_near=1.0 if scene.ndc else None, directions=scene.directions())


# pixels (image, row, column): the per-photo colour codes (--appearance) read the image
TRAIN_KEYS = ("origins", "directions", "viewdirs", "rgb", "pixels")


def train_dataset(batcher_for: Callable[[int], RayBatcher], strategy: tf.distribute.Strategy,
                  batch_size: int, start: int, end: int):
    """Ray batches for training steps [start, end) under a tf.distribute strategy.

    One global batch of batch_size rays per step on one device (from batcher_for(batch_size));
    with several replicas, each replica draws its own share of the global batch from its
    own input pipeline. Each element holds TRAIN_KEYS, each [B, 3].
    """
    def keys(b):
        return {k: b[k] for k in TRAIN_KEYS}

    replicas = strategy.num_replicas_in_sync
    if replicas == 1:
        return batcher_for(batch_size).dataset(start, end).map(keys)
    if batch_size % replicas:
        raise UserError(f"--batch_size={batch_size} does not split over {replicas} "
                        f"replicas: use a multiple of {replicas}")

    def dataset_fn(ctx: tf.distribute.InputContext):
        local = replicas // ctx.num_input_pipelines
        ds = batcher_for(ctx.get_per_replica_batch_size(batch_size)).dataset(
            start, end, per_step=local, pipeline=ctx.input_pipeline_id,
            num_pipelines=ctx.num_input_pipelines)
        return ds.map(keys)

    return strategy.distribute_datasets_from_function(dataset_fn)
