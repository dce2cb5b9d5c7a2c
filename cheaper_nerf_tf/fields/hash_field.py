"""A field cheap enough for a CPU: the hash encoding and two tiny MLPs (Instant-NGP).

    sigma, geo = density_net(hash(x))          one hidden layer of 64; sigma = exp(raw)
    rgb        = colour_net([geo, SH(d)])      two hidden layers of 64 on 15 + 16 inputs

behind the same contract as NeRFField (fields/nerf.py): call on [R, S, 3] samples with
pooling by k, query and density on flat points. Points are mapped from the scene box to
the unit cube; outside the box sigma is exactly 0 (the occupancy grid drops them too).

The density is a truncated exp (Instant-NGP's): exp(raw) forward, its gradient with raw
clipped at 15 so that a large logit cannot blow up the update. It is never exactly 0
inside the box, so Cheaper-NeRF's density mask drops only the samples outside the box
and those the grid prunes (whose sigma is 0 by construction): for this field the mask
is exact and costs nothing, and it saves nothing beyond what the grid already saves.

The field's query runs under XLA (tf.function(jit_compile=True)), which compiles one
program per input shape: the points are padded to the next of a few fixed sizes
(BUCKETS, a factor sqrt(2) apart) and the padding is sliced off, so a run compiles at
most two programs (forward, and forward with backward) per bucket it meets (bucket_of
tells which one a count of points uses). The backward pass is its own XLA program (a
custom gradient that recomputes the forward): TensorFlow's own gradient of the lookup
is a sparse IndexedSlices over every corner of every level, which was 2-3x slower to
build and made Keras's Adam take its sparse path, ten times slower than a dense update
of the table (measured on the 2-core CPU: 160 against 6 ms a step for a 2^15 table).

On a CPU the encoding runs in C++ instead (HashEncoding's kernel "native",
cheaper_nerf_tf/native): a C++ op cannot run inside an XLA program, and beside it the
MLPs ran faster as TensorFlow's own ops (oneDNN) than under XLA (16384 points: 18% less
time forward and backward; docs/hash-field.md) and now run as one fused C++
op each way (native.mlp; mlp_kernel), so that query is unpadded and the table's
gradient is the encoding op's dense scatter-add.

With release_steps > 0 the levels are released coarse to fine (Neuralangelo's schedule):
a quarter of them from the start, the rest one after another over
release_steps, each fading in; a released level's features pass unchanged, a withheld
one's are multiplied by 0, so its table entries get no gradient until then. The weights
are a variable of the field (checkpointed), set by a training hook (LevelRelease).
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from typing import Optional, Sequence

import keras
import numpy as np
import tensorflow as tf

from cheaper_nerf_tf import native
from cheaper_nerf_tf.fields.contraction import contract
from cheaper_nerf_tf.fields.hash_encoding import HashEncoding, spherical_harmonics
from cheaper_nerf_tf.fields.pooling import check_poolable, group_mean

# padded point counts, a factor sqrt(2) apart, multiples of 256: 1024 .. 2^19
BUCKETS = tuple(int(256 * math.ceil(2 ** (10 + i / 2) / 256)) for i in range(19))
TRUNC_EXP_MAX = 15.0


def bucket_of(n: int) -> int:
    """The padded size of n points (n itself beyond the largest bucket: no XLA there)."""
    return next((b for b in BUCKETS if b >= n), n)


def _ref(variable):
    """A hashable key of a Keras or TensorFlow variable (the same for both)."""
    return (variable.value if isinstance(variable, keras.Variable) else variable).ref()


@tf.custom_gradient
def trunc_exp(x):
    """exp(x), with the gradient of exp(min(x, 15)) (Instant-NGP's density)."""
    y = tf.exp(x)

    def grad(dy):
        return dy * tf.exp(tf.minimum(x, TRUNC_EXP_MAX))

    return y, grad


def level_weights(step: float, steps: int, levels: int, features: int) -> np.ndarray:
    """[levels * features] float32 the coarse-to-fine release at `step`: level l's weight
    is clip(start + (levels - start) * step / steps - l, 0, 1), start = max(1, levels //
    4) levels released from step 0; all ones from `steps` on, and for steps = 0."""
    start = max(1, levels // 4)
    released = levels if steps <= 0 else start + (levels - start) * min(step / steps, 1.0)
    per_level = np.clip(released - np.arange(levels, dtype=np.float64), 0.0, 1.0)
    return np.repeat(per_level, features).astype(np.float32)


def inside_unit_cube(u):
    """[N] whether each point u [N, 3] (box-normalised) lies in [0, 1]^3."""
    return tf.reduce_all((u >= 0.0) & (u <= 1.0), -1)


# set while a training step is traced (for_backward): whether its fused MLPs keep their
# hidden activations (where that pays on this CPU); renders, traced apart, keep none
_KEEP = contextvars.ContextVar("keep_for_backward", default=False)


@contextlib.contextmanager
def for_backward(keep: Optional[bool] = None):
    """Within it, fused_dense keeps the hidden activations for the backward pass where
    native.mlp_keep says this CPU gains by it, or as keep says (a benchmark's choice):
    the training step's forward. The gradients are the same either way."""
    token = _KEEP.set(native.mlp_keep() if keep is None else bool(keep))
    try:
        yield
    finally:
        _KEEP.reset(token)


def fused_dense(x, layers: Sequence[keras.layers.Dense], bf16: bool = False):
    """Dense layers (ReLU'd but the last, which is linear) on float32 x [N, D] as one
    native.mlp call on their own variables -> [N, last units] float32; the first call
    builds the layers, as calling them would."""
    width = x.shape[-1]
    for layer in layers:
        if not layer.built:
            layer.build((None, width))
        width = layer.units
    keep = _KEEP.get() and not bf16
    return native.mlp(x, [layer.kernel for layer in layers], [layer.bias for layer in layers],
                      keep=keep, bf16=bf16)


@keras.saving.register_keras_serializable(package="cheaper_nerf_tf")
class HashField(keras.Model):
    """Hash encoding + tiny MLPs over a scene box, in the field contract.

    Args:
      aabb: [2, 3] (or 6 numbers) the box the encoding spans.
      num_levels, features_per_level, log2_table_size, min_res, max_res: HashEncoding's.
      hidden: units of the hidden layers; geo_features: the geometry features passed from
        the density network to the colour network.
      pool_factor: Cheaper-NeRF's k (1: every sample is an MLP point).
      xla: run the query under XLA with padded shapes.
      kernel: the encoding's implementation ("auto", "native", "tf": HashEncoding).
      contraction: "none", or how points are contracted before the box maps them
        (fields/contraction.py: "linf", "l2"; the box is then the contracted one).
      release_steps: the levels' coarse-to-fine release (level_weights; 0: all from the
        start, and no weights variable).
    """

    def __init__(self, aabb: Sequence[float] = (-1.5, -1.5, -1.5, 1.5, 1.5, 1.5),
                 num_levels: int = 16, features_per_level: int = 2, log2_table_size: int = 15,
                 min_res: int = 16, max_res: int = 512, hidden: int = 64,
                 geo_features: int = 15, pool_factor: int = 1, xla: bool = True,
                 kernel: str = "auto", contraction: str = "none", release_steps: int = 0,
                 **kwargs):
        super().__init__(**kwargs)
        box = np.asarray(aabb, np.float32).reshape(2, 3)
        self.contraction = str(contraction)
        self.lower = tf.constant(box[0])
        self.extent = tf.constant(box[1] - box[0])
        self.pool_factor = int(pool_factor)
        self.xla = bool(xla)
        self.layers_only = False  # mlp_kernel
        policy = self.dtype_policy
        self.encoding = HashEncoding(num_levels, features_per_level, log2_table_size, min_res,
                                     max_res, kernel=kernel, dtype=policy, name="encoding")
        self.release_steps = int(release_steps)
        self.level_weights = (keras.Variable(
            level_weights(0, self.release_steps, num_levels, features_per_level),
            trainable=False, name="level_weights") if self.release_steps > 0 else None)
        self.density_net = [keras.layers.Dense(hidden, activation="relu", dtype=policy,
                                               name="density_0"),
                            keras.layers.Dense(1 + geo_features, dtype=policy,
                                               name="density_out")]
        self.color_net = [keras.layers.Dense(hidden, activation="relu", dtype=policy,
                                             name="color_0"),
                          keras.layers.Dense(hidden, activation="relu", dtype=policy,
                                             name="color_1"),
                          keras.layers.Dense(3, dtype=policy, name="color_out")]
        self._arch = {"aabb": box.reshape(-1).tolist(), "num_levels": num_levels,
                      "features_per_level": features_per_level,
                      "log2_table_size": log2_table_size, "min_res": min_res,
                      "max_res": max_res, "hidden": hidden, "geo_features": geo_features,
                      "pool_factor": pool_factor, "xla": xla, "kernel": kernel,
                      "contraction": contraction, "release_steps": release_steps}
        spec = tf.TensorSpec([None, 3], tf.float32)
        self._jit = tf.function(self._query_dense, jit_compile=True,
                                input_signature=[spec, spec])
        self._jit_vjp = tf.function(self._vjp, jit_compile=True, input_signature=[
            spec, spec, spec, tf.TensorSpec([None], tf.float32)])

    # --- the contract --------------------------------------------------------------------
    def build_for(self, num_samples: int) -> "HashField":
        """Create the weights by one call on a dummy batch (before checkpoint restore)."""
        check_poolable(num_samples, self.pool_factor)
        self._query_dense(tf.zeros([1, 3]), tf.ones([1, 3]) / 3 ** 0.5)
        return self

    def call(self, points, viewdirs=None, noise_std: float = 0.0,
             noise_seed: Optional[tf.Tensor] = None):
        """points [R, S, 3], viewdirs [R, 3] -> rgb [R, S/k, 3], sigma [R, S/k]."""
        points = tf.convert_to_tensor(points, tf.float32)
        if points.shape[1] is not None:
            check_poolable(points.shape[1], self.pool_factor)
        pooled = group_mean(points, self.pool_factor)
        shape = tf.shape(pooled)
        views = tf.broadcast_to(tf.convert_to_tensor(viewdirs, tf.float32)[:, None, :],
                                tf.shape(pooled))
        rgb, sigma = self.query(tf.reshape(pooled, [-1, 3]), tf.reshape(views, [-1, 3]),
                                noise_std=noise_std, noise_seed=noise_seed)
        return tf.reshape(rgb, tf.concat([shape[:2], [3]], 0)), tf.reshape(sigma, shape[:2])

    def query(self, points, viewdirs=None, noise_std: float = 0.0,
              noise_seed: Optional[tf.Tensor] = None):
        """The field at flat, already pooled points [N, 3] with view directions [N, 3]
        -> rgb [N, 3], sigma [N] (float32)."""
        points = tf.convert_to_tensor(points, tf.float32)
        viewdirs = tf.convert_to_tensor(viewdirs, tf.float32)
        if self.uses_xla:
            rgb, raw = self._bucketed(points, viewdirs)
        else:
            rgb, raw = self._query_dense(points, viewdirs)
        if noise_std > 0 and noise_seed is not None:
            raw += noise_std * tf.random.stateless_normal(tf.shape(raw), seed=noise_seed)
        return rgb, self._activate(raw, points)

    @property
    def uses_xla(self) -> bool:
        """Whether the query runs under XLA: with xla and the TF encoding (the C++ one
        cannot run inside an XLA program, and its MLPs run faster as TF's own ops)."""
        return self.xla and self.encoding.kernel == "tf"

    def density(self, points):
        """sigma [N] at flat points [N, 3], without the colour network."""
        points = tf.convert_to_tensor(points, tf.float32)
        raw, _ = self._density_raw(points)
        return self._activate(raw, points)

    def set_mlp_policy(self, policy: str) -> None:
        """Run the MLPs (and the features' final cast) under another dtype policy; the
        variables are float32 under every policy."""
        for layer in [self, self.encoding, *self.density_net, *self.color_net]:
            layer.dtype_policy = policy

    def release(self, step: int) -> None:
        """Set the level weights for training at `step` (level_weights)."""
        if self.level_weights is not None:
            a = self._arch
            self.level_weights.assign(level_weights(step, self.release_steps, a["num_levels"],
                                                    a["features_per_level"]))

    # --- the networks --------------------------------------------------------------------
    def _unit(self, points):
        return (contract(points, self.contraction) - self.lower) / self.extent

    def _features(self, points):
        """The encoding's features [N, L F] at points [N, 3], withheld levels zeroed."""
        feats = self.encoding(self._unit(points))
        if self.level_weights is None:
            return feats
        return feats * tf.cast(self.level_weights, feats.dtype)

    def _density_raw(self, points):
        return self._density_net(self._features(points))

    def _density_net(self, feats):
        """The density logit [N] (float32) and geometry features from the encoding's
        features [N, L F]."""
        kernel = self.mlp_kernel
        if kernel != "keras":
            out = self._fused_density(feats, kernel)
            return out[:, 0], out[:, 1:]  # training takes native.field_head (_mlp) instead
        h = feats
        for layer in self.density_net:
            h = layer(h)
        return tf.cast(h[:, 0], tf.float32), h[:, 1:]

    def _fused_density(self, feats, kernel: str):
        """The density network's output [N, 1 + geo_features] through native.mlp."""
        return fused_dense(tf.cast(feats, tf.float32), self.density_net, kernel == "fused_bf16")

    def _query_dense(self, points, viewdirs):
        """rgb [N, 3] and the density logit [N] at points [N, 3] (float32 out)."""
        return self._mlp(self._features(points), viewdirs)

    @property
    def mlp_kernel(self) -> str:
        """How the MLPs run: "fused" (native.mlp, float32) beside the C++ encoding,
        "fused_bf16" (native.mlp with bfloat16 products) there under mixed_bfloat16 where
        the CPU has AVX512-BF16, else "keras" (the layers themselves; also wherever
        layers_only is set, the reference that benchmarks and tests compare with)."""
        if self.encoding.kernel != "native" or self.layers_only:
            return "keras"
        dtype = self.dtype_policy.compute_dtype
        if dtype == "float32":
            return "fused"
        return "fused_bf16" if dtype == "bfloat16" and native.mlp_bf16() else "keras"

    def _mlp(self, feats, viewdirs):
        """rgb [N, 3] and the density logit [N] (float32) from the encoding's features
        [N, L F] and view directions [N, 3]."""
        kernel = self.mlp_kernel
        if kernel != "keras":
            # the split, the harmonics and the concat as one op (1.1 ms of a lego_100
            # step in TF ops); the same bits as those ops run eagerly
            raw, h = native.field_head(self._fused_density(feats, kernel),
                                       tf.cast(viewdirs, tf.float32))
            return tf.sigmoid(fused_dense(h, self.color_net, kernel == "fused_bf16")), raw
        raw, geo = self._density_net(feats)
        h = tf.concat([geo, tf.cast(spherical_harmonics(viewdirs), geo.dtype)], -1)
        for layer in self.color_net:
            h = layer(h)
        return tf.sigmoid(tf.cast(h, tf.float32)), raw

    def _vjp(self, points, viewdirs, d_rgb, d_raw):
        """The gradients of sum(rgb d_rgb) + sum(raw d_raw) for the trainable variables
        (dense: the table's gradient is one tensor, not IndexedSlices)."""
        with tf.GradientTape() as tape:
            rgb, raw = self._query_dense(points, viewdirs)
            total = tf.reduce_sum(rgb * d_rgb) + tf.reduce_sum(raw * d_raw)
        return [tf.convert_to_tensor(g) for g in tape.gradient(total, self.trainable_variables)]

    def _xla_query(self, points, viewdirs):
        """_query_dense in XLA, forward and backward, for static shapes [B, 3]."""
        @tf.custom_gradient
        def run(p, d):
            rgb, raw = self._jit(p, d)

            def grad(d_rgb, d_raw, variables=None):
                grads = self._jit_vjp(p, d, d_rgb, d_raw)
                by_var = {_ref(v): g for v, g in zip(self.trainable_variables, grads)}
                return (None, None), [by_var[_ref(v)] for v in variables or ()]

            return (rgb, raw), grad

        return run(points, viewdirs)

    def _bucketed(self, points, viewdirs):
        """_query_dense under XLA at the next bucket's size (zero padding, sliced off).

        The padded size is a tensor, but it takes only BUCKETS' values at run time, and
        XLA compiles one program per shape it meets (beyond the largest bucket, the exact
        count: a render chunk never gets there with the default --chunk)."""
        n = tf.shape(points)[0]
        buckets = tf.constant(BUCKETS + (2 ** 31 - 1,), tf.int32)
        size = tf.maximum(tf.gather(buckets, tf.searchsorted(buckets, n[None])[0]), n)
        size = tf.where(size == buckets[-1], n, size)
        pad = [[0, size - n], [0, 0]]
        rgb, raw = self._xla_query(tf.pad(points, pad), tf.pad(viewdirs, pad))
        return rgb[:n], raw[:n]

    def _activate(self, raw, points):
        return tf.where(inside_unit_cube(self._unit(points)), trunc_exp(raw),
                        tf.zeros_like(raw))

    def get_config(self):
        return {**super().get_config(), **self._arch}
