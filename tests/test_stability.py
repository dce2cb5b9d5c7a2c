"""Stiff and extreme cases: the renderer, the samplers, NDC and training stay finite."""

import itertools
import os

import numpy as np
import pytest
import tensorflow as tf
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cheaper_nerf_tf.methods import render_config
from cheaper_nerf_tf.rendering import compositing, pipeline, rays, sampling

SIGMAS = [0.0, 1e-10, 1e-6, 1.0, 1e3, 1e6, 1e10, np.inf]
DELTAS = [0.0, 1e-10, 1e-6, 1e-2, 1.0, 1e3, 1e10]
PATHS = ["dense", "masked"]


def closed_form_weights(sigma, deltas):
    """Float64 weights: w_i = exp(-sum_{j<i} s_j d_j) (1 - exp(-s_i d_i)), 0 * inf = 0."""
    s = np.asarray(sigma, np.float64)
    d = np.asarray(deltas, np.float64)
    with np.errstate(invalid="ignore"):
        tau = np.where(d > 0, s * d, 0.0)
    excl = np.concatenate([np.zeros_like(tau[:, :1]), np.cumsum(tau, 1)[:, :-1]], 1)
    return np.exp(-excl) * -np.expm1(-tau)


def run_path(path, rgb, sigma, z, deltas, bg):
    fn = compositing.render_dense if path == "dense" else compositing.render_masked
    return fn(rgb, sigma, z, deltas, bg)


def grid_batch():
    """Every (sigma, delta) pair as a 2-sample ray, each value once first, once second."""
    pairs = list(itertools.product(SIGMAS, DELTAS))
    sig = [[s, 1.0] for s, _ in pairs] + [[1.0, s] for s, _ in pairs]
    dl = [[d, 0.5] for _, d in pairs] + [[0.5, d] for _, d in pairs]
    return np.array(sig, np.float32), np.array(dl, np.float32)


@pytest.mark.parametrize("path", PATHS)
def test_compositing_over_the_sigma_delta_grid(path):
    sigma_np, deltas_np = grid_batch()
    r = len(sigma_np)
    z = np.cumsum(np.minimum(deltas_np, 1e9), 1).astype(np.float32)
    rgb = tf.constant(np.full((r, 2, 3), 0.5, np.float32))
    sigma = tf.Variable(sigma_np)
    with tf.GradientTape(persistent=True) as tape:
        out = run_path(path, rgb, sigma, tf.constant(z), tf.constant(deltas_np), tf.ones(3))
        loss = tf.reduce_sum(out["rgb"]) + tf.reduce_sum(out["depth"] * 1e-10) \
            + tf.reduce_sum(out["disp"])
    grad = tape.gradient(loss, sigma)
    for k in ("rgb", "depth", "disp", "acc", "weights"):
        assert np.all(np.isfinite(out[k].numpy())), k
    assert np.all(np.isfinite(grad.numpy()))
    w = out["weights"].numpy()
    assert w.min() >= 0 and w.sum(1).max() <= 1 + 1e-6
    ref = closed_form_weights(sigma_np, deltas_np)
    big = ref > 1e-30
    np.testing.assert_allclose(w[big], ref[big], rtol=1e-5)
    np.testing.assert_allclose(w[~big], 0.0, atol=1e-30)
    if path == "dense":
        _, trans, _ = compositing.compute_weights(sigma_np, deltas_np)
        assert np.all(np.diff(trans.numpy(), axis=1) <= 0)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("huge", [1e6, 1e10, np.inf])
def test_a_huge_density_gives_one_hot_weights_and_that_depth(path, huge):
    s = 16
    sigma = np.zeros((3, s), np.float32)
    hit = [2, 7, 15]
    for i, j in enumerate(hit):
        sigma[i, j] = huge
        sigma[i, j + 1:] = 5.0  # matter behind the wall must get no weight
    z = np.tile(np.linspace(2.0, 6.0, s, dtype=np.float32), (3, 1))
    deltas = compositing.compute_deltas(z, np.tile([[0, 0, -1.0]], (3, 1)).astype(np.float32), 6.25)
    out = run_path(path, tf.fill([3, s, 3], 0.3), sigma, z, deltas, tf.zeros(3))
    w = out["weights"].numpy()
    for i, j in enumerate(hit):
        assert w[i, j] == pytest.approx(w[i].sum(), rel=1e-6)
        assert out["depth"].numpy()[i] == pytest.approx(z[i, j] * w[i, j], rel=1e-5)
        assert w[i, j + 1:].sum() == 0.0


def analytic_batch(n, origin_scale=4.0, seed=0):
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = origin_scale * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = -o / np.linalg.norm(o, axis=1, keepdims=True)
    f = lambda x: tf.constant(x, tf.float32)  # noqa: E731
    return {"origins": f(o), "directions": f(d), "viewdirs": f(d)}


class EmptyField:
    pool_factor = 1

    def __call__(self, points, viewdirs, **kwargs):
        shape = tf.shape(points)[:2]
        return tf.fill(tf.concat([shape, [3]], 0), 0.7), tf.zeros(shape)


@pytest.mark.parametrize("use_mask", [False, True])
@pytest.mark.parametrize("n_samples,near,far", [(32, 2.0, 6.0), (1, 2.0, 6.0), (8, 3.0, 3.0),
                                                (16, 2.0, 1e10)])
def test_empty_rays_give_background_and_finite_everything(use_mask, n_samples, near, far):
    batch = analytic_batch(8)
    cfg = render_config(method="cheaper" if use_mask else "vanilla", n_samples=n_samples,
                       pool_factor=1, n_importance=4, perturb=True)
    bg = tf.constant([0.2, 0.4, 0.6])
    out = pipeline.render_rays(EmptyField(), EmptyField(), batch, near, far, bg, cfg,
                               seed=tf.constant([0, 1], tf.int64))
    for stage in out.stages().values():
        np.testing.assert_allclose(stage.rgb.numpy(), np.tile(bg.numpy(), (8, 1)), rtol=1e-6)
        np.testing.assert_array_equal(stage.acc.numpy(), 0.0)
        assert np.all(np.isfinite(stage.depth.numpy()))
        assert np.all(np.isfinite(stage.disp.numpy()))


@pytest.mark.parametrize("use_mask", [False, True])
@pytest.mark.parametrize("n_samples,near,far", [(1, 2.0, 6.0), (8, 3.0, 3.0), (16, 2.0, 1e10)])
def test_degenerate_bounds_with_a_real_field_have_finite_gradients(use_mask, n_samples, near,
                                                                   far):
    from cheaper_nerf_tf.fields.nerf import NeRFField

    field = NeRFField(depth=2, width=16, multires=4, multires_views=2).build_for(n_samples)
    cfg = render_config(method="cheaper" if use_mask else "vanilla", n_samples=n_samples,
                       pool_factor=1, perturb=False)
    batch = analytic_batch(16)
    with tf.GradientTape() as tape:
        out = pipeline.render_rays(field, None, batch, near, far, tf.ones(3), cfg).coarse
        loss = tf.reduce_mean(out.rgb) + tf.reduce_mean(out.disp)
    grads = tape.gradient(loss, field.trainable_variables)
    for k in ("rgb", "depth", "disp", "acc"):
        assert np.all(np.isfinite(getattr(out, k).numpy())), k
    assert all(np.all(np.isfinite(g.numpy())) for g in grads if g is not None)


@pytest.mark.parametrize("kind", ["zeros", "one_hot", "tiny"])
def test_importance_sampler_on_extreme_weights(kind):
    m = 8
    bins = tf.constant(np.tile(np.linspace(2.0, 6.0, m + 1), (3, 1)), tf.float32)
    w = {"zeros": np.zeros((3, m)), "one_hot": np.eye(m)[[1, 4, 7]],
         "tiny": 1e-30 * np.tile(np.array([1, 0, 0, 8, 1, 0, 0, 0.0]), (3, 1))}[kind]
    samples = sampling.sample_pdf(bins, tf.constant(w, tf.float32), 4000,
                                  seed=tf.constant([4, 2], tf.int64)).numpy()
    assert np.all(np.isfinite(samples)) and np.all(np.diff(samples, axis=1) >= 0)
    assert samples.min() >= 2.0 and samples.max() <= 6.0
    counts = np.stack([np.histogram(s, bins=np.linspace(2, 6, m + 1))[0] for s in samples])
    frac = counts / 4000
    expected = np.full((3, m), 1 / m) if kind == "zeros" else w / w.sum(1, keepdims=True)
    np.testing.assert_allclose(frac, expected, atol=0.03)


def test_ndc_with_origins_on_the_camera_plane_and_parallel_directions():
    o = tf.constant([[0.0, 0.0, 0.0], [0.3, -0.2, 0.0], [0.1, 0.1, -2.0], [0.0, 0.0, -1.0]])
    d = tf.constant([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.2, -1e-9]])
    on, dn = rays.ndc_rays(378, 504, 400.0, 1.0, o, d)
    assert np.all(np.isfinite(on.numpy())) and np.all(np.isfinite(dn.numpy()))
    # a regular ray: the origin lands on the near plane, z = -1 in NDC
    assert on.numpy()[0, 2] == pytest.approx(-1.0)


def test_llff_bounds_at_their_extremes(tmp_path):
    import imageio.v3 as iio

    from cheaper_nerf_tf.data import load_llff
    from cheaper_nerf_tf.errors import DataError

    root = tmp_path / "llff"
    (root / "images_8").mkdir(parents=True)
    n = 4
    poses = np.zeros((n, 3, 5))
    for i in range(n):
        poses[i, :, :3] = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])  # LLFF down/right/back
        poses[i, :, 3] = [0.1 * i, -0.05 * i, 0.0]
        poses[i, :, 4] = [24, 32, 30.0]
        iio.imwrite(root / "images_8" / f"{i:03d}.png", np.zeros((3, 4, 3), np.uint8))
    for lo, hi in ((1e-6, 1.0), (1.0, 1e6), (1e-4, 1e8)):
        bounds = np.tile([lo, hi], (n, 1))
        np.save(root / "poses_bounds.npy", np.concatenate([poses.reshape(n, 15), bounds], 1))
        for ndc in (True, False):
            scene = load_llff(str(root), ndc=ndc)
            assert np.all(np.isfinite(scene.poses)) and np.isfinite(scene.focal)
            assert 0 <= scene.near < scene.far and np.isfinite(scene.far)
    np.save(root / "poses_bounds.npy",
            np.concatenate([poses.reshape(n, 15), np.tile([0.0, 1.0], (n, 1))], 1))
    with pytest.raises(DataError, match="non-positive"):
        load_llff(str(root))


# --- gradients against finite differences (float64) ----------------------------------------

def test_weight_gradients_match_finite_differences():
    rng = np.random.default_rng(0)
    sigma = tf.constant(rng.exponential(1.0, (3, 6)), tf.float64)
    deltas = tf.constant(rng.uniform(0.05, 0.5, (3, 6)), tf.float64)
    rgb = tf.constant(rng.random((3, 6, 3)), tf.float64)
    z = tf.constant(np.cumsum(deltas.numpy(), 1), tf.float64)

    def weights_of(s):
        return compositing.compute_weights(s, deltas)[0]

    def colour_of(s):
        return compositing.render_masked(rgb, s, z, deltas, tf.ones(3, tf.float64))["rgb"]

    for fn in (weights_of, colour_of):
        analytic, numeric = tf.test.compute_gradient(fn, [sigma])
        np.testing.assert_allclose(analytic[0], numeric[0], rtol=1e-5, atol=1e-7)


# --- property tests ------------------------------------------------------------------------

sigma_values = st.one_of(st.just(0.0), st.floats(1e-10, 1e10), st.just(np.inf))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(r=st.integers(1, 6), s=st.integers(1, 12), data=st.data())
def test_property_weights_bounded_and_paths_agree(r, s, data):
    sig = np.array(data.draw(st.lists(sigma_values, min_size=r * s, max_size=r * s)),
                   np.float32).reshape(r, s)
    dl = np.array(data.draw(st.lists(st.floats(0.0, 1e3), min_size=r * s, max_size=r * s)),
                  np.float32).reshape(r, s)
    z = np.cumsum(dl, 1).astype(np.float32)
    rgb = np.full((r, s, 3), 0.25, np.float32)
    dense = compositing.render_dense(rgb, sig, z, dl, tf.ones(3))
    masked = compositing.render_masked(rgb, sig, z, dl, tf.ones(3))
    for out in (dense, masked):
        w = out["weights"].numpy()
        assert np.all(np.isfinite(w)) and w.min() >= 0 and w.sum(1).max() <= 1 + 1e-6
        assert np.all(np.isfinite(out["depth"].numpy())) and np.all(np.isfinite(out["disp"]))
    np.testing.assert_allclose(masked["weights"].numpy(), dense["weights"].numpy(), atol=1e-6)
    np.testing.assert_allclose(masked["rgb"].numpy(), dense["rgb"].numpy(), atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(r=st.integers(1, 4), m=st.integers(1, 10), n=st.integers(1, 32), data=st.data())
def test_property_importance_samples_sorted_and_inside(r, m, n, data):
    lo = data.draw(st.floats(0.0, 10.0))
    width = data.draw(st.floats(1e-3, 100.0))
    w = np.array(data.draw(st.lists(st.one_of(st.just(0.0), st.floats(1e-30, 1e3)),
                                    min_size=r * m, max_size=r * m)), np.float32).reshape(r, m)
    bins = np.tile(np.linspace(lo, lo + width, m + 1, dtype=np.float32), (r, 1))
    samples = sampling.sample_pdf(bins, w, n, seed=tf.constant([1, 2], tf.int64)).numpy()
    assert np.all(np.isfinite(samples)) and np.all(np.diff(samples, axis=1) >= 0)
    assert samples.min() >= bins[0, 0] - 1e-6 * width and samples.max() <= bins[0, -1] + 1e-4


@settings(max_examples=25, deadline=None)
@given(r=st.integers(1, 5), s=st.integers(1, 24), lindisp=st.booleans(),
       near=st.floats(0.01, 5.0), span=st.floats(0.0, 1e4))
def test_property_stratified_samples_sorted_and_inside(r, s, lindisp, near, span):
    far = near + span
    z = sampling.stratified_samples(tf.fill([r], near), tf.fill([r], far), s, lindisp=lindisp,
                                    seed=tf.constant([0, 3], tf.int64)).numpy()
    assert np.all(np.isfinite(z)) and np.all(np.diff(z, axis=1) >= -1e-6 * max(far, 1))
    assert z.min() >= near * (1 - 1e-6) and z.max() <= far * (1 + 1e-6)


# --- training guard and mixed precision -----------------------------------------------------

@pytest.mark.slow
def test_nan_steps_are_skipped_counted_and_stop_the_run_without_losing_the_checkpoint(
        tiny_embedded, tmp_path):
    from cheaper_nerf_tf.errors import TrainingDiverged
    from cheaper_nerf_tf.training.trainer import Trainer
    from conftest import tiny_config

    run = tmp_path / "run"
    good = Trainer(tiny_config(tiny_embedded, run, max_steps=2, image_every=0),
                   log=lambda s: None)
    good.train()
    saved = [v.numpy() for v in good.trainable_variables]
    logs = []
    bad = Trainer(tiny_config(tiny_embedded, run, max_steps=10, image_every=0,
                              max_bad_steps=3), log=logs.append)
    # every target is NaN: every loss is NaN (a float array stands in for the ImageSet)
    bad.scene.images = np.full(bad.scene.images.shape, np.nan, np.float32)
    with pytest.raises(TrainingDiverged, match="3 consecutive steps"):
        bad.train()
    assert bad.health.bad_steps == 3 and sum("update skipped" in m for m in logs) == 3
    for v, before in zip(bad.trainable_variables, saved):  # no update was applied
        np.testing.assert_array_equal(v.numpy(), before)
    assert os.path.basename(bad.checkpoints.latest) == "ckpt-2"
    again = Trainer(tiny_config(tiny_embedded, run, max_steps=10, image_every=0),
                    log=lambda s: None)
    assert again.restore() == 2


@pytest.mark.slow
@pytest.mark.parametrize("precision,method", [("mixed_bfloat16", "cheaper"),
                                              ("mixed_float16", "cheaper"),
                                              ("mixed_bfloat16", "cheaper_occ")])
def test_mixed_precision_trains(tiny_embedded, tmp_path, precision, method):
    from cheaper_nerf_tf.training.trainer import Trainer
    from conftest import tiny_config

    cfg = tiny_config(tiny_embedded, tmp_path / precision, method, max_steps=3,
                      image_every=0, precision=precision)
    cfg = cfg.replace(render={"occ_warmup": 1, "occ_update_every": 1, "occ_resolution": 8})
    trainer = Trainer(cfg, log=lambda s: None)
    stats = trainer.train()
    assert np.isfinite(stats["loss"]) and trainer.health.bad_steps == 0
    assert trainer.coarse.mlp.hidden[0].compute_dtype == precision.split("_")[1]
    assert all(v.dtype == "float32" for v in trainer.trainable_variables)
