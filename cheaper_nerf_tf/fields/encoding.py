"""Input embeddings as Keras layers: positional encoding and Cheaper-NeRF's pooled points."""

from __future__ import annotations

from typing import Optional, Tuple

import keras
import tensorflow as tf

from cheaper_nerf_tf.fields.pooling import check_poolable, group_mean


@keras.saving.register_keras_serializable(package="cheaper_nerf_tf")
class PositionalEncoding(keras.layers.Layer):
    """gamma(x) = [x, sin(2^0 x), cos(2^0 x), ..., sin(2^(L-1) x), cos(2^(L-1) x)].

    Frequencies are log-spaced powers of two (NeRF eq. 4, without the pi: the
    reference implementation's choice). Input [..., D] -> output [..., D (1 + 2L)]
    (D 2L without the input).
    """

    def __init__(self, num_freqs: int, include_input: bool = True, **kwargs):
        super().__init__(**kwargs)
        self.num_freqs = int(num_freqs)
        self.include_input = bool(include_input)

    def output_dim(self, input_dim: int = 3) -> int:
        return input_dim * (int(self.include_input) + 2 * self.num_freqs)

    def call(self, x):
        x = tf.convert_to_tensor(x)
        parts = [x] if self.include_input else []
        for i in range(self.num_freqs):
            f = float(2.0 ** i)
            parts += [tf.sin(f * x), tf.cos(f * x)]
        return tf.concat(parts, -1) if parts else x[..., :0]

    def compute_output_shape(self, input_shape):
        return tuple(input_shape[:-1]) + (self.output_dim(input_shape[-1]),)

    def get_config(self):
        return {**super().get_config(), "num_freqs": self.num_freqs,
                "include_input": self.include_input}


@keras.saving.register_keras_serializable(package="cheaper_nerf_tf")
class PooledPointEmbedding(keras.layers.Layer):
    """Cheaper-NeRF's embedding: average every k consecutive samples, then encode.

    p_j = (1/k) sum_{i in group j} p_i is encoded with PositionalEncoding; the ray's view
    direction is encoded once per ray and repeated for each pooled sample. With k = 1
    this is exactly the vanilla NeRF embedding.

    Call:
      points: [R, S, 3] samples in ray order (S divisible by k).
      viewdirs: [R, 3] unit view directions, or None.
    Returns:
      pooled points [R, S/k, 3], point features [R, S/k, 3 (1 + 2 L)], view features
      [R, S/k, 3 (1 + 2 L_views)] (None when viewdirs is None).
    """

    def __init__(self, pool_factor: int = 4, multires: int = 10, multires_views: int = 4,
                 **kwargs):
        super().__init__(**kwargs)
        if pool_factor < 1:
            raise ValueError(f"pool_factor must be >= 1, got {pool_factor}")
        self.pool_factor = int(pool_factor)
        self.multires = int(multires)
        self.multires_views = int(multires_views)
        self.point_encoding = PositionalEncoding(self.multires, dtype=self.dtype_policy)
        self.view_encoding = PositionalEncoding(self.multires_views, dtype=self.dtype_policy)

    def build(self, points_shape=None, viewdirs_shape=None):
        # no weights of its own; the encodings are stateless
        self.point_encoding.build(points_shape)
        self.view_encoding.build(viewdirs_shape)
        self.built = True

    @property
    def point_dim(self) -> int:
        return self.point_encoding.output_dim(3)

    @property
    def view_dim(self) -> int:
        return self.view_encoding.output_dim(3)

    def call(self, points, viewdirs=None) -> Tuple[tf.Tensor, tf.Tensor, Optional[tf.Tensor]]:
        points = tf.convert_to_tensor(points)
        if points.shape.rank != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be [num_rays, num_samples, 3], got {points.shape}")
        if points.shape[1] is not None:
            check_poolable(points.shape[1], self.pool_factor)
        pooled = group_mean(points, self.pool_factor)
        features = self.point_encoding(pooled)
        if viewdirs is None:
            return pooled, features, None
        views = self.view_encoding(tf.convert_to_tensor(viewdirs))
        views = tf.broadcast_to(views[:, None, :],
                                tf.concat([tf.shape(pooled)[:2], tf.shape(views)[-1:]], 0))
        return pooled, features, views

    def get_config(self):
        return {**super().get_config(), "pool_factor": self.pool_factor,
                "multires": self.multires, "multires_views": self.multires_views}
