"""Cheaper-NeRF's pooling along a ray: every k consecutive samples as one (their mean,
or the sum of their intervals). The fields pool their points with it; the renderer pools
the sample parameters (rendering/sampling.py: pool_samples)."""

from __future__ import annotations

import tensorflow as tf

from cheaper_nerf_tf.errors import ConfigError


def check_poolable(num_samples: int, pool_factor: int) -> None:
    if pool_factor < 1 or num_samples % pool_factor:
        raise ConfigError(f"{num_samples} samples per ray cannot be pooled in groups of "
                          f"{pool_factor}: make the sample count a multiple of the pool factor")


def _grouped(x: tf.Tensor, k: int) -> tf.Tensor:
    """[R, S, ...] -> [R, S/k, k, ...]: consecutive samples side by side."""
    shape = tf.shape(x)
    return tf.reshape(x, tf.concat([[shape[0], shape[1] // k, k], shape[2:]], 0))


def group_mean(x: tf.Tensor, k: int) -> tf.Tensor:
    """Mean of every k consecutive entries along axis 1: [R, S, ...] -> [R, S/k, ...]."""
    return x if k == 1 else tf.reduce_mean(_grouped(x, k), axis=2)


def group_sum(x: tf.Tensor, k: int) -> tf.Tensor:
    """Sum of every k consecutive entries along axis 1: [R, S, ...] -> [R, S/k, ...]."""
    return x if k == 1 else tf.reduce_sum(_grouped(x, k), axis=2)
