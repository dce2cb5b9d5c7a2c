"""The distortion loss (rendering/regularizers.py): the O(N) packed form against the
O(N^2) definition in float64, and its edge cases."""
import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.rendering.regularizers import distortion_dense, distortion_packed


def definition(w, t0, t1):
    """mip-NeRF 360's eq. 15 for one ray, as written: the double sum, in float64."""
    w, t0, t1 = (np.asarray(x, np.float64) for x in (w, t0, t1))
    m = (t0 + t1) / 2
    return float((w[:, None] * w[None, :] * np.abs(m[:, None] - m[None, :])).sum()
                 + (w ** 2 * (t1 - t0)).sum() / 3)


def packed_rays(seed, rays=40, gaps=True):
    """Rays of 0 to 30 sorted intervals (some with gaps between them) and weights."""
    rng = np.random.default_rng(seed)
    ids, t0, t1, w = [], [], [], []
    for r in range(rays):
        n = int(rng.integers(0, 31)) if r else 0  # ray 0: no samples
        edges = np.cumsum(rng.uniform(0.001, 0.2, 2 * n)) + rng.uniform(0, 2)
        start, end = edges[0::2], edges[1::2]
        if not gaps:
            end = np.append(start[1:], start[-1] + 0.1) if n else end
        ids += [r] * n
        t0 += list(start)
        t1 += list(end)
        w += list(rng.dirichlet(np.ones(n + 1))[:n] if n else [])
    return (np.array(w), np.array(t0), np.array(t1), np.array(ids, np.int32))


@pytest.mark.parametrize("seed,gaps", [(0, True), (1, False), (2, True)])
def test_the_linear_form_equals_the_double_sum_in_float64(seed, gaps):
    w, t0, t1, ids = packed_rays(seed, gaps=gaps)
    got = distortion_packed(tf.constant(w), tf.constant(t0), tf.constant(t1),
                            tf.constant(ids), 40).numpy()
    want = [definition(w[ids == r], t0[ids == r], t1[ids == r]) for r in range(40)]
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-14)
    assert got[0] == 0.0  # a ray without samples


def test_float32_weights_give_float32_and_agree():
    w, t0, t1, ids = packed_rays(3)
    f64 = distortion_packed(tf.constant(w), tf.constant(t0), tf.constant(t1), ids, 40)
    f32 = distortion_packed(tf.constant(w, tf.float32), tf.constant(t0, tf.float32),
                            tf.constant(t1, tf.float32), ids, 40)
    assert f32.dtype == tf.float32
    np.testing.assert_allclose(f32.numpy(), f64.numpy(), rtol=1e-5, atol=1e-7)


def test_one_opaque_interval_costs_only_its_width_and_spread_weight_costs_more():
    one = distortion_packed(tf.constant([0.0, 1.0, 0.0], tf.float64),
                            tf.constant([0.0, 1.0, 2.0], tf.float64),
                            tf.constant([1.0, 1.5, 3.0], tf.float64), [0, 0, 0], 1)
    np.testing.assert_allclose(one.numpy(), [0.5 / 3])  # w^2 d / 3
    spread = distortion_packed(tf.constant([0.5, 0.0, 0.5], tf.float64),
                               tf.constant([0.0, 1.0, 2.0], tf.float64),
                               tf.constant([1.0, 1.5, 3.0], tf.float64), [0, 0, 0], 1)
    assert spread.numpy()[0] > one.numpy()[0]


def test_the_dense_form_is_the_packed_one_and_its_gradient_is_finite():
    rng = np.random.default_rng(4)
    w = tf.constant(rng.dirichlet(np.ones(17), 6)[:, :16])
    z = tf.constant(np.sort(rng.uniform(2, 6, (6, 16)), -1))
    widths = tf.concat([z[:, 1:] - z[:, :-1], tf.fill([6, 1], tf.constant(0.1, tf.float64))], -1)
    with tf.GradientTape() as tape:
        tape.watch(w)
        got = distortion_dense(w, z, widths)
        total = tf.reduce_sum(got)
    want = [definition(w.numpy()[r], z.numpy()[r], z.numpy()[r] + widths.numpy()[r])
            for r in range(6)]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-10)
    grad = tape.gradient(total, w).numpy()
    assert np.isfinite(grad).all() and np.abs(grad).sum() > 0


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cheaper", "cheaper_hash"])  # dense and packed samples
def test_the_distortion_weight_adds_the_loss_to_the_first_step(tiny_embedded, tmp_path, method):
    from cheaper_nerf_tf.training.trainer import Trainer
    from conftest import tiny_config

    losses = []
    for weight in (0.0, 0.5):
        cfg = tiny_config(tiny_embedded, str(tmp_path / f"w{weight}"), method=method,
                          max_steps=1, image_every=0, distortion=weight)
        if method == "cheaper_hash":
            cfg = cfg.replace(render={"n_importance": 0}, hash={
                "hash_levels": 4, "hash_log2_size": 10, "hash_xla": False})
        stats = Trainer(cfg, log=lambda s: None).train()
        losses.append(stats["loss"])
    assert np.isfinite(losses).all()
    assert losses[1] > losses[0]  # the same first step, plus a positive distortion term


def slab_density(points):
    """sigma 3 in the slab 0.5 <= x < 1.5, 0 elsewhere: [N, 3] -> [N]."""
    x = points[:, 0]
    return tf.where((x >= 0.5) & (x < 1.5), 3.0, 0.0)


def test_the_skipped_stretch_optical_depth_is_the_integral_of_density_before_near():
    from cheaper_nerf_tf.rendering.regularizers import skipped_optical_depth

    o = tf.zeros([3, 3])
    d = tf.constant([[1.0, 0, 0], [2.0, 0, 0], [0, 1.0, 0]])
    near = tf.constant([1.0, 2.0, 5.0])
    got = skipped_optical_depth(slab_density, o, d, near, 4096, tf.constant([1, 2])).numpy()
    # ray 0 covers x in [0, 1): 0.5 inside; ray 1 x in [0, 4): the slab's 1.0; ray 2 never
    np.testing.assert_allclose(got, [1.5, 3.0, 0.0], atol=0.02)


def test_the_skipped_depth_is_stratified_deterministic_and_reaches_the_field():
    from cheaper_nerf_tf.rendering.regularizers import skipped_optical_depth

    scale = tf.Variable(2.0)
    o, d, near = tf.zeros([2, 3]), tf.constant([[1.0, 0, 0], [1.0, 0, 0]]), tf.ones([2])
    with tf.GradientTape() as tape:
        got = skipped_optical_depth(lambda p: scale * slab_density(p), o, d, near, 4,
                                    tf.constant([3, 4]))
        total = tf.reduce_sum(got)
    again = skipped_optical_depth(lambda p: scale * slab_density(p), o, d, near, 4,
                                  tf.constant([3, 4]))
    np.testing.assert_array_equal(got.numpy(), again.numpy())
    # 4 strata of [0, 1): exactly two lie in the slab, whatever the jitter
    np.testing.assert_allclose(got.numpy(), [3.0, 3.0], rtol=1e-6)
    np.testing.assert_allclose(tape.gradient(total, scale).numpy(), 3.0,
                               rtol=1e-6)


@pytest.mark.slow
def test_the_empty_near_weight_adds_its_term_to_the_first_step(tiny_embedded, tmp_path):
    from cheaper_nerf_tf.training.trainer import Trainer
    from conftest import tiny_config

    losses = []
    for weight in (0.0, 0.5):
        cfg = tiny_config(tiny_embedded, str(tmp_path / f"w{weight}"), method="cheaper",
                          max_steps=1, image_every=0, empty_near=weight)
        stats = Trainer(cfg, log=lambda s: None).train()
        losses.append(stats["loss"])
    assert np.isfinite(losses).all()
    # the same first step, plus the density the initial MLP holds before the near plane
    assert losses[1] > losses[0]
