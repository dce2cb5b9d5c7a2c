"""A multiresolution hash encoding (Müller et al., Instant-NGP, SIGGRAPH 2022) and the real
spherical harmonics it pairs with for view directions, as Keras layers.

HashEncoding: L levels of grids over the unit cube, resolutions growing geometrically
from N_min to N_max,

    N_l = floor(N_min * b^l),  b = exp((ln N_max - ln N_min) / (L - 1)),

each with a table of T entries x F features. A point x in [0, 1]^3 is looked up at every
level: its cell's 8 corners v (integer coordinates in [0, N_l]) index the table densely,
i = v_x + v_y (N_l + 1) + v_z (N_l + 1)^2, where the (N_l + 1)^3 corners fit in T, and
by the spatial hash

    i = (v_x * 1  xor  v_y * 2654435761  xor  v_z * 805459861)  mod T

where they do not; the 8 entries are blended trilinearly. The level features are
concatenated: [N, 3] -> [N, L F]. Indices and interpolation weights are computed in
float32 and int64 whatever the layer's policy; only the finished features are cast to
the compute dtype. Points outside [0, 1]^3 are clamped onto it (the field zeroes their
density, as the occupancy grid drops them); a NaN coordinate reads as 0 and an infinite
one as the face it points to, on either kernel, so no input can index past a level.

Two implementations of the lookup, chosen by `kernel`: "tf" (below, in TensorFlow ops:
the reference, and what XLA compiles on a GPU) and "native" (the C++ ops of
cheaper_nerf_tf/native, 10x and more faster on a CPU; tests/test_native.py holds them equal);
"auto" takes native where it is available.
"""

from __future__ import annotations

import math
from typing import List

import keras
import numpy as np
import tensorflow as tf

from cheaper_nerf_tf import native

PRIMES = (1, 2654435761, 805459861)
# the 8 corners of a cell, as offsets [8, 3]
CORNERS = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], np.int64)


def level_resolutions(num_levels: int, min_res: int, max_res: int) -> List[int]:
    """N_l for l = 0 .. L - 1 (N_min alone for one level)."""
    if num_levels == 1:
        return [int(min_res)]
    b = math.exp((math.log(max_res) - math.log(min_res)) / (num_levels - 1))
    # the epsilon keeps N_max itself from flooring to N_max - 1 by round-off
    return [int(math.floor(min_res * b ** level + 1e-6)) for level in range(num_levels)]


def level_sizes(resolutions: List[int], table_size: int) -> List[int]:
    """Table entries per level: (N + 1)^3 where that fits in T (dense), else T (hashed)."""
    return [min((n + 1) ** 3, table_size) for n in resolutions]


@keras.saving.register_keras_serializable(package="cheaper_nerf_tf")
class HashEncoding(keras.layers.Layer):
    """Points in the unit cube [N, 3] -> features [N, num_levels * features_per_level].

    Args:
      num_levels: L; features_per_level: F; log2_table_size: log2 T (entries per level).
      min_res, max_res: N_min and N_max.
      kernel: "auto", "native" or "tf" (the module docstring); the attribute `kernel`
        holds what it resolved to ("native" or "tf").
    """

    def __init__(self, num_levels: int = 16, features_per_level: int = 2,
                 log2_table_size: int = 17, min_res: int = 16, max_res: int = 1024,
                 kernel: str = "auto", **kwargs):
        # the table is read and the points taken in float32 under every policy (no
        # autocast): only the finished features are cast to the compute dtype
        kwargs.setdefault("autocast", False)
        super().__init__(**kwargs)
        self.num_levels, self.features = int(num_levels), int(features_per_level)
        self.log2_table_size = int(log2_table_size)
        self.min_res, self.max_res = int(min_res), int(max_res)
        self.resolutions = level_resolutions(self.num_levels, self.min_res, self.max_res)
        self.sizes = level_sizes(self.resolutions, 2 ** self.log2_table_size)
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)[:-1]]).astype(np.int64)
        self.hashed = [(n + 1) ** 3 > 2 ** self.log2_table_size for n in self.resolutions]
        self.kernel_choice, self.kernel = kernel, native.resolve(kernel)

    @property
    def output_dim(self) -> int:
        return self.num_levels * self.features

    @property
    def input_dtype(self):
        return "float32"

    def build(self, input_shape=None):
        self.table = self.add_weight(
            name="table", shape=(int(sum(self.sizes)), self.features), dtype="float32",
            autocast=False, initializer=keras.initializers.RandomUniform(-1e-4, 1e-4))
        self.built = True

    def indices(self, corners: tf.Tensor) -> tf.Tensor:
        """Table rows [N, L, 8] of integer corner coordinates [N, L, 8, 3] (int64)."""
        rows = []
        for level, n in enumerate(self.resolutions):
            v = corners[:, level]
            if self.hashed[level]:
                h = tf.bitwise.bitwise_xor(tf.bitwise.bitwise_xor(
                    v[..., 0] * PRIMES[0], v[..., 1] * PRIMES[1]), v[..., 2] * PRIMES[2])
                i = tf.bitwise.bitwise_and(h, self.sizes[level] - 1)  # T is a power of 2
            else:
                i = v[..., 0] + v[..., 1] * (n + 1) + v[..., 2] * (n + 1) ** 2
            rows.append(i + int(self.offsets[level]))
        return tf.stack(rows, 1)

    def call(self, x):
        x = tf.cast(x, tf.float32)
        if self.kernel == "native":  # the C++ lookup clamps each coordinate as below
            return tf.cast(self.lookup(x), self.compute_dtype)
        # clip_by_value, but NaN (which fails x > 0) to 0, as the C++ lookup clamps
        x = tf.where(x > 0.0, tf.minimum(x, 1.0), 0.0)
        return tf.cast(self.lookup_tf(x), self.compute_dtype)

    def lookup(self, x: tf.Tensor) -> tf.Tensor:
        """The C++ lookup: points [N, 3] in [0, 1]^3 -> float32 features [N, L F]."""
        return native.encode(x, self.table, self.resolutions, self.offsets, self.sizes)

    def lookup_grad(self, x: tf.Tensor, d_features: tf.Tensor) -> tf.Tensor:
        """The table's gradient [rows, F] of sum(lookup(x) * d_features [N, L F])."""
        return native.encode_grad(x, tf.cast(d_features, tf.float32), self.resolutions,
                                  self.offsets, self.sizes, int(self.table.shape[0]))

    def lookup_tf(self, x: tf.Tensor) -> tf.Tensor:
        """The lookup in TensorFlow ops (the reference): [N, 3] in [0, 1]^3 -> float32
        features [N, L F]."""
        res = tf.constant(self.resolutions, tf.float32)  # [L]
        pos = x[:, None, :] * res[None, :, None]  # [N, L, 3]
        # the cell below the point; the upper face x = 1 belongs to the last cell
        cell = tf.minimum(tf.floor(pos), res[None, :, None] - 1.0)
        frac = pos - cell  # [N, L, 3] in [0, 1]
        corners = tf.cast(cell, tf.int64)[:, :, None, :] + CORNERS[None, None]  # [N, L, 8, 3]
        offset = tf.constant(CORNERS, tf.float32)[None, None]  # [1, 1, 8, 3]
        w = tf.reduce_prod(offset * frac[:, :, None, :]
                           + (1.0 - offset) * (1.0 - frac[:, :, None, :]), -1)  # [N, L, 8]
        values = tf.gather(self.table, self.indices(corners))  # [N, L, 8, F]
        feats = tf.reduce_sum(w[..., None] * values, 2)  # [N, L, F]
        return tf.reshape(feats, [-1, self.output_dim])

    def compute_output_shape(self, input_shape):
        return (input_shape[0], self.output_dim)

    def get_config(self):
        return {**super().get_config(), "num_levels": self.num_levels,
                "features_per_level": self.features, "log2_table_size": self.log2_table_size,
                "min_res": self.min_res, "max_res": self.max_res, "kernel": self.kernel_choice}


# Real spherical harmonics up to degree 4 (16 terms), orthonormal on the unit sphere; the
# closed forms in Cartesian coordinates of a unit vector (x, y, z).
_SH_C = (0.28209479177387814, 0.4886025119029199, 1.0925484305920792, 0.31539156525252005,
         0.5462742152960396, 0.5900435899266435, 2.890611442640554, 0.4570457994644658,
         0.3731763325901154, 1.445305721320277)


def spherical_harmonics(d: tf.Tensor) -> tf.Tensor:
    """The 16 real spherical harmonics of degree <= 3 (bands 0..3, 'degree 4' in
    Instant-NGP's counting) at unit directions d [N, 3] -> [N, 16], float32."""
    d = tf.cast(d, tf.float32)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    c = _SH_C
    xx, yy, zz = x * x, y * y, z * z
    # stacked as rows and transposed: a stack along the last axis copies 4 bytes at a
    # time (0.85 ms at a lego_100 step's 13k points, the transpose a tenth of it)
    return tf.transpose(tf.stack([
        tf.fill(tf.shape(x), c[0]),
        -c[1] * y, c[1] * z, -c[1] * x,
        c[2] * x * y, -c[2] * y * z, c[3] * (3.0 * zz - 1.0), -c[2] * x * z,
        c[4] * (xx - yy),
        c[5] * y * (yy - 3.0 * xx), c[6] * x * y * z, c[7] * y * (1.0 - 5.0 * zz),
        c[8] * z * (5.0 * zz - 3.0), c[7] * x * (1.0 - 5.0 * zz), c[9] * z * (xx - yy),
        c[5] * x * (3.0 * yy - xx),
    ], 0))
