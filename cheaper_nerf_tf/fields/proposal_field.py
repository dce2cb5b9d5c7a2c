"""A proposal network: the density alone, from a small hash grid and one narrow layer
(mip-NeRF 360's proposal MLP as nerfacto builds it on a CPU budget).

    sigma = trunc_exp(dense(relu(dense(hash(x)))))      zero outside the scene box

It never renders colour and never reaches the photometric loss: the interlevel loss
(rendering/proposal.py) trains it to bound the field's weights along each ray, so its
resolution need only say where the surface is, not what it looks like. Its variables
are float32 under every precision policy (it is a few percent of a step's work).
"""

from __future__ import annotations

from typing import Sequence

import keras
import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.fields.contraction import contract
from cheaper_nerf_tf.fields.hash_encoding import HashEncoding
from cheaper_nerf_tf.fields.hash_field import fused_dense, inside_unit_cube, trunc_exp


@keras.saving.register_keras_serializable(package="cheaper_nerf_tf")
class ProposalDensity(keras.Model):
    """Density [N] at points [N, 3] over a scene box.

    Args:
      aabb: [2, 3] (or 6 numbers) the box the encoding spans.
      num_levels, log2_table_size, min_res, max_res: HashEncoding's (2 features a level).
      hidden: units of the one hidden layer.
      kernel: the encoding's ("auto", "native", "tf").
      contraction: the field's (HashField's): points contracted before the box.
    """

    def __init__(self, aabb: Sequence[float], num_levels: int = 5, log2_table_size: int = 15,
                 min_res: int = 16, max_res: int = 128, hidden: int = 16,
                 kernel: str = "auto", contraction: str = "none", **kwargs):
        kwargs.setdefault("dtype", "float32")
        super().__init__(**kwargs)
        box = np.asarray(aabb, np.float32).reshape(2, 3)
        self.contraction = str(contraction)
        self.lower = tf.constant(box[0])
        self.extent = tf.constant(box[1] - box[0])
        self.encoding = HashEncoding(num_levels, 2, log2_table_size, min(min_res, max_res),
                                     max_res, kernel=kernel, name="encoding")
        self.hidden = keras.layers.Dense(hidden, activation="relu", name="density_0")
        self.out = keras.layers.Dense(1, name="density_out")
        self._arch = {"aabb": box.reshape(-1).tolist(), "num_levels": num_levels,
                      "log2_table_size": log2_table_size, "min_res": min_res,
                      "max_res": max_res, "hidden": hidden, "kernel": kernel,
                      "contraction": contraction}

    def build_for(self) -> "ProposalDensity":
        """Create the weights by one call (before a checkpoint restore)."""
        self(tf.zeros([1, 3]))
        return self

    def call(self, points):
        """points [N, 3] -> sigma [N] float32, exactly 0 outside the box."""
        u = (contract(tf.convert_to_tensor(points, tf.float32), self.contraction)
             - self.lower) / self.extent
        feats = self.encoding(u)
        if self.encoding.kernel == "native":  # one C++ op beside the C++ lookup
            raw = fused_dense(feats, [self.hidden, self.out])[:, 0]
        else:
            raw = self.out(self.hidden(feats))[:, 0]
        return tf.where(inside_unit_cube(u), trunc_exp(raw), tf.zeros_like(raw))

    def get_config(self):
        return {**super().get_config(), **self._arch}
