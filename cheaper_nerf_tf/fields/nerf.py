"""The NeRF MLP and the field the renderer queries.

NeRFField is a Field (fields/base.py: the call on [R, S, 3] samples pooled by
pool_factor, query on flat pooled points, density); k = 1 is vanilla NeRF's.
"""

from __future__ import annotations

from typing import Optional, Sequence

import keras
import tensorflow as tf

from cheaper_nerf_tf.fields.encoding import PooledPointEmbedding


@keras.saving.register_keras_serializable(package="cheaper_nerf_tf")
class NeRFMLP(keras.Model):
    """The NeRF MLP (Mildenhall et al. 2020, fig. 7).

    `depth` ReLU layers of `width` units with the encoded input concatenated after each
    layer in `skips`; with view directions: a linear density head, a linear `width`
    feature, a `width // 2` ReLU layer on [feature, encoded view], a 3-unit rgb head;
    without: one linear 4-unit head (rgb logits, density logit).

    Call: points [P, Cp], views [P, Cv] or None -> rgb logits [P, 3], density logit [P, 1].
    """

    def __init__(self, depth: int = 8, width: int = 256, skips: Sequence[int] = (4,),
                 use_viewdirs: bool = True, **kwargs):
        super().__init__(**kwargs)
        self.depth, self.width = int(depth), int(width)
        self.skips = tuple(int(s) for s in skips)
        self.use_viewdirs = bool(use_viewdirs)
        policy = self.dtype_policy
        self.hidden = [keras.layers.Dense(self.width, activation="relu", dtype=policy,
                                          name=f"pts_{i}") for i in range(self.depth)]
        if self.use_viewdirs:
            self.density_head = keras.layers.Dense(1, dtype=policy, name="density")
            self.feature = keras.layers.Dense(self.width, dtype=policy, name="feature")
            self.view_layer = keras.layers.Dense(self.width // 2, activation="relu",
                                                 dtype=policy, name="views_0")
            self.rgb_head = keras.layers.Dense(3, dtype=policy, name="rgb")
        else:
            self.output_head = keras.layers.Dense(4, dtype=policy, name="output")

    def _trunk(self, points):
        h = points
        for i, layer in enumerate(self.hidden):
            h = layer(h)
            if i in self.skips:
                h = tf.concat([tf.cast(points, h.dtype), h], -1)
        return h

    def density_logit(self, points):
        """The density logit alone [P, 1] (no view branch): for occupancy refreshes."""
        h = self._trunk(points)
        return self.output_head(h)[:, 3:] if not self.use_viewdirs else self.density_head(h)

    def call(self, points, views=None):
        h = self._trunk(points)
        if not self.use_viewdirs:
            out = self.output_head(h)
            return out[:, :3], out[:, 3:]
        raw_sigma = self.density_head(h)
        h = tf.concat([self.feature(h), tf.cast(views, h.dtype)], -1)
        return self.rgb_head(self.view_layer(h)), raw_sigma

    def get_config(self):
        return {**super().get_config(), "depth": self.depth, "width": self.width,
                "skips": list(self.skips), "use_viewdirs": self.use_viewdirs}


@keras.saving.register_keras_serializable(package="cheaper_nerf_tf")
class NeRFField(keras.Model):
    """Embedding + MLP + activations: the learned field, in the contract above.

    The embedding (pooling, positional encoding), the density activation (relu, NeRF's;
    or softplus) and the sigmoid on rgb run in float32: under mixed precision only the
    MLP runs in 16 bits, its input features are rounded once (the final cast) and its
    logits are cast up before the activations, so a large density logit cannot overflow.
    """

    def __init__(self, depth: int = 8, width: int = 256, skips: Sequence[int] = (4,),
                 use_viewdirs: bool = True, multires: int = 10, multires_views: int = 4,
                 pool_factor: int = 1, density_activation: str = "relu", **kwargs):
        super().__init__(**kwargs)
        if density_activation not in ("relu", "softplus"):
            raise ValueError(f"density_activation must be relu or softplus, got "
                             f"{density_activation!r}")
        self.density_activation = density_activation
        self.use_viewdirs = bool(use_viewdirs)
        # the pooling and the encodings run in float32 whatever the MLP's precision: a
        # point rounded to bfloat16 (8 bits of mantissa) before sin(2^9 x) gives noise
        # in the top octaves; the MLP's first layer casts the finished features instead
        self.embedding = PooledPointEmbedding(pool_factor, multires, multires_views,
                                              dtype="float32", name="embedding")
        self.mlp = NeRFMLP(depth, width, skips, use_viewdirs, dtype=self.dtype_policy,
                           name="mlp")
        self._arch = {"depth": depth, "width": width, "skips": list(skips),
                      "use_viewdirs": use_viewdirs, "multires": multires,
                      "multires_views": multires_views, "pool_factor": pool_factor,
                      "density_activation": density_activation}

    @property
    def pool_factor(self) -> int:
        return self.embedding.pool_factor

    def set_mlp_policy(self, policy: str) -> None:
        """Run the MLP under another dtype policy (its variables are float32 under every
        policy, so weights and optimizer state carry over): functions traced afterwards
        compute in it, functions traced before keep theirs."""
        for layer in [self.mlp, *self.mlp.layers]:
            layer.dtype_policy = policy

    def build_for(self, num_samples: int) -> "NeRFField":
        """Create the weights by one call on a dummy batch (before checkpoint restore)."""
        self(tf.zeros([1, num_samples, 3]), tf.ones([1, 3]) / 3 ** 0.5)
        return self

    def call(self, points, viewdirs=None, noise_std: float = 0.0,
             noise_seed: Optional[tf.Tensor] = None):
        pooled, feats, views = self.embedding(points, viewdirs if self.use_viewdirs else None)
        shape = tf.shape(pooled)
        flat = tf.reshape(feats, [-1, self.embedding.point_dim])
        flat_views = None if views is None else tf.reshape(views, [-1, self.embedding.view_dim])
        rgb, sigma = self._heads(flat, flat_views, noise_std, noise_seed)
        return tf.reshape(rgb, tf.concat([shape[:2], [3]], 0)), tf.reshape(sigma, shape[:2])

    def query(self, points, viewdirs=None, noise_std: float = 0.0,
              noise_seed: Optional[tf.Tensor] = None):
        """The field at flat points [N, 3] (already pooled: no pooling here), each with its
        own view direction [N, 3] -> rgb [N, 3], sigma [N]."""
        feats = self.embedding.point_encoding(tf.convert_to_tensor(points))
        views = (self.embedding.view_encoding(tf.convert_to_tensor(viewdirs))
                 if self.use_viewdirs else None)
        return self._heads(feats, views, noise_std, noise_seed)

    def density(self, points):
        """sigma [N] at flat points [N, 3], without the view branch."""
        raw = self.mlp.density_logit(self.embedding.point_encoding(tf.convert_to_tensor(points)))
        return self._activate(tf.cast(raw[:, 0], tf.float32))

    def _heads(self, feats, views, noise_std, noise_seed):
        rgb_logits, raw = self.mlp(feats, views)
        raw = tf.cast(raw[:, 0], tf.float32)
        if noise_std > 0 and noise_seed is not None:
            raw += noise_std * tf.random.stateless_normal(tf.shape(raw), seed=noise_seed)
        return tf.sigmoid(tf.cast(rgb_logits, tf.float32)), self._activate(raw)

    def _activate(self, raw):
        return tf.nn.relu(raw) if self.density_activation == "relu" else tf.nn.softplus(raw)

    def get_config(self):
        return {**super().get_config(), **self._arch}
