"""Encodings, the NeRF MLP and the field contract."""

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.fields.encoding import PooledPointEmbedding, PositionalEncoding
from cheaper_nerf_tf.fields.nerf import NeRFField, NeRFMLP


def test_positional_encoding_values_shape_and_config():
    pe = PositionalEncoding(3)
    x = tf.constant([[0.5, -1.0, 2.0]])
    y = pe(x).numpy()
    assert y.shape == (1, 3 * (1 + 2 * 3)) and pe.output_dim(3) == 21
    expected = [0.5, -1.0, 2.0]
    for f in (1.0, 2.0, 4.0):
        expected += list(np.sin(f * np.array([0.5, -1.0, 2.0])))
        expected += list(np.cos(f * np.array([0.5, -1.0, 2.0])))
    np.testing.assert_allclose(y[0], expected, rtol=1e-6)
    clone = PositionalEncoding.from_config(pe.get_config())
    assert clone.num_freqs == 3 and clone.include_input


def test_pooled_embedding_equals_explicit_mean_then_encoding():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5, 16, 3)).astype(np.float32)
    views = rng.normal(size=(5, 3)).astype(np.float32)
    emb = PooledPointEmbedding(pool_factor=4, multires=6, multires_views=2)
    pooled, feats, vfeats = emb(tf.constant(pts), tf.constant(views))
    mean = pts.reshape(5, 4, 4, 3).mean(2)
    np.testing.assert_allclose(pooled.numpy(), mean, rtol=1e-6)
    np.testing.assert_allclose(feats.numpy(), PositionalEncoding(6)(mean).numpy(), rtol=1e-5,
                               atol=1e-6)
    assert vfeats.shape == (5, 4, 3 * 5)
    np.testing.assert_allclose(vfeats.numpy()[:, 2], PositionalEncoding(2)(views).numpy(),
                               rtol=1e-6)
    cfg = emb.get_config()
    assert (cfg["pool_factor"], cfg["multires"], cfg["multires_views"]) == (4, 6, 2)
    with pytest.raises(ConfigError, match="multiple of the pool factor"):
        emb(tf.zeros([2, 6, 3]))


def test_pool_factor_one_is_the_vanilla_embedding():
    pts = tf.random.stateless_normal([3, 8, 3], seed=[1, 2])
    pooled, feats, _ = PooledPointEmbedding(1, 4, 2)(pts)
    np.testing.assert_array_equal(pooled.numpy(), pts.numpy())
    np.testing.assert_allclose(feats.numpy(), PositionalEncoding(4)(pts).numpy())


def test_mlp_shapes_and_skip():
    mlp = NeRFMLP(depth=8, width=32, skips=(4,), use_viewdirs=True)
    rgb, sigma = mlp(tf.zeros([10, 63]), tf.zeros([10, 27]))
    assert rgb.shape == (10, 3) and sigma.shape == (10, 1)
    assert mlp.hidden[5].kernel.shape == (32 + 63, 32)  # the skip feeds layer 5
    no_views = NeRFMLP(depth=2, width=16, skips=(), use_viewdirs=False)
    rgb, sigma = no_views(tf.zeros([4, 63]))
    assert rgb.shape == (4, 3) and sigma.shape == (4, 1)
    assert NeRFMLP.from_config(mlp.get_config()).skips == (4,)


@pytest.mark.parametrize("pool", [1, 4])
def test_field_contract(pool):
    field = NeRFField(depth=2, width=16, multires=4, multires_views=2, pool_factor=pool)
    pts = tf.random.stateless_normal([6, 16, 3], seed=[0, 0])
    views = tf.math.l2_normalize(tf.random.stateless_normal([6, 3], seed=[0, 1]), -1)
    rgb, sigma = field(pts, views)
    assert rgb.shape == (6, 16 // pool, 3) and sigma.shape == (6, 16 // pool)
    assert rgb.dtype == tf.float32 and sigma.dtype == tf.float32
    assert np.all(sigma.numpy() >= 0) and np.all((rgb.numpy() >= 0) & (rgb.numpy() <= 1))
    assert field.pool_factor == pool and field.get_config()["pool_factor"] == pool


def test_field_in_bfloat16_returns_float32_and_survives_huge_logits():
    field = NeRFField(depth=2, width=16, multires=2, multires_views=1,
                      density_activation="softplus", dtype="mixed_bfloat16")
    field.build_for(4)
    assert field.mlp.hidden[0].compute_dtype == "bfloat16"
    # force a density logit of about 1e4: softplus must stay finite in float32
    head = field.mlp.density_head
    head.bias.assign(tf.constant([1e4]))
    rgb, sigma = field(tf.zeros([2, 4, 3]), tf.ones([2, 3]) / 3 ** 0.5)
    assert sigma.dtype == tf.float32 and np.all(np.isfinite(sigma.numpy()))
    assert sigma.numpy().min() > 9000


def _gamma64(x, num_freqs):
    """float64 positional encoding: per frequency i, [sin(2^i x), cos(2^i x)] [N, 3] each."""
    return [(np.sin(2.0 ** i * x), np.cos(2.0 ** i * x)) for i in range(num_freqs)]


@pytest.mark.parametrize("policy", ["float32", "mixed_bfloat16", "mixed_float16"])
def test_encoded_features_carry_only_the_final_casts_rounding(policy):
    """No point is rounded to 16 bits before it is encoded: against float64, every
    frequency's features are off by the cast of the finished features alone."""
    field = NeRFField(depth=2, width=16, multires=10, multires_views=4, dtype=policy)
    field.build_for(4)
    x = np.random.default_rng(0).uniform(-1.5, 1.5, (1000, 3))
    _, feats, _ = field.embedding(tf.constant(x[:, None, :], tf.float32))
    assert feats.dtype == tf.float32
    seen = tf.cast(feats[:, 0], field.mlp.hidden[0].compute_dtype)  # what the MLP sees
    seen = tf.cast(seen, tf.float64).numpy()
    for i, (s, c) in enumerate(_gamma64(x, 10)):
        got_s, got_c = seen[:, 3 + 6 * i:6 + 6 * i], seen[:, 6 + 6 * i:9 + 6 * i]
        err = max(np.abs(got_s - s).max(), np.abs(got_c - c).max())
        assert err < 1e-2, (policy, 2 ** i, err)


def test_a_16_bit_encoding_would_be_noise_in_the_top_octaves():
    """The defect the float32 embedding avoids (so the test above can fail)."""
    enc = PositionalEncoding(10, dtype="mixed_bfloat16")
    x = np.random.default_rng(0).uniform(-1.5, 1.5, (1000, 3))
    out = tf.cast(enc(tf.constant(x, tf.float32)), tf.float64).numpy()
    s9 = np.sin(2.0 ** 9 * x)
    assert np.abs(out[:, 3 + 6 * 9:6 + 6 * 9] - s9).max() > 0.3
