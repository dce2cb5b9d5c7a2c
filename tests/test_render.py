"""Compositing, sampling and pooling against naive references."""

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.data.procedural import AnalyticScene
from cheaper_nerf_tf.fields import pooling
from cheaper_nerf_tf.fields.base import PooledField
from cheaper_nerf_tf.methods import render_config
from cheaper_nerf_tf.rendering import compositing, pipeline, sampling


def naive_composite(rgb, sigma, z, deltas, bg):
    """Float64 loops: T_i = prod_{j<i} exp(-sigma_j delta_j), w_i = T_i (1 - exp(-s_i d_i))."""
    r, s = sigma.shape
    out_rgb, depth, acc, weights = np.zeros((r, 3)), np.zeros(r), np.zeros(r), np.zeros((r, s))
    for i in range(r):
        t = 1.0
        for j in range(s):
            w = t * (1.0 - np.exp(-sigma[i, j] * deltas[i, j]))
            weights[i, j] = w
            out_rgb[i] += w * rgb[i, j]
            depth[i] += w * z[i, j]
            acc[i] += w
            t *= np.exp(-sigma[i, j] * deltas[i, j])
        out_rgb[i] += (1.0 - acc[i]) * bg
    return out_rgb, depth, acc, weights


def random_case(seed, r=7, s=12, zero_frac=0.5):
    rng = np.random.default_rng(seed)
    z = np.sort(rng.uniform(2.0, 6.0, (r, s)), axis=1)
    d = rng.normal(size=(r, 3))
    far = np.full(r, 6.0)
    sigma = rng.exponential(2.0, (r, s)) * (rng.random((r, s)) >= zero_frac)
    rgb = rng.random((r, s, 3))
    return z, d, far, sigma, rgb


def test_deltas_scale_with_direction_norm_and_end_at_far():
    z = tf.constant([[2.0, 3.0, 5.0]])
    d = tf.constant([[0.0, 0.0, -2.0]])
    np.testing.assert_allclose(compositing.compute_deltas(z, d, 6.0).numpy(), [[2.0, 4.0, 2.0]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dense_compositing_matches_float64_reference(seed):
    z, d, far, sigma, rgb = random_case(seed)
    deltas = compositing.compute_deltas(tf.constant(z), tf.constant(d), tf.constant(far)).numpy()
    bg = np.array([1.0, 0.5, 0.0])
    out = compositing.render_dense(tf.constant(rgb, tf.float32), tf.constant(sigma, tf.float32),
                              tf.constant(z, tf.float32), tf.constant(deltas, tf.float32),
                              tf.constant(bg, tf.float32))
    ref_rgb, ref_depth, ref_acc, ref_w = naive_composite(rgb, sigma, z, deltas, bg)
    np.testing.assert_allclose(out["rgb"].numpy(), ref_rgb, atol=1e-5)
    np.testing.assert_allclose(out["depth"].numpy(), ref_depth, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out["acc"].numpy(), ref_acc, atol=1e-6)
    np.testing.assert_allclose(out["weights"].numpy(), ref_w, atol=1e-6)


CASES = {"many_zeros": 0.6, "all_zero": 1.0, "none_zero": 0.0}


@pytest.mark.parametrize("case", list(CASES) + ["single_kept"])
def test_masked_compositing_equals_dense(case):
    z, d, far, sigma, rgb = random_case(11, zero_frac=CASES.get(case, 1.0))
    if case == "single_kept":
        sigma[3, 5] = 4.0
    deltas = compositing.compute_deltas(tf.constant(z), tf.constant(d), tf.constant(far))
    args = [tf.constant(x, tf.float32) for x in (rgb, sigma, z, deltas.numpy())]
    bg = tf.constant([1.0, 1.0, 1.0])
    dense = compositing.render_dense(*args, bg)
    masked = compositing.render_masked(*args, bg)
    for k in ("rgb", "depth", "acc", "disp", "weights"):
        np.testing.assert_allclose(masked[k].numpy(), dense[k].numpy(), rtol=2e-6, atol=2e-6,
                                   err_msg=k)
    assert int(masked["composited"]) == int(np.sum(sigma > 0))
    if case == "all_zero":
        np.testing.assert_array_equal(masked["rgb"].numpy(), 1.0)
        np.testing.assert_array_equal(masked["acc"].numpy(), 0.0)
        assert np.all(np.isfinite(masked["depth"].numpy()))
        assert np.all(np.isfinite(masked["disp"].numpy()))


def test_masked_compositing_keeps_precision_over_many_rays():
    """The ragged cumsum must not lose late rays' transmittance to a large global sum."""
    rng = np.random.default_rng(0)
    r, s = 4096, 16
    sigma = rng.exponential(50.0, (r, s)).astype(np.float32)
    deltas = np.full((r, s), 0.5, np.float32)
    z = np.cumsum(deltas, 1)
    rgb = rng.random((r, s, 3)).astype(np.float32)
    bg = tf.zeros(3)
    dense = compositing.render_dense(rgb, sigma, z, deltas, bg)
    masked = compositing.render_masked(rgb, sigma, z, deltas, bg)
    np.testing.assert_allclose(masked["weights"].numpy(), dense["weights"].numpy(), atol=1e-6)


def test_stratified_samples_sorted_inside_bounds_and_deterministic_in_eval():
    near, far = tf.fill([50], 2.0), tf.fill([50], 6.0)
    seed = tf.constant([1, 2], tf.int64)
    z = sampling.stratified_samples(near, far, 32, seed=seed).numpy()
    assert np.all(np.diff(z, axis=1) >= 0) and z.min() >= 2.0 and z.max() <= 6.0
    z2 = sampling.stratified_samples(near, far, 32, seed=seed).numpy()
    np.testing.assert_array_equal(z, z2)
    e1 = sampling.stratified_samples(near, far, 32).numpy()
    np.testing.assert_allclose(e1[0], np.linspace(2, 6, 32), rtol=1e-6)
    lin = sampling.stratified_samples(near, far, 32, lindisp=True).numpy()
    np.testing.assert_allclose(1 / lin[0], np.linspace(1 / 2, 1 / 6, 32), rtol=1e-5)


def test_importance_samples_follow_the_histogram():
    bins = tf.constant([np.linspace(0.0, 4.0, 5)], tf.float32)
    hist = np.array([0.1, 0.6, 0.0, 0.3])
    samples = sampling.sample_pdf(bins, tf.constant([hist], tf.float32), 20000,
                                  seed=tf.constant([0, 1], tf.int64)).numpy()[0]
    assert np.all(np.diff(samples) >= 0) and samples.min() >= 0 and samples.max() <= 4
    counts = np.histogram(samples, bins=np.linspace(0, 4, 5))[0] / samples.size
    np.testing.assert_allclose(counts, (hist + 1e-5 / 4) / (1 + 1e-5), atol=0.015)
    det = sampling.sample_pdf(bins, tf.constant([hist], tf.float32), 64).numpy()
    np.testing.assert_array_equal(det, sampling.sample_pdf(bins, tf.constant([hist], tf.float32), 64).numpy())


def test_group_mean_and_pool_samples():
    x = tf.reshape(tf.range(2 * 8 * 3, dtype=tf.float32), [2, 8, 3])
    explicit = x.numpy().reshape(2, 2, 4, 3).mean(2)
    np.testing.assert_allclose(pooling.group_mean(x, 4).numpy(), explicit)
    z = tf.constant([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]])
    deltas = tf.constant([[1.0, 1.0, 1.0, 1.0, 1.0, 0.5]])
    zp, dp = sampling.pool_samples(z, deltas, 3)
    np.testing.assert_allclose(zp.numpy(), [[2.0, 5.0]])
    np.testing.assert_allclose(dp.numpy(), [[3.0, 2.5]])  # summed, never dropped
    assert float(tf.reduce_sum(dp)) == float(tf.reduce_sum(deltas))


def test_pooling_a_non_divisible_sample_count_is_a_clear_error():
    from cheaper_nerf_tf.errors import ConfigError

    with pytest.raises(ConfigError, match="multiple of the pool factor"):
        sampling.pool_samples(tf.zeros([2, 6]), tf.zeros([2, 6]), 4)


def test_pipeline_on_the_analytic_field_converges_to_the_exact_render():
    """With many samples the quadrature approaches the closed form; error falls with N."""
    scene = AnalyticScene()
    rng = np.random.default_rng(0)
    o = rng.normal(size=(64, 3))
    o = 4.0 * o / np.linalg.norm(o, axis=1, keepdims=True)
    target = rng.uniform(-0.4, 0.4, (64, 3))
    d = (target - o) / np.linalg.norm(target - o, axis=1, keepdims=True)
    exact = scene.render_exact(o, d, 2.0, 6.0)
    batch = {"origins": tf.constant(o, tf.float32), "directions": tf.constant(d, tf.float32),
             "viewdirs": tf.constant(d, tf.float32)}
    errors = []
    for n in (32, 128, 512):
        cfg = render_config(n_samples=n, perturb=False)
        out = pipeline.render_rays(PooledField(scene.field), None, batch, 2.0, 6.0, tf.zeros(3),
                                   cfg)
        errors.append(np.abs(out.coarse.rgb.numpy() - exact["rgb"].numpy()).mean())
    assert errors[2] < errors[1] < errors[0] and errors[2] < 0.01
